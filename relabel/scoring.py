"""CUDS/CDS weights from a critic artifact: delta = Q(s, a, i) - P_k(Q over task i's own rows).

The critic artifact is the contract with the trainer (``docs/CONTRACTS.md``): ``critic.pt`` is a
TorchScript module ``forward(obs (B, obs_dim), action (B, act_dim), task (B,) int64) -> (B,)`` and
``critic.json`` says its shapes and task names. relabel loads it without importing the trainer.

For task i at round k (one round per rescoring):

    q_r        = Q(s_r, a_r, i) for every row r of task i's effective dataset
    p_k        = percentile(q_r over own rows r, k)            # numpy's linear percentile
    delta_r    = q_r - p_k
    m_k        = mean(|delta_r|) over shared rows               # the scale that tau tracks
    ema_k      = m_1 if k == 1 else decay**s * ema_(k-1) + (1 - decay**s) * m_k
    v_k        = std(q_r over own rows)                         # the critic's value scale
    tau_k      = clip(ema_k, tau_floor * v_k, tau_ceiling * v_k)
    weight_r   = sigmoid(delta_r / tau_k)  for shared rows,  1 for own rows

``s`` is the number of training steps since the previous round, so the average decays as if it
were updated once per training step (decay 0.995 in the paper). The clip range is relative to
the critic's own value scale, not in Q units: Q scales with the reward scale, the discount and
the task (own-row Q spreads of 0.3 and 30 occur in one build), so an absolute floor that suits
one task flattens another's weights to 0.5. The default floor (1% of the spread) only keeps tau
away from 0; the default has no ceiling. Each round records the shares of shared rows with
weight below 0.3 and above 0.7, so a round whose weights do not select is visible.

``weight_scored`` keeps the sigmoid for every row, own rows included, for trainers that weight
own rows too (the paper does so with probability 0.5 in AntMaze). Scoring reads only
observations and actions: never oracle rewards, so CUDS weights cannot depend on them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relabel.errors import CriticError, MissingDependencyError, OutputError

CRITIC_FORMAT_VERSION = 1
SCORE_BATCH = 65536
TAU_EPS = 1e-6  # tau's absolute floor: a critic constant over the own rows has no value scale
SELECT_LOW, SELECT_HIGH = 0.3, 0.7  # a round's weights select when shared rows sit beyond these


@dataclass(frozen=True)
class Critic:
    """A loaded critic artifact: call it as ``critic(obs, actions, task_index) -> (n,) float32``."""

    module: Any
    obs_dim: int
    act_dim: int
    tasks: list[str]
    meta: dict[str, Any]
    device: str = "cpu"

    def __call__(self, obs: np.ndarray, actions: np.ndarray, task: int) -> np.ndarray:
        import torch

        with torch.inference_mode():
            # Arrow hands out read-only views; torch wants writable memory (copied only then).
            o = torch.from_numpy(np.require(obs, np.float32, ["C", "W"])).to(self.device)
            a = torch.from_numpy(np.require(actions, np.float32, ["C", "W"])).to(self.device)
            t = torch.full((len(obs),), task, dtype=torch.int64, device=self.device)
            try:
                q = self.module(o, a, t)
                return q.float().cpu().numpy().reshape(-1)
            except Exception as exc:  # a TorchScript error carries the module's whole stack
                raise CriticError(_one_line(exc)) from None


def load_critic(path: str | Path, device: str = "cpu") -> Critic:
    """Load ``critic.pt`` + ``critic.json`` from a folder (or the .pt file beside its .json).

    The module is called once per task on two zero rows before it is returned, so a module
    whose real input sizes, task count or output shape differ from what ``critic.json`` claims
    is refused here rather than halfway through a rescore.

    Raises:
        CriticError: a missing, unreadable or inconsistent artifact (one line, naming the file).
    """
    try:
        import torch
    except ImportError:
        raise MissingDependencyError("torch", "torch") from None
    p = Path(path)
    pt = p / "critic.pt" if p.is_dir() else p
    meta_path = pt.with_suffix(".json")
    if not pt.is_file() or not meta_path.is_file():
        raise CriticError(f"{path}: not a critic artifact (needs critic.pt and critic.json)")
    meta = _read_meta(meta_path)
    try:
        module = torch.jit.load(str(pt), map_location=device)
    except Exception as exc:  # torch raises RuntimeError, ValueError or pickle errors alike
        raise CriticError(f"{pt}: not a TorchScript module ({_one_line(exc)})") from None
    module.eval()
    critic = Critic(module, meta["obs_dim"], meta["act_dim"], list(meta["tasks"]), meta, device)
    _probe(critic, pt)
    return critic


def _read_meta(meta_path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(meta_path.read_bytes())
    except (OSError, ValueError, RecursionError) as exc:
        raise CriticError(f"{meta_path}: not valid JSON ({_one_line(exc)})") from None
    if not isinstance(meta, dict):
        raise CriticError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
    version = meta.get("format_version")
    if version != CRITIC_FORMAT_VERSION:
        raise CriticError(f"{meta_path}: format_version {version!r}, expected {CRITIC_FORMAT_VERSION}")
    for key in ("obs_dim", "act_dim", "tasks"):
        if key not in meta:
            raise CriticError(f"{meta_path}: {key}: missing")
    for key in ("obs_dim", "act_dim"):
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise CriticError(f"{meta_path}: {key}: expected a positive integer, got {v!r}")
    tasks = meta["tasks"]
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) for t in tasks):
        raise CriticError(f"{meta_path}: tasks: expected a list of task names, got {tasks!r:.60}")
    return meta


def _probe(critic: Critic, pt: Path) -> None:
    """Call the module as the contract says, once per task; refuse what does not fit."""
    obs = np.zeros((2, critic.obs_dim), np.float32)
    actions = np.zeros((2, critic.act_dim), np.float32)
    for i, name in enumerate(critic.tasks):
        try:
            q = critic(obs, actions, i)
        except CriticError as exc:
            raise CriticError(f"{pt}: does not take obs ({critic.obs_dim}), action ({critic.act_dim}) "
                              f"and task {i} ({name!r}) as critic.json says: {exc.args[0]}") from None
        if q.shape != (2,):
            raise CriticError(f"{pt}: returns {q.size} values for 2 rows of task {name!r}, expected 2")


def _one_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def sigmoid(x: np.ndarray) -> np.ndarray:
    return (0.5 * (1.0 + np.tanh(0.5 * x))).astype(np.float32)  # stable for large |x|


@dataclass(frozen=True)
class TauState:
    """The running average behind tau, carried from round to round in the manifest."""

    ema: float | None = None

    def update(self, scale: float, steps: int, decay: float) -> TauState:
        if self.ema is None:
            return TauState(scale)
        keep = decay ** max(1, steps)
        return TauState(keep * self.ema + (1.0 - keep) * scale)


def clip_tau(ema: float, lo: float, hi: float | None) -> float:
    return float(np.clip(ema, lo, np.inf if hi is None else hi))


def score_rows(
    critic: Callable[[np.ndarray, np.ndarray, int], np.ndarray],
    batches: Iterator[tuple[np.ndarray, np.ndarray]],
    task: int,
) -> np.ndarray:
    """Q of every row, streamed: only one batch of observations is in memory at a time."""
    parts = []
    for obs, actions in batches:
        q = critic(obs, actions, task)
        if q.shape != (len(obs),):
            raise CriticError(f"critic returned {q.size} values for a batch of {len(obs)} rows")
        parts.append(q)
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)


def check_q_finite(q: np.ndarray, task: str, origin: str) -> None:
    """Refuse Q-values holding NaN or inf: their weights would be NaN, silently."""
    bad = ~np.isfinite(q)
    if bad.any():
        raise CriticError(f"{origin}: {int(bad.sum())} of {len(q)} Q-values for task {task!r} are NaN "
                          f"or inf (first at row {int(np.flatnonzero(bad)[0])}); no round was written")


@dataclass(frozen=True)
class TaskWeights:
    weight: np.ndarray  # (m,) float32: sigmoid on shared rows, 1 on own rows
    weight_scored: np.ndarray  # (m,) float32: sigmoid on every row
    q: np.ndarray  # (m,) float32
    delta: np.ndarray  # (m,) float32
    threshold: float  # P_k of Q over own rows
    tau: float
    tau_state: TauState
    value_scale: float  # std of Q over own rows


def conservative_weights(
    q: np.ndarray,
    shared: np.ndarray,
    percentile: float,
    tau_state: TauState,
    tau_floor: float,
    tau_ceiling: float | None,
    decay: float,
    steps: int,
) -> TaskWeights:
    """Weights of one task's rows from their Q-values (see the module docstring)."""
    own = ~shared
    if not own.any():
        raise OutputError("task has no own rows to set the percentile threshold")
    # float64 throughout: any finite float32 Q (up to +-3.4e38) gives finite deltas, scales and
    # weights, where float32 differences of such values overflow to inf and their ratios to NaN.
    q64 = q.astype(np.float64)
    threshold = float(np.percentile(q64[own], percentile))
    delta = q64 - threshold
    scale = float(np.abs(delta[shared]).mean()) if shared.any() else float(np.abs(delta).mean())
    state = tau_state.update(scale, steps, decay)
    value_scale = float(np.std(q64[own]))
    lo = max(tau_floor * value_scale, TAU_EPS)
    hi = None if tau_ceiling is None else max(tau_ceiling * value_scale, lo)
    tau = clip_tau(state.ema if state.ema is not None else lo, lo, hi)
    scored = sigmoid(delta / tau)
    weight = np.where(shared, scored, np.float32(1.0)).astype(np.float32)
    limit = float(np.finfo(np.float32).max)
    delta32 = np.clip(delta, -limit, limit).astype(np.float32)
    return TaskWeights(weight, scored, q, delta32, threshold, tau, state, value_scale)


