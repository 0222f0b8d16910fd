"""One LeRobot v3 dataset per policy, its tasks as LeRobot tasks (pyarrow only, no lerobot import).

Why one dataset per policy and not one per (policy, task): a LeRobot task is what a multi-task
policy is conditioned on (``task_index`` per frame, the task's name as its string), and the paper
trains one task-conditioned policy on every task's effective dataset. Each task's effective
dataset becomes that task's episodes, labelled for it; a shared transition appears once per
task that receives it, with that task's reward and weight, as in the build's per-task files.
One task's data is ``LeRobotDataset(..., episodes=...)`` of its episodes (``meta/relabel.json``
lists them per task).

Layout (LeRobot codebase ``v3.0``)::

    <root>/meta/info.json                          features, counts, fps, path templates
    <root>/meta/stats.json                         per feature: min max mean std count q01..q99
    <root>/meta/tasks.parquet                      task_index, task (the pandas index)
    <root>/meta/episodes/chunk-000/file-000.parquet   per episode: tasks, length, where its frames
                                                   are (data/chunk_index, data/file_index,
                                                   dataset_from_index, dataset_to_index), stats/...
    <root>/meta/relabel.json                       policy, spec, weights settings, episodes per task
    <root>/data/chunk-000/file-000.parquet         the frames, one row each
    <root>/relabel_scores.parquet                  cds/cuds: weight of every round per frame

Frames line up with the effective rows one to one (``--weights column``)::

    LeRobot feature          effective column      note
    observation.state        obs
    action                   action
    next.observation.state   next_obs              explicit: the last frame of an episode has one too
    next.reward              reward                the task's (relabelled) reward
    next.done                terminal              a true termination (LeRobot's RL buffer: no bootstrap)
    next.truncated           timeout & ~terminal
    next.success             reward == 1           only where every reward is 0 or 1
    weight, shared, source_task, row               as in the Parquet build
    timestamp, frame_index, episode_index, index, task_index   LeRobot's own

Episodes are the effective dataset's segments, also cut after every terminal row (as the Minari
export cuts them), so an episode never joins unrelated rows. The scores sidecar is keyed by
``index``, ``episode_index`` and ``frame_index`` (as LeRobot's own per-frame progress sidecars
are), with ``weight_round_<k>`` for round 0 (the build's weights) and every rescoring round.
The whole folder is written under a temp name and renamed when complete.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from relabel.table import to_matrix
from relabel.writers import discard, publish, temp_name

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
FILE_MB = 100  # a data file is closed at the first episode end past this many (Arrow) megabytes
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
SCORES_FILE = "relabel_scores.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PER_GROUP = 1000
ROW_GROUP = 65536  # frames per data row group, at least


def lerobot_name(spec_name: str, policy: str) -> str:
    return f"{spec_name}-{policy}"


@dataclass(frozen=True)
class _Feature:
    name: str
    dtype: str  # LeRobot's dtype string: float32, int64, bool, ...
    dim: int | None  # vector length, or None for a scalar (LeRobot shape (1,))


def frame_features(obs_dim: int, act_dim: int, success: bool) -> list[_Feature]:
    """The data files' columns, in order."""
    out = [_Feature("observation.state", "float32", obs_dim), _Feature("action", "float32", act_dim),
           _Feature("next.observation.state", "float32", obs_dim), _Feature("next.reward", "float32", None),
           _Feature("next.done", "bool", None), _Feature("next.truncated", "bool", None)]
    if success:
        out.append(_Feature("next.success", "bool", None))
    out += [_Feature("weight", "float32", None), _Feature("shared", "bool", None),
            _Feature("source_task", "int16", None), _Feature("row", "int64", None)]
    return out + [_Feature(n, t, None) for n, t in (("timestamp", "float32"), ("frame_index", "int64"),
                  ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64"))]


def _arrow_type(f: _Feature) -> pa.DataType:
    scalar = {"float32": pa.float32(), "int64": pa.int64(), "int16": pa.int16(), "bool": pa.bool_()}[f.dtype]
    return pa.list_(scalar, f.dim) if f.dim is not None else scalar


def _describe(f: _Feature) -> dict[str, Any]:
    return {"dtype": f.dtype, "shape": [f.dim if f.dim is not None else 1], "names": None}


class _Stats:
    """Statistics of columns (every feature's, side by side) over episodes, aggregated as LeRobot
    aggregates them: exact min, max, mean and std; quantiles as the count-weighted mean of the
    episodes' quantiles."""

    def __init__(self) -> None:
        self.count = 0
        self.low: np.ndarray | None = None
        self.high: np.ndarray | None = None
        self.sums: dict[str, np.ndarray] = {}

    def add(self, s: dict[str, np.ndarray]) -> None:
        n = int(s["count"][0])
        self.count += n
        self.low = s["min"] if self.low is None else np.minimum(self.low, s["min"])
        self.high = s["max"] if self.high is None else np.maximum(self.high, s["max"])
        parts = {"mean": s["mean"], "square": s["std"] ** 2 + s["mean"] ** 2,
                 **{k: v for k, v in s.items() if k.startswith("q")}}
        for k, v in parts.items():
            self.sums[k] = self.sums.get(k, 0.0) + n * v

    def result(self) -> dict[str, list[float]]:
        mean = self.sums["mean"] / self.count
        std = np.sqrt(np.maximum(self.sums["square"] / self.count - mean**2, 0.0))
        out = {"min": self.low, "max": self.high, "mean": mean, "std": std, "count": np.array([self.count])}
        out.update({k: v / self.count for k, v in self.sums.items() if k.startswith("q")})
        return {k: np.asarray(v).tolist() for k, v in out.items()}  # JSON-ready; sliced per feature after


def episode_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-episode statistics of each column of ``values`` (n, d) float64."""
    qs = np.quantile(values, QUANTILES, axis=0)
    return {"min": values.min(axis=0), "max": values.max(axis=0), "mean": values.mean(axis=0),
            "std": values.std(axis=0), "count": np.array([len(values)]),
            **{f"q{round(q * 100):02d}": qs[i] for i, q in enumerate(QUANTILES)}}


@dataclass
class _Files:
    """Parquet files of one kind (data or episodes meta) under chunk/file names, rolled over by size."""

    root: Path
    pattern: str
    schema: pa.Schema
    limit_bytes: int = FILE_MB * 2**20
    at: int = 0  # file number across chunks
    bytes: int = 0
    writer: pq.ParquetWriter | None = None
    pending: list[pa.Table] = field(default_factory=list)  # tables of the next row group
    pending_rows: int = 0

    @property
    def where(self) -> tuple[int, int]:
        return self.at // CHUNKS_SIZE, self.at % CHUNKS_SIZE

    def roll(self) -> None:
        """Before the next write: close the current file when it is past the size limit."""
        if self.bytes >= self.limit_bytes:
            self.close()
            self.bytes, self.at = 0, self.at + 1

    def write(self, table: pa.Table) -> None:
        """Add rows to the current file; they go out in row groups of ``ROW_GROUP`` rows or more
        (an episode per row group would be thousands of tiny groups)."""
        self.pending.append(table)
        self.pending_rows += table.num_rows
        self.bytes += table.nbytes
        if self.pending_rows >= ROW_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self.pending:
            return
        if self.writer is None:
            chunk, file = self.where
            path = self.root / self.pattern.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, self.schema, compression="zstd")
        self.writer.write_table(pa.concat_tables(self.pending))
        self.pending, self.pending_rows = [], 0

    def close(self) -> None:
        self._flush()
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def abort(self) -> None:
        self.pending, self.pending_rows = [], 0
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class LeRobotWriter:
    """A LeRobot dataset folder at ``root``'s temp name; ``task(i)`` takes task i's rows in
    order (a :class:`relabel.writers.TaskWriter`), ``close`` writes meta/ and publishes."""

    def __init__(self, root: Path, obs_dim: int, act_dim: int, tasks: list[str], fps: int,
                 success: bool, info: dict[str, Any]):
        self.root = root
        self.tmp = temp_name(root)
        discard(self.tmp)
        self.tmp.mkdir(parents=True)
        self.tasks, self.fps, self.info = tasks, fps, info
        self.features = frame_features(obs_dim, act_dim, success)
        schema = pa.schema([pa.field(f.name, _arrow_type(f)) for f in self.features])
        self._data = _Files(self.tmp, DATA_PATH, schema)
        self._episodes = _Files(self.tmp, EPISODES_PATH, self._episode_schema())
        self._pending: list[dict[str, Any]] = []
        self._stats = _Stats()  # over all features' columns side by side (``_slices``)
        widths = np.cumsum([0] + [f.dim or 1 for f in self.features])
        self._slices = [slice(int(a), int(b)) for a, b in zip(widths[:-1], widths[1:], strict=True)]
        self.frames = 0
        self.episodes = 0
        self.task_episodes: dict[str, list[int]] = {}  # task -> [first episode, end]
        self._scores: pq.ParquetWriter | None = None

    def _episode_schema(self) -> pa.Schema:
        fields = [pa.field("episode_index", pa.int64()), pa.field("tasks", pa.list_(pa.string())),
                  pa.field("length", pa.int64()), pa.field("data/chunk_index", pa.int64()),
                  pa.field("data/file_index", pa.int64()), pa.field("dataset_from_index", pa.int64()),
                  pa.field("dataset_to_index", pa.int64()), pa.field("meta/episodes/chunk_index", pa.int64()),
                  pa.field("meta/episodes/file_index", pa.int64())]
        stats = ["min", "max", "mean", "std", "count", *(f"q{round(q * 100):02d}" for q in QUANTILES)]
        kind = {"count": pa.list_(pa.int64())}
        fields += [pa.field(f"stats/{f.name}/{s}", kind.get(s, pa.list_(pa.float64())))
                   for f in self.features for s in stats]
        return pa.schema(fields)

    def task(self, index: int) -> _TaskRows:
        self.task_episodes[self.tasks[index]] = [self.episodes, self.episodes]
        return _TaskRows(self, index)

    def add_episode(self, task_index: int, episode: pa.Table) -> tuple[int, int]:
        """Write one episode's frames; returns (episode_index, first global index)."""
        n = episode.num_rows
        k, start = self.episodes, self.frames
        frames = _frames(episode, self.features, task_index, k, start, self.fps)
        self._data.roll()
        chunk, file = self._data.where
        self._data.write(frames)
        record: dict[str, Any] = {
            "episode_index": k, "tasks": [self.tasks[task_index]], "length": n,
            "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": start, "dataset_to_index": start + n}
        # One pass over every feature's columns side by side, then each feature's slice.
        values = np.concatenate([_values(frames.column(f.name), f) for f in self.features], axis=1)
        stats = episode_stats(values)
        self._stats.add(stats)
        for f, part in zip(self.features, self._slices, strict=True):
            for key, value in stats.items():
                record[f"stats/{f.name}/{key}"] = (value if key == "count" else value[part]).tolist()
        self._pending.append(record)
        if len(self._pending) >= EPISODES_PER_GROUP:
            self._flush_episodes()
        self.episodes += 1
        self.frames += n
        self.task_episodes[self.tasks[task_index]][1] = self.episodes
        return k, start

    def _flush_episodes(self) -> None:
        if not self._pending:
            return
        self._episodes.roll()
        chunk, file = self._episodes.where
        for r in self._pending:
            r["meta/episodes/chunk_index"], r["meta/episodes/file_index"] = chunk, file
        self._episodes.write(pa.Table.from_pylist(self._pending, schema=self._episodes.schema))
        self._pending = []

    def add_scores(self, table: pa.Table) -> None:
        """Rows of the per-frame scores sidecar (same columns for every task)."""
        if self._scores is None:
            self._scores = pq.ParquetWriter(self.tmp / SCORES_FILE, table.schema, compression="zstd")
        self._scores.write_table(table)

    def close(self) -> None:
        self._data.close()
        self._flush_episodes()
        self._episodes.close()
        if self._scores is not None:
            self._scores.close()
        meta = self.tmp / "meta"
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": self.episodes,
            "total_frames": self.frames, "total_tasks": len(self.tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": FILE_MB, "video_files_size_in_mb": 200, "fps": self.fps,
            "splits": {"train": f"0:{self.episodes}"}, "data_path": DATA_PATH, "video_path": None,
            "features": {f.name: _describe(f) for f in self.features},
        }
        (meta / "info.json").write_text(json.dumps(info, indent=2))
        stats: dict[str, Any] = {}
        if self._stats.count:
            every = self._stats.result()
            stats = {f.name: {k: v if k == "count" else v[part] for k, v in every.items()}
                     for f, part in zip(self.features, self._slices, strict=True)}
        (meta / "stats.json").write_text(json.dumps(stats, indent=2))
        pq.write_table(tasks_table(self.tasks), meta / "tasks.parquet")
        relabel = {**self.info, "tasks": {t: {"episodes": r} for t, r in self.task_episodes.items()}}
        (meta / "relabel.json").write_text(json.dumps(relabel, indent=2))
        publish(self.tmp, self.root)

    def abort(self) -> None:
        for files in (self._data, self._episodes):
            files.abort()
        if self._scores is not None:
            self._scores.close()
        discard(self.tmp)


def tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet: ``task_index`` and the task string as the pandas index, as LeRobot
    writes it with pandas (readers take a frame's task string from that index)."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


class _TaskRows:
    """One task's effective rows, batch by batch, cut into episodes."""

    def __init__(self, writer: LeRobotWriter, index: int):
        self.writer, self.index = writer, index
        self._carry: list[pa.Table] = []  # rows of an episode not ended yet
        self.positions: list[tuple[int, int, int]] = []  # per episode: (episode_index, first index, length)

    def write(self, batch: pa.RecordBatch) -> None:
        table = pa.Table.from_batches([batch])
        ends = np.flatnonzero(batch.column("terminal").to_numpy(zero_copy_only=False)
                              | batch.column("timeout").to_numpy(zero_copy_only=False))
        start = 0
        for end in ends:
            self._carry.append(table.slice(start, int(end) + 1 - start))
            self._episode(pa.concat_tables(self._carry))
            self._carry, start = [], int(end) + 1
        if start < table.num_rows:
            self._carry.append(table.slice(start))

    def _episode(self, episode: pa.Table) -> None:
        k, first = self.writer.add_episode(self.index, episode)
        self.positions.append((k, first, episode.num_rows))

    def close(self) -> None:
        if self._carry:
            rows = sum(t.num_rows for t in self._carry)
            raise RuntimeError(f"task {self.writer.tasks[self.index]}: the last {rows} rows end with "
                               "neither terminal nor timeout")

    def abort(self) -> None:
        self._carry = []

    def keys(self) -> pa.Table:
        """``index``, ``episode_index``, ``frame_index`` of every frame written, in row order."""
        lengths = np.array([n for _, _, n in self.positions], dtype=np.int64)
        firsts = np.repeat(np.array([f for _, f, _ in self.positions], dtype=np.int64), lengths)
        episodes = np.repeat(np.array([k for k, _, _ in self.positions], dtype=np.int64), lengths)
        frame = np.arange(int(lengths.sum()), dtype=np.int64) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        return pa.table({"index": firsts + frame, "episode_index": episodes, "frame_index": frame,
                         "task_index": np.full(len(frame), self.index, dtype=np.int64)})


def _frames(episode: pa.Table, features: list[_Feature], task_index: int, k: int, start: int, fps: int
            ) -> pa.Table:
    """An episode's effective rows as LeRobot frames (columns in ``features`` order)."""
    n = episode.num_rows
    terminal = episode.column("terminal").to_numpy()
    frame = np.arange(n, dtype=np.int64)
    made: dict[str, Any] = {
        "observation.state": episode.column("obs"), "action": episode.column("action"),
        "next.observation.state": episode.column("next_obs"), "next.reward": episode.column("reward"),
        "next.done": episode.column("terminal"),
        "next.truncated": pa.array(episode.column("timeout").to_numpy() & ~terminal),
        "next.success": pa.array(episode.column("reward").to_numpy() == 1.0),
        "weight": episode.column("weight"), "shared": episode.column("shared"),
        "source_task": episode.column("source_task"), "row": episode.column("row"),
        "timestamp": pa.array((frame / fps).astype(np.float32)), "frame_index": pa.array(frame),
        "episode_index": pa.array(np.full(n, k, dtype=np.int64)), "index": pa.array(start + frame),
        "task_index": pa.array(np.full(n, task_index, dtype=np.int64)),
    }
    return pa.table({f.name: made[f.name] for f in features}).cast(
        pa.schema([pa.field(f.name, _arrow_type(f)) for f in features]))


def _values(column: pa.ChunkedArray, f: _Feature) -> np.ndarray:
    """(n, d) float64 of one frame column, for its statistics."""
    if f.dim is not None:
        return to_matrix(column).astype(np.float64)
    return column.to_numpy().astype(np.float64).reshape(-1, 1)
