"""OUT/<policy>.hdf5: one group per task with D4RL keys, plus weight, shared, source_task.

The weight key is ``weight``, as the Parquet column and the D4RL export's ``infos/weight``.
"""

from __future__ import annotations

from relabel.writers.h5 import ColumnSets, TempH5File, h5_errors

# D4RL key -> effective column (dtypes: ``h5.DTYPES``).
KEYS = {
    "observations": "obs",
    "actions": "action",
    "next_observations": "next_obs",
    "rewards": "reward",
    "terminals": "terminal",
    "timeouts": "timeout",
    "weight": "weight",
    "shared": "shared",
    "source_task": "source_task",
}


class HDF5PolicyFile(TempH5File):
    """One file per policy; ``task(name, rows)`` gives a writer for that task's group."""

    def task(self, name: str, n_rows: int, obs_dim: int, act_dim: int) -> _GroupWriter:
        with h5_errors(self.path):
            group = self._file.create_group(name)
        return _GroupWriter(group, n_rows, obs_dim, act_dim, self.path)


class _GroupWriter(ColumnSets):
    def __init__(self, group, n_rows: int, obs_dim: int, act_dim: int, path=None):
        super().__init__(group, KEYS, n_rows, obs_dim, act_dim, path)

    def close(self) -> None:
        if self.at != self.n_rows:
            raise RuntimeError("hdf5 group closed before all rows were written")
        self.flush()

    def abort(self) -> None:
        pass
