"""Typed configuration of the multi-task CQL trainer.

A config is a frozen dataclass. It comes from a named profile (``paper`` or ``cpu``), optionally
overlaid by a YAML/JSON file and by command-line overrides; the resolved config is written as
``config.json`` in the run directory so every run can be reproduced from its folder.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

import yaml

Precision = Literal["fp32", "bf16"]


class TrainError(Exception):
    """Base class of the trainer's user-facing errors (bad input, not bugs)."""


class ConfigError(TrainError):
    """A config file or value is invalid; the message names the file and the field."""


@dataclass(frozen=True)
class TrainConfig:
    r"""Multi-task CQL(H) with row weights, following the CQL reference implementation.

    Notation: a batch holds rows ``(s, a, r, s', d, w, i)``: state, action, reward after
    ``reward_scale * r + reward_bias``, next state, terminal, row weight and task index. States
    are fed to every network as ``x = [s, onehot(i)]``. Two critics ``Q_1, Q_2`` with Polyak
    targets ``Qbar_k``; a tanh-Gaussian actor ``pi(a|x)``; entropy temperature ``alpha``.
    All means are over the rows of one run; losses of different runs are summed, never averaged,
    so stacked runs stay independent.

    TD loss (``bbar`` = mean over rows)::

        a' ~ pi(.|x'),  y = r + discount * (1 - d) * (min_k Qbar_k(x', a') [- alpha log pi(a'|x')])
        L_td = mean_b  w * sum_k (Q_k(x, a) - y)^2                 (y has no gradient)

    CQL(H) penalty with the importance-sampled log-sum-exp over ``3 n`` actions per row:
    ``n`` uniform actions ``a^u`` (density ``2^-act_dim``), ``n`` from ``pi(.|x)`` and ``n`` from
    ``pi(.|x')`` (densities ``pi``, detached), all evaluated at ``x``; ``T`` is the temperature::

        gap_k = mean_b  w * ( T * logsumexp_j [(Q_k(x, a_j) - log rho(a_j)) / T] - Q_k(x, a) )
        L_cql = cql_alpha * sum_k gap_k                              (cql_lagrange = False)
        L_cql = alpha' * cql_alpha * sum_k (gap_k - target_action_gap)    (cql_lagrange = True)
        L_alpha' = -alpha' * cql_alpha * 0.5 * sum_k (gap_k - target_action_gap)  (gap detached)

    Actor and temperature (``a~ ~ pi(.|x)`` reparameterised, critics detached)::

        L_pi = mean_b  w * (alpha * log pi(a~|x) - min_k Q_k(x, a~))
        L_alpha = -mean_b  log_alpha * (log pi(a~|x) + target_entropy)     (log pi detached)

    Weights: shared rows carry the CUDS/CDS weight; own rows carry weight 1, except that with
    probability ``weight_own_prob`` an own row uses its stored weight too (the paper's AntMaze
    variant, 0.5 there).
    """

    # --- networks -------------------------------------------------------------------------
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of the actor MLP (ReLU)."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of each of the twin critic MLPs (ReLU)."""

    # --- batches --------------------------------------------------------------------------
    batch_per_task: int = 128
    """Transitions per task in one batch; the batch holds ``n_tasks * batch_per_task`` rows."""
    shared_fraction: float = 0.5
    """Fraction of a task's rows drawn from its shared rows (0 when the task has none)."""
    weight_own_prob: float | None = None
    """Probability that an own row is weighted by its stored weight (AntMaze CUDS: 0.5);
    None takes the spec's ``weight_own_prob`` of the cds/cuds policy (0 for other policies)."""
    reward_scale: float = 1.0
    """Rewards seen by the trainer are ``reward_scale * r + reward_bias`` (after relabelling)."""
    reward_bias: float = 0.0
    """See ``reward_scale``."""

    # --- optimisation ---------------------------------------------------------------------
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor."""
    alpha_lr: float = 1e-4
    """Adam learning rate of the entropy temperature (the Lagrange multiplier uses critic_lr)."""
    discount: float = 0.99
    """Discount factor ``gamma``."""
    polyak: float = 0.005
    """Target update ``Qbar <- Qbar + polyak * (Q - Qbar)`` after every update."""

    # --- entropy --------------------------------------------------------------------------
    auto_entropy: bool = True
    """Tune ``alpha`` towards ``target_entropy``; when False ``alpha`` stays at ``init_alpha``."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    target_entropy: float | None = None
    """Entropy target; None means ``-act_dim``."""
    target_clip: bool = False
    """Clip TD targets to the returns the rewards allow, ``[min(0, r_min), max(0, r_max)] / (1 - discount)``
    with ``r`` the trainer's rewards (after scale and bias) over the run's data. Keeps the CQL
    penalty from dragging values below any attainable return."""
    backup_entropy: bool = False
    """Subtract ``alpha log pi(a'|x')`` in the TD target (off in the CQL/CORL defaults)."""

    # --- CQL ------------------------------------------------------------------------------
    n_sampled_actions: int = 10
    """``n``: actions per row from each of uniform, ``pi(.|s)`` and ``pi(.|s')``."""
    cql_alpha: float = 5.0
    """Weight of the CQL penalty. The CQL paper uses 5.0 for AntMaze/Kitchen-like sparse tasks
    (with a Lagrange threshold of 5 or 10 on AntMaze); 1.0 is a milder setting for dense tasks."""
    cql_temperature: float = 1.0
    """Temperature ``T`` of the log-sum-exp."""
    cql_lagrange: bool = False
    """Tune a multiplier ``alpha'`` so the gap is pushed to ``target_action_gap``."""
    target_action_gap: float = 5.0
    """Gap threshold ``tau`` of the Lagrange variant (CQL paper: 5.0 for AntMaze)."""

    # --- schedule -------------------------------------------------------------------------
    steps: int = 100_000
    """Number of gradient updates."""
    log_every: int = 1_000
    """Steps between rows of metrics.jsonl (metrics are averaged over the interval)."""
    eval_every: int = 10_000
    """Steps between evaluations (0: only at the end)."""
    eval_episodes: int = 50
    """Episodes per task per evaluation; 0 disables evaluation."""
    checkpoint_every: int = 10_000
    """Steps between checkpoints (one is always written at the end)."""
    rescore_every: int = 0
    """Steps between CUDS rescoring rounds (0: never)."""

    # --- runtime --------------------------------------------------------------------------
    seed: int = 0
    """Seed of network initialisation, batch sampling and action noise."""
    device: str = "cpu"
    """Torch device, ``cpu`` or ``cuda`` (``cuda:N``)."""
    precision: Precision = "fp32"
    """``fp32``, or ``bf16``: matmuls under autocast, fp32 weights, optimiser state and losses."""

    def __post_init__(self) -> None:
        _validate(self)

    def replace(self, **changes: Any) -> TrainConfig:
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict of every field."""
        out = dataclasses.asdict(self)
        out["actor_hidden"] = list(self.actor_hidden)
        out["critic_hidden"] = list(self.critic_hidden)
        return out


PROFILES: dict[str, dict[str, Any]] = {
    # The paper's protocol: 3x256 MLPs, 64 own + 64 shared transitions per task.
    "paper": {},
    # About an hour on 2 CPU cores for a 3-task problem.
    "cpu": {
        "actor_hidden": (128, 128),
        "critic_hidden": (128, 128),
        "batch_per_task": 64,
        "steps": 30_000,
        "eval_every": 10_000,
        "checkpoint_every": 5_000,
        "log_every": 500,
    },
}

_POSITIVE_INT = ("batch_per_task", "n_sampled_actions", "steps", "log_every")
_NONNEG_INT = ("eval_every", "eval_episodes", "checkpoint_every", "rescore_every")
_UNIT = ("shared_fraction", "weight_own_prob", "discount", "polyak")


def _validate(cfg: TrainConfig) -> None:
    for f in fields(cfg):
        _check_type(f.name, getattr(cfg, f.name), f.type)
    _check_ranges(cfg)
    for name in ("actor_hidden", "critic_hidden"):
        if not getattr(cfg, name) or min(getattr(cfg, name)) < 1:
            raise ConfigError(f"{name}: expected a non-empty list of positive widths")
    if cfg.precision not in ("fp32", "bf16"):
        raise ConfigError(f"precision: expected 'fp32' or 'bf16', got {cfg.precision!r}")
    if not (cfg.device == "cpu" or cfg.device.startswith("cuda")):
        raise ConfigError(f"device: expected 'cpu' or 'cuda[:N]', got {cfg.device!r}")


def _check_ranges(cfg: TrainConfig) -> None:
    for name in _POSITIVE_INT:
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{name}: must be >= 1, got {getattr(cfg, name)}")
    for name in _NONNEG_INT:
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{name}: must be >= 0, got {getattr(cfg, name)}")
    for name in _UNIT:
        if getattr(cfg, name) is not None and not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ConfigError(f"{name}: must be in [0, 1], got {getattr(cfg, name)}")
    for name in ("critic_lr", "actor_lr", "alpha_lr", "init_alpha", "cql_temperature"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"{name}: must be > 0, got {getattr(cfg, name)}")
    if cfg.cql_alpha < 0:
        raise ConfigError(f"cql_alpha: must be >= 0, got {cfg.cql_alpha}")


_TYPES: dict[str, tuple[type, ...]] = {
    "int": (int,),
    "float": (int, float),
    "bool": (bool,),
    "str": (str,),
}


def _check_type(name: str, value: Any, annotation: Any) -> None:
    text = str(annotation)
    if text.startswith("tuple"):
        ok = isinstance(value, tuple) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value
        )
        expected = "a list of integers"
    elif text == "float | None":
        ok = value is None or (isinstance(value, int | float) and not isinstance(value, bool))
        expected = "a number or null"
    elif text == "Precision":
        ok, expected = isinstance(value, str), "a string"
    else:
        allowed = _TYPES[text]
        ok = isinstance(value, allowed) and (bool in allowed or not isinstance(value, bool))
        expected = {"int": "an integer", "float": "a number", "bool": "true/false"}.get(
            text, "a string"
        )
    if not ok:
        raise ConfigError(f"{name}: expected {expected}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{name}: must be finite, got {value!r}")


def _coerce(values: dict[str, Any]) -> dict[str, Any]:
    out = dict(values)
    for name in ("actor_hidden", "critic_hidden"):
        if isinstance(out.get(name), list):
            out[name] = tuple(out[name])
    return out


def make_config(
    profile: str = "paper",
    path: str | Path | None = None,
    **overrides: Any,
) -> TrainConfig:
    """Resolve a config: profile defaults, then the file's keys, then non-None overrides.

    Args:
        profile: ``paper`` or ``cpu``.
        path: optional YAML or JSON file holding a mapping of field names to values.
        **overrides: field values that win over the file (None values are ignored).

    Raises:
        ConfigError: unknown profile, unreadable file, unknown key or invalid value; the message
            names the file and the key.
    """
    if profile not in PROFILES:
        raise ConfigError(f"profile: expected one of {sorted(PROFILES)}, got {profile!r}")
    values: dict[str, Any] = dict(PROFILES[profile])
    where = ""
    if path is not None:
        where = f"{path}: "
        values.update(read_config_file(path))
    values.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in fields(TrainConfig)}
    for key in values:
        if key not in known:
            raise ConfigError(f"{where}{key}: unknown config key")
    try:
        return TrainConfig(**_coerce(values))
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML/JSON mapping of config keys (not validated against the fields)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file ({err.strerror})") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: not valid YAML/JSON ({err})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    return data


def load_config(path: str | Path) -> TrainConfig:
    """Load a resolved ``config.json`` written by :func:`save_config` (all keys present)."""
    return make_config("paper", path)


def save_config(cfg: TrainConfig, path: str | Path) -> None:
    """Write the resolved config as JSON (temp name, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    tmp.replace(path)


__all__ = [
    "PROFILES",
    "ConfigError",
    "Precision",
    "TrainConfig",
    "TrainError",
    "load_config",
    "make_config",
    "read_config_file",
    "save_config",
]
