"""One task's rows as the trainer holds them, and the errors of reading them (:mod:`train.data`
reads copies builds, :mod:`train.views` views builds; both make :class:`TaskRows`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from train.errors import TrainError


class DataError(TrainError):
    """An effective dataset is missing, incomplete or inconsistent with its manifest."""


@dataclass
class TaskRows:
    """One task's effective dataset, own rows first (numpy, in file order permuted by ``order``)."""

    obs: np.ndarray | None  # (n, obs_dim) float32; None in a views build (Dataset.store holds them)
    actions: np.ndarray | None  # (n, act_dim) float32; None in a views build
    next_obs: np.ndarray | None  # (n, obs_dim) float32; None in a views build
    rewards: np.ndarray  # (n,) float32, raw units
    terminals: np.ndarray  # (n,) float32 in {0, 1}
    weights: np.ndarray  # (n,) float32, of the round in use
    file_weights: np.ndarray  # (n,) float32, as written in the task file (round 0)
    n_own: int
    n_shared: int
    order: np.ndarray  # (n,) int64: file row of each stored row (own rows, then shared)
    source_rows: np.ndarray | None = None  # (n,) int64: views build only, the row of Dataset.store
    file_rewards: np.ndarray | None = None  # (n,) float32 as in the task file, once a round replaced rewards


def check_finite(path: Path, rows: TaskRows) -> None:
    """NaN or inf in a task file would train to ``q_loss: nan``: refuse, naming column and row."""
    for name in ("obs", "actions", "next_obs", "rewards", "weights"):
        values = getattr(rows, name)
        if values is None:  # a views build: the store is checked once
            continue
        bad = ~np.isfinite(values).reshape(len(values), -1).all(axis=1)
        if bad.any():
            first = int(rows.order[np.flatnonzero(bad)[0]])
            raise DataError(f"{path}: {name}: {int(bad.sum())} rows hold NaN or inf, the first is row {first}")


__all__ = ["DataError", "TaskRows", "check_finite"]
