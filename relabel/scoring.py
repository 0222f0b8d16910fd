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
    tau_k      = clip(ema_k, tau_min, tau_max)
    weight_r   = sigmoid(delta_r / tau_k)  for shared rows,  1 for own rows

``s`` is the number of training steps since the previous round, so the average decays as if it
were updated once per training step (decay 0.995 in the paper). ``weight_scored`` keeps the
sigmoid for every row, own rows included, for trainers that weight own rows too (the paper does
so with probability 0.5 in AntMaze). Scoring reads only observations and actions: never oracle
rewards, so CUDS weights cannot depend on them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relabel.errors import MissingDependencyError, OutputError

CRITIC_FORMAT_VERSION = 1
SCORE_BATCH = 65536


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
            q = self.module(o, a, t)
        return q.float().cpu().numpy().reshape(-1)


def load_critic(path: str | Path, device: str = "cpu") -> Critic:
    """Load ``critic.pt`` + ``critic.json`` from a folder (or the .pt file beside its .json)."""
    try:
        import torch
    except ImportError:
        raise MissingDependencyError("torch", "torch") from None
    p = Path(path)
    pt = p / "critic.pt" if p.is_dir() else p
    meta_path = pt.with_suffix(".json")
    if not pt.exists() or not meta_path.exists():
        raise OutputError(f"{path}: not a critic artifact (needs critic.pt and critic.json)")
    meta = json.loads(meta_path.read_text())
    version = meta.get("format_version")
    if version != CRITIC_FORMAT_VERSION:
        raise OutputError(f"{meta_path}: format_version {version}, expected {CRITIC_FORMAT_VERSION}")
    for key in ("obs_dim", "act_dim", "tasks"):
        if key not in meta:
            raise OutputError(f"{meta_path}: {key}: missing")
    module = torch.jit.load(str(pt), map_location=device)
    module.eval()
    return Critic(module, int(meta["obs_dim"]), int(meta["act_dim"]), list(meta["tasks"]), meta, device)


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


def clip_tau(ema: float, tau_min: float, tau_max: float | None) -> float:
    hi = np.inf if tau_max is None else tau_max
    return float(np.clip(ema, tau_min, hi))


def score_rows(
    critic: Callable[[np.ndarray, np.ndarray, int], np.ndarray],
    batches: Iterator[tuple[np.ndarray, np.ndarray]],
    task: int,
) -> np.ndarray:
    """Q of every row, streamed: only one batch of observations is in memory at a time."""
    parts = [critic(obs, actions, task) for obs, actions in batches]
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)


@dataclass(frozen=True)
class TaskWeights:
    weight: np.ndarray  # (m,) float32: sigmoid on shared rows, 1 on own rows
    weight_scored: np.ndarray  # (m,) float32: sigmoid on every row
    q: np.ndarray  # (m,) float32
    delta: np.ndarray  # (m,) float32
    threshold: float  # P_k of Q over own rows
    tau: float
    tau_state: TauState


def conservative_weights(
    q: np.ndarray,
    shared: np.ndarray,
    percentile: float,
    tau_state: TauState,
    tau_min: float,
    tau_max: float | None,
    decay: float,
    steps: int,
) -> TaskWeights:
    """Weights of one task's rows from their Q-values (see the module docstring)."""
    own = ~shared
    if not own.any():
        raise OutputError("task has no own rows to set the percentile threshold")
    threshold = float(np.percentile(q[own], percentile))
    delta = (q - threshold).astype(np.float32)
    scale = float(np.abs(delta[shared]).mean()) if shared.any() else float(np.abs(delta).mean())
    state = tau_state.update(scale, steps, decay)
    tau = clip_tau(state.ema if state.ema is not None else tau_min, tau_min, tau_max)
    scored = sigmoid(delta / tau)
    weight = np.where(shared, scored, np.float32(1.0)).astype(np.float32)
    return TaskWeights(weight, scored, q, delta, threshold, tau, state)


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
        "q_own_mean": float(w.q[~shared].mean()),
        "q_shared_mean": float(w.q[shared].mean()) if shared.any() else None,
        "oracle_success_weighted": None,
    }
    if oracle is not None and len(ws) and ws.sum() > 0:
        out["oracle_success_weighted"] = float((ws * (oracle[shared] > 0)).sum() / ws.sum())
    return out
