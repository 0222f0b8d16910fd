"""One D4RL-shaped HDF5 file per task: the root keys D4RL's ``get_dataset`` gives.

``qlearning_dataset``-style loaders (D4RL's, CORL's) read the file unchanged::

    key                 shape              from column
    observations        (n, obs_dim) f32   obs
    actions             (n, act_dim) f32   action
    rewards             (n,) f32           reward
    terminals           (n,) bool          terminal
    timeouts            (n,) bool          timeout
    next_observations   (n, obs_dim) f32   next_obs
    infos/weight        (n,) f32           weight        (extras under infos/, as D4RL's own
    infos/shared        (n,) bool          shared         files keep qpos, goal, ...)
    infos/source_task   (n,) int16         source_task
    infos/episode, infos/step, infos/row   provenance

Rows are in the effective dataset's order, and the last row of every segment has terminal or
timeout set, so ``observations[i + 1] == next_observations[i]`` wherever row i is neither.
File attributes: ``policy``, ``task``, ``spec`` and the export's weights settings.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from relabel.writers.h5 import ColumnSets, TempH5File

#: D4RL key -> effective column (dtypes: ``h5.DTYPES``)
KEYS: dict[str, str] = {
    "observations": "obs", "actions": "action", "rewards": "reward", "terminals": "terminal",
    "timeouts": "timeout", "next_observations": "next_obs", "infos/weight": "weight",
    "infos/shared": "shared", "infos/source_task": "source_task", "infos/episode": "episode",
    "infos/step": "step", "infos/row": "row",
}


class D4RLWriter(TempH5File):
    """Stream one task's rows into ``path`` (n_rows known up front); publish on close."""

    def __init__(self, path: Path, n_rows: int, obs_dim: int, act_dim: int, attrs: dict[str, str]):
        super().__init__(path, attrs)
        try:
            self._rows = ColumnSets(self._file, KEYS, n_rows, obs_dim, act_dim, path)
        except BaseException:
            self._drop()
            raise

    def write(self, batch: pa.RecordBatch) -> None:
        self._rows.write(batch)

    def close(self) -> None:
        if self._rows.at != self._rows.n_rows:
            self.abort()
            raise RuntimeError(f"{self.path}: {self._rows.at} of {self._rows.n_rows} rows written")
        super().close()