def selection_shares(summary: dict[str, Any]) -> tuple[float, float] | None:
    """Shares of shared rows weighted below 0.3 and above 0.7 in a round's task summary (None:
    a round that does not weight rows, or a task without shared rows)."""
    low, high = summary.get("share_below_0.3"), summary.get("share_above_0.7")
    return None if low is None or high is None else (float(low), float(high))


def weight_summary(w: TaskWeights, shared: np.ndarray, oracle: np.ndarray | None) -> dict[str, Any]:
    """Per-task round statistics for the manifest: kept mass, histogram, weighted true success."""
    ws = w.weight[shared]
    hist, _ = np.histogram(ws, bins=10, range=(0.0, 1.0))
    out: dict[str, Any] = {
        "mean_weight": float(ws.mean()) if len(ws) else None,
        "histogram": hist.astype(int).tolist(),
        "threshold": w.threshold,
        "tau": w.tau,
        "tau_ema": w.tau_state.ema,
        "value_scale": w.value_scale,
        "share_below_0.3": float((ws < SELECT_LOW).mean()) if len(ws) else None,
        "share_above_0.7": float((ws > SELECT_HIGH).mean()) if len(ws) else None,
        "q_own_mean": float(w.q[~shared].mean()),
        "q_shared_mean": float(w.q[shared].mean()) if shared.any() else None,
        "oracle_success_weighted": None,
    }
    if oracle is not None and len(ws) and ws.sum() > 0:
        out["oracle_success_weighted"] = float((ws * (oracle[shared] > 0)).sum() / ws.sum())
    return out
