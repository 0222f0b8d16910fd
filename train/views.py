"""A ``views`` build read for training: the transitions once, per task only labels and row ids.

A copies build holds a full copy of every shared row per task, so memory grows with
tasks x rows. A views build (``output.layout: views``, docs/CONTRACTS.md) is read into one
:class:`Store` of observations, actions and next observations (memory O(rows)); each task's
:class:`train.rows.TaskRows` then carries ``source_rows`` (which store row each of its rows is)
and its own rewards, terminals and weights, and no observations of its own::

    store rows : 0 1 2 3 4 5 6 7 8 9        (every source transition once)
    task 0     : rows 0 1 2 | 6 7 8 9       (own | shared)  -> source_rows = [0 1 2 6 7 8 9]
    task 1     : rows 6 7 8 9 | 0 1 2 3 4 5
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from relabel.layout import TransitionStore
from train.rows import DataError, TaskRows, check_finite

LABELS = ("row", "reward", "terminal", "weight", "shared")


@dataclass
class Store:
    """Every source transition of a views build, once."""

    obs: np.ndarray  # (n_source, obs_dim) float32
    actions: np.ndarray  # (n_source, act_dim) float32
    next_obs: np.ndarray  # (n_source, obs_dim) float32


def read_views(out_dir: Path, manifest: dict[str, Any], files: list[str]) -> tuple[Store, list[TaskRows]]:
    """The store and, per task file (label tables, in task order), its rows."""
    arrays = TransitionStore(out_dir, manifest).load_all()
    store = Store(arrays["obs"], arrays["action"], arrays["next_obs"])
    for name, values in (("obs", store.obs), ("actions", store.actions), ("next_obs", store.next_obs)):
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise DataError(f"{out_dir}/transitions: {name}: {int(bad.sum())} rows hold NaN or inf, "
                            f"the first is source row {int(np.flatnonzero(bad)[0])}")
    return store, [read_label_task(out_dir / rel, len(store.obs)) for rel in files]


def read_label_task(path: Path, n_source: int) -> TaskRows:
    """One task's label table as :class:`train.rows.TaskRows` pointing into the store."""
    try:
        table = pq.read_table(path, columns=list(LABELS))
    except (pa.ArrowInvalid, KeyError, OSError) as err:
        raise DataError(f"{path}: not a label table with columns {list(LABELS)} ({err})") from None
    shared = table.column("shared").to_numpy().astype(bool)
    order = np.argsort(shared, kind="stable")  # own rows first, each in file order
    source_rows = table.column("row").to_numpy().astype(np.int64)[order]
    if len(source_rows) and (source_rows.min() < 0 or source_rows.max() >= n_source):
        raise DataError(f"{path}: row ids outside the build's {n_source} transitions")

    def scalars(name: str) -> np.ndarray:
        return table.column(name).to_numpy().astype(np.float32)[order]

    weights = scalars("weight")
    n_shared = int(shared.sum())
    rows = TaskRows(
        obs=None, actions=None, next_obs=None, rewards=scalars("reward"), terminals=scalars("terminal"),
        weights=weights, file_weights=weights.copy(), n_own=len(table) - n_shared, n_shared=n_shared,
        order=order.astype(np.int64), source_rows=source_rows,
    )
    check_finite(path, rows)
    return rows
