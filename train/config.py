"""Typed configuration of the multi-task trainer (CQL, IQL or RCE).

A config is a frozen pydantic model. It comes from a named profile (``paper`` or ``cpu``),
optionally overlaid by a YAML/JSON file and by command-line overrides; the resolved config is
written as ``config.json`` in the run directory so every run can be reproduced from its folder.
The losses each field enters are written out in :mod:`train.cql`, :mod:`train.iql` and :mod:`train.rce`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from train.rundir import atomic_write_text

Precision = Literal["auto", "fp32", "bf16"]
Algorithm = Literal["cql", "iql", "rce"]
IQLActor = Literal["awr", "qmax"]


class TrainError(Exception):
    """Base class of the trainer's user-facing errors (bad input, not bugs)."""


class ConfigError(TrainError):
    """A config file or value is invalid; the message names the file and the field."""


class TrainConfig(BaseModel):
    """Every setting of a run. Fields are documented where they are declared."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)

    # --- algorithm and networks -----------------------------------------------------------
    algorithm: Algorithm = "cql"
    """Base offline RL algorithm: ``cql`` (the paper's), ``iql`` (in-sample, no sampled actions) or ``rce``
    (recursive classification of the task's reward-1 rows as success examples, with the CQL penalty on its
    logits: every ``cql_*`` field and the entropy fields apply). A policy whose build facts name an
    ``objective`` (policy ``rce``) trains with that algorithm whatever this field says."""
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of the actor MLP (ReLU)."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of each twin critic (and of IQL's value network)."""
    layer_norm: bool = False
    """LayerNorm after every hidden linear layer of every network (before the ReLU)."""

    # --- batches --------------------------------------------------------------------------
    batch_per_task: int = Field(128, ge=1)
    """Transitions per task in one batch; the batch holds ``n_tasks * batch_per_task`` rows."""
    shared_fraction: float = Field(0.5, ge=0.0, le=1.0)
    """Fraction of a task's rows drawn from its shared rows (0 when the task has none)."""
    weight_own_prob: float | None = Field(None, ge=0.0, le=1.0)
    """Probability that an own row is weighted by its stored weight (AntMaze CUDS: 0.5);
    None takes the spec's ``weight_own_prob`` of the cds/cuds policy (0 for other policies)."""
    reward_scale: float = 1.0
    """Rewards seen by the trainer are ``reward_scale * r + reward_bias`` (after relabelling)."""
    reward_bias: float = 0.0
    """See ``reward_scale``."""

    # --- optimisation ---------------------------------------------------------------------
    critic_lr: float = Field(3e-4, gt=0.0)
    """Adam learning rate of the critics (and of IQL's value network)."""
    actor_lr: float = Field(1e-4, gt=0.0)
    """Adam learning rate of the actor."""
    alpha_lr: float = Field(1e-4, gt=0.0)
    """CQL: Adam learning rate of the entropy temperature (the Lagrange multiplier uses critic_lr)."""
    discount: float = Field(0.99, ge=0.0, le=1.0)
    """Discount factor ``gamma``."""
    polyak: float = Field(0.005, ge=0.0, le=1.0)
    """Target update ``Qbar <- Qbar + polyak * (Q - Qbar)`` after every update."""
    target_clip: bool = False
    """Clip TD targets to the returns the rewards allow, ``[min(0, r_min), max(0, r_max)] / (1 - discount)``
    with ``r`` the trainer's rewards (after scale and bias) over the run's data."""

    # --- CQL ------------------------------------------------------------------------------
    auto_entropy: bool = True
    """CQL: tune ``alpha`` towards ``target_entropy``; when False ``alpha`` stays at ``init_alpha``."""
    init_alpha: float = Field(1.0, gt=0.0)
    """CQL: initial entropy temperature."""
    target_entropy: float | None = None
    """CQL: entropy target; None means ``-act_dim``."""
    backup_entropy: bool = False
    """CQL: subtract ``alpha log pi(a'|x')`` in the TD target (off in the CQL/CORL defaults)."""
    n_sampled_actions: int = Field(10, ge=1)
    """CQL: ``n``, actions per row from each of uniform, ``pi(.|s)`` and ``pi(.|s')``."""
    cql_alpha: float = Field(5.0, ge=0.0)
    """CQL: weight of the penalty (CQL paper: 5.0 for AntMaze-like sparse tasks)."""
    cql_temperature: float = Field(1.0, gt=0.0)
    """CQL: temperature ``T`` of the log-sum-exp."""
    cql_lagrange: bool = False
    """CQL: tune a multiplier ``alpha'`` so the gap is pushed to ``target_action_gap``."""
    target_action_gap: float = 5.0
    """CQL: gap threshold of the Lagrange variant (CQL paper: 5.0 for AntMaze)."""

    # --- IQL ------------------------------------------------------------------------------
    iql_expectile: float = Field(0.7, gt=0.0, lt=1.0)
    """IQL: expectile ``tau`` of the value loss (reference: 0.7 locomotion, 0.9 AntMaze)."""
    iql_temperature: float = Field(3.0, gt=0.0)
    """IQL: inverse temperature ``beta`` of advantage-weighted regression (reference: 3.0; 10.0 AntMaze)."""
    iql_max_weight: float = Field(100.0, gt=0.0)
    """IQL: clip of ``exp(beta * advantage)`` (reference: 100)."""
    iql_actor: IQLActor = "awr"
    """IQL: policy extraction, ``awr`` (the reference's advantage-weighted regression: imitates every
    batch row, shared ones included, in proportion to its weight) or ``qmax`` (maximise the learned Q
    at the batch's states with a behaviour-cloning term on the task's own rows only; ``train.iql``)."""
    iql_qmax_alpha: float = Field(2.5, gt=0.0)
    """IQL ``qmax``: ``alpha`` of ``lambda = alpha / mean|Q|`` (TD3+BC's 2.5)."""

    # --- schedule -------------------------------------------------------------------------
    steps: int = Field(100_000, ge=1)
    """Number of gradient updates."""
    log_every: int = Field(1_000, ge=1)
    """Steps between rows of metrics.jsonl (metrics are averaged over the interval)."""
    eval_every: int = Field(10_000, ge=0)
    """Steps between evaluations (0: only at the end)."""
    eval_episodes: int = Field(50, ge=0)
    """Episodes per task per evaluation; 0 disables evaluation."""
    checkpoint_every: int = Field(10_000, ge=0)
    """Steps between checkpoints (one is always written at the end)."""
    rescore_every: int = Field(0, ge=0)
    """Steps between CUDS rescoring rounds (0: never)."""

    # --- runtime --------------------------------------------------------------------------
    seed: int = Field(0, ge=0)
    """Seed of network initialisation, batch sampling and action noise."""
    device: str = "cpu"
    """Torch device, ``cpu`` or ``cuda`` (``cuda:N``)."""
    precision: Precision = "auto"
    """``auto`` (bf16 where the hardware runs it faster than fp32: CUDA, or a CPU with AMX or AVX512-BF16
    units; fp32 elsewhere, where bf16 is emulated and measured at 0.11x fp32), ``fp32``, or ``bf16``:
    matmuls under autocast, fp32 weights, optimiser state and losses (README, Performance)."""
    compile: bool = False
    """torch.compile the loss computation (forward and backward) of an update."""

    @field_validator("actor_hidden", "critic_hidden")
    @classmethod
    def _widths(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if not value or min(value) < 1:
            raise ValueError("expected a non-empty list of positive widths")
        return value

    @field_validator("device")
    @classmethod
    def _device(cls, value: str) -> str:
        if not (value == "cpu" or value.startswith("cuda")):
            raise ValueError(f"expected 'cpu' or 'cuda[:N]', got {value!r}")
        return value

    @model_validator(mode="after")
    def _rce_examples(self) -> TrainConfig:
        if self.algorithm == "rce" and self.reward_scale == 0:
            raise ValueError("rce picks its success examples by the raw reward, so reward_scale must not be 0")
        return self

    def replace(self, **changes: Any) -> TrainConfig:
        """Return a copy with some fields changed (validated again)."""
        return _build({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict of every field (tuples as lists)."""
        return self.model_dump(mode="json")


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


def _build(values: dict[str, Any]) -> TrainConfig:
    values = dict(values)
    for name in ("actor_hidden", "critic_hidden"):
        if isinstance(values.get(name), list):
            values[name] = tuple(values[name])
    try:
        return TrainConfig(**values)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "config"
        got = first.get("input")
        raise ConfigError(f"{where}: {first['msg']} (got {got!r})"[:300]) from None


def make_config(profile: str = "paper", path: str | Path | None = None, **overrides: Any) -> TrainConfig:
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
    for key in values:
        if key not in TrainConfig.model_fields:
            raise ConfigError(f"{where}{key}: unknown config key")
    try:
        return _build(values)
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from None


def read_config_file(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a YAML/JSON mapping of config keys (not validated against the fields).

    ``base: other.yaml`` (a path relative to this file) reads that file first; this file's keys
    win. Bases may chain; a cycle is refused.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read config file ({err})") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError, RecursionError) as err:
        raise ConfigError(f"{path}: not valid YAML/JSON ({str(err).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    if "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base: expected the path of another config file, got {base!r}")
    base_path = path.parent / base
    if not base_path.is_file():
        raise ConfigError(f"{path}: base: {base_path} is not a file")
    if base_path.resolve() in {*_seen, path.resolve()}:
        raise ConfigError(f"{path}: base: {base} is already in this file's chain of bases")
    return {**read_config_file(base_path, (*_seen, path.resolve())), **data}


def load_config(path: str | Path) -> TrainConfig:
    """Load a resolved ``config.json`` written by :func:`save_config`."""
    return make_config("paper", path)


def save_config(cfg: TrainConfig, path: str | Path) -> None:
    """Write the resolved config as JSON (temp name, then rename)."""
    atomic_write_text(Path(path), json.dumps(cfg.to_dict(), indent=2) + "\n")


__all__ = [
    "PROFILES",
    "Algorithm",
    "ConfigError",
    "Precision",
    "TrainConfig",
    "TrainError",
    "load_config",
    "make_config",
    "read_config_file",
    "save_config",
]
