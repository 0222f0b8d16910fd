"""One Minari dataset per (policy, task) under a Minari root, weights in step infos.

Episodes are the contiguous segments of the effective dataset, also cut after every terminal
row (Minari episodes end at termination). Step infos carry one entry per transition:
``weight``, ``shared``, ``source_task`` and ``row``. Minari's Arrow and Parquet storages keep
infos beside the observations, T + 1 per episode of T steps, as a recorded episode has them (the
reset's info first): there entry 0 repeats the first transition's values and ``infos[k][1:]``
lines up with the rewards (in the HDF5 storage ``infos[k]`` does), and the values come back as
float64 / int64 / bool (they are stored as plain lists: minari 0.5.4's Arrow storage reads 1-D
array infos back wrong). Where the build knows the evaluation
environment (:mod:`relabel.eval_env`), its spec is the dataset's ``env`` and ``eval_env``, so
``dataset.recover_environment()`` works.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from relabel.errors import MissingDependencyError
from relabel.table import to_matrix
from relabel.writers import discard, publish, temp_name
from relabel.writers.h5 import flushed_datasets, h5_errors


def minari_id(spec_name: str, policy: str, task: str) -> str:
    return f"{spec_name}-{policy}-{task}-v0"


class MinariWriter:
    """Collect one task's rows, then write them as a Minari dataset on close."""

    def __init__(self, root: Path, dataset_id: str, description: str = "", env: Any = None,
                 data_format: str = "hdf5"):
        # Absolute: minari 0.5 joins a relative root onto itself when it writes a dataset.
        self.root = Path(root).absolute()
        self.dataset_id = dataset_id
        self.description = description
        self.env = env  # a gymnasium EnvSpec or None
        self.data_format = data_format  # Minari's storage: hdf5, arrow or parquet
        self._batches: list[pa.RecordBatch] = []

    def write(self, batch: pa.RecordBatch) -> None:
        self._batches.append(batch)

    def abort(self) -> None:
        self._batches = []

    def close(self) -> None:
        try:
            import gymnasium as gym
            import minari
            from minari.data_collector import EpisodeBuffer
        except ImportError:
            raise MissingDependencyError("minari", f"'minari[{self.data_format}]'") from None
        table = pa.Table.from_batches(self._batches)
        self._batches = []
        buffers = list(_episodes(table, EpisodeBuffer, with_reset_info=self.data_format != "hdf5"))
        obs_dim = table.schema.field("obs").type.list_size
        act_dim = table.schema.field("action").type.list_size
        tmp_root = temp_name(self.root / self.dataset_id)  # a Minari root of its own
        discard(tmp_root)
        tmp_root.mkdir(parents=True)
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(tmp_root)
        try:
            with warnings.catch_warnings(), h5_errors(self.root / self.dataset_id), flushed_datasets():
                # Minari asks for author and permalink metadata that a relabelled export lacks.
                warnings.simplefilter("ignore", UserWarning)
                minari.create_dataset_from_buffers(
                    self.dataset_id,
                    buffers,
                    observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                    action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
                    env=self.env,
                    eval_env=self.env,
                    algorithm_name="relabel",
                    description=self.description or f"relabel effective dataset {self.dataset_id}",
                    data_format=self.data_format,
                )
                publish(tmp_root / self.dataset_id, self.root / self.dataset_id)
        finally:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old
            discard(tmp_root)


def _info(values: np.ndarray, with_reset_info: bool) -> np.ndarray | list:
    """One episode's info column: as is (HDF5), or with the reset's entry first as a plain list
    (Arrow, Parquet: minari 0.5.4's Arrow storage reads 1-D array infos back wrong, lists right)."""
    if not with_reset_info:
        return values
    return np.concatenate([values[:1], values]).tolist()


def _episodes(table: pa.Table, buffer_cls, with_reset_info: bool = False):
    obs = to_matrix(table.column("obs"))
    nxt = to_matrix(table.column("next_obs"))
    act = to_matrix(table.column("action"))
    cols = {n: table.column(n).to_numpy() for n in
            ("reward", "terminal", "timeout", "weight", "shared", "source_task", "row")}
    ends = np.flatnonzero(cols["terminal"] | cols["timeout"])
    start = 0
    for k, end_ in enumerate(ends):
        end = int(end_)
        sl = slice(start, end + 1)
        yield buffer_cls(
            id=k,
            observations=np.concatenate([obs[sl], nxt[end : end + 1]]),
            actions=act[sl],
            rewards=cols["reward"][sl],
            terminations=cols["terminal"][sl],
            truncations=cols["timeout"][sl] & ~cols["terminal"][sl],
            infos={name: _info(cols[name][sl], with_reset_info) for name in ("weight", "shared", "source_task", "row")},
        )
        start = end + 1
