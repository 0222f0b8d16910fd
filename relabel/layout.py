"""The two layouts of a build folder: ``copies`` and ``views``.

``copies`` writes one self-contained Parquet file per (policy, task): every shared row is a
full copy, so the folder grows with tasks x rows. ``views`` writes the source transitions once,
as sharded Parquet, and per (policy, task) only a label table that points into them::

    OUT/transitions/part-00000.parquet   obs, action, next_obs, episode, step, row   (rows 0 .. S-1)
    OUT/transitions/part-00001.parquet   ...                                          (rows S .. 2S-1)
    OUT/<policy>/<task>.labels.parquet   row, reward, terminal, timeout, weight, shared, source_task

A label row's ``row`` is the source row id, i.e. the position in the transitions (shard
``row // S``, local row ``row % S``). Joining a task's labels with the transitions gives the
rows of its copies file, column for column and in the same order: :func:`task_batches` does
that join, so exports, rescoring and the trainer read both layouts the same way.
"""

from __future__ import annotations

import shutil
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from relabel.contract import is_views, read_manifest
from relabel.table import Columns, effective_schema, segment_ends, to_matrix, vectors
from relabel.writers import publish, temp_name, write_all
from relabel.writers.parquet import ParquetWriter

TRANSITIONS_DIR = "transitions"
SHARD_ROWS = 262144  # rows per transitions shard, ~37 MB at 29-dim obs
ROW_GROUP_ROWS = 65536  # rows per Parquet row group of a shard: the unit of work of a Ray actor
BATCH_ROWS = 262144
LABEL_COLUMNS = ("row", "reward", "terminal", "timeout", "weight", "shared", "source_task")
VECTOR_COLUMNS = ("obs", "action", "next_obs")
STORE_COLUMNS = (*VECTOR_COLUMNS, "episode", "step")


def label_schema() -> pa.Schema:
    """Schema of ``OUT/<policy>/<task>.labels.parquet``."""
    return pa.schema([
        pa.field("row", pa.int64()),
        pa.field("reward", pa.float32()),
        pa.field("terminal", pa.bool_()),
        pa.field("timeout", pa.bool_()),
        pa.field("weight", pa.float32()),
        pa.field("shared", pa.bool_()),
        pa.field("source_task", pa.int16()),
    ])


def transitions_schema(obs_dim: int, act_dim: int) -> pa.Schema:
    """Schema of a transitions shard."""
    full = effective_schema(obs_dim, act_dim)
    return pa.schema([full.field(n) for n in (*VECTOR_COLUMNS, "episode", "step", "row")])


# --- writing -----------------------------------------------------------------------------------


def write_transitions(out: Path, cols: Columns, shard_rows: int | None, engine: Any) -> dict[str, Any]:
    """Write the source transitions once as shards, into a temp folder renamed when complete.

    Each shard is one unit of work of ``engine`` (:class:`relabel.engines.Engine`; the local one
    writes them one after another). Returns the manifest's ``transitions`` entry:
    ``{dir, shard_rows, rows, shards}``.
    """
    shard_rows = shard_rows or SHARD_ROWS
    final = out / TRANSITIONS_DIR
    tmp = temp_name(final)
    shutil.rmtree(tmp, ignore_errors=True)
    n = len(cols.rewards)
    shards = [(tmp / f"part-{k:05d}.parquet", start, min(n, start + shard_rows), ROW_GROUP_ROWS)
              for k, start in enumerate(range(0, max(n, 1), shard_rows))]
    try:
        engine.map(write_shard, cols, shards)
        publish(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"dir": TRANSITIONS_DIR, "shard_rows": shard_rows, "rows": n,
            "shards": [f"{TRANSITIONS_DIR}/{path.name}" for path, *_ in shards]}


def write_shard(cols: Columns, path: Path, start: int, stop: int, row_group_rows: int, offset: int = 0) -> None:
    """Rows ``start .. stop - 1`` of ``cols`` as one shard, a row group per ``row_group_rows``
    rows (an empty source: one empty shard); ``cols`` start at source row ``offset``."""
    schema = transitions_schema(cols.obs.shape[1], cols.actions.shape[1])

    def groups() -> Iterator[pa.RecordBatch]:  # one row group each
        for g in range(start, max(stop, start + 1), row_group_rows):
            part = slice(g, min(stop, g + row_group_rows))
            yield pa.RecordBatch.from_arrays([
                vectors(cols.obs[part]), vectors(cols.actions[part]), vectors(cols.next_obs[part]),
                pa.array(cols.episodes[part]), pa.array(cols.steps[part]),
                pa.array(np.arange(part.start + offset, part.stop + offset, dtype=np.int64)),
            ], schema=schema)  # fmt: skip

    write_all(ParquetWriter(path, schema, {"layout": "views", "first_row": str(start + offset)}), groups())


def remove_transitions(out: Path) -> None:
    """A copies build drops the transitions of an earlier views build of the folder."""
    if (out / TRANSITIONS_DIR).is_dir():
        shutil.rmtree(out / TRANSITIONS_DIR)


def label_batches(cols: Columns, plan: Any, batch_rows: int = BATCH_ROWS, ends: np.ndarray | None = None,
                  offset: int = 0) -> Iterator[pa.RecordBatch]:
    """A plan's label rows (the label schema), in plan order: the same labels as copies write.

    ``ends``: (m,) bool segment ends of the plan's rows (default: :func:`segment_ends` of the
    plan); ``offset``: the source row of ``cols``' first row (a shard of a streamed source)."""
    if ends is None:
        ends = segment_ends(plan.rows, cols.episodes[plan.rows])
    schema = label_schema()
    for start in range(0, len(plan.rows), batch_rows):
        sl = slice(start, start + batch_rows)
        rows, terminal = plan.rows[sl], plan.terminals[sl]
        timeout = (cols.timeouts[rows] | ends[sl]) & ~terminal
        yield pa.RecordBatch.from_arrays([
            pa.array(rows.astype(np.int64) + offset), pa.array(plan.rewards[sl]), pa.array(terminal),
            pa.array(timeout), pa.array(plan.weights[sl]), pa.array(plan.shared[sl]),
            pa.array(plan.source_tasks[sl]),
        ], schema=schema)


def write_labels(path: Path, cols: Columns, plan: Any, meta: dict[str, str], advance: Any = None) -> None:
    """One (policy, task) label table, published when complete."""
    write_label_batches(path, label_batches(cols, plan), meta, advance)


def write_label_batches(path: Path, batches: Iterable[pa.RecordBatch], meta: dict[str, str],
                        advance: Any = None) -> None:
    """A label table from its batches (a row group each), published when complete."""

    def counted() -> Iterator[pa.RecordBatch]:
        for batch in batches:
            yield batch
            if advance:
                advance(batch.num_rows)

    write_all(ParquetWriter(path, label_schema(), {**meta, "layout": "views"}), counted())


# --- reading -----------------------------------------------------------------------------------


class TransitionStore:
    """The transitions of a views build, gathered by source row; keeps the last shards read."""

    def __init__(self, out: Path, manifest: dict[str, Any], keep: int = 2) -> None:
        entry = manifest["transitions"]
        self.out, self.paths = Path(out), list(entry["shards"])
        self.shard_rows, self.rows = int(entry["shard_rows"]), int(entry["rows"])
        self.keep = keep
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()

    def shard(self, k: int) -> dict[str, np.ndarray]:
        """Columns of shard ``k`` as numpy: vectors (m, d), scalars (m,)."""
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        table = pq.read_table(self.out / self.paths[k], columns=list(STORE_COLUMNS))
        arrays = {n: to_matrix(table.column(n)) for n in VECTOR_COLUMNS}
        arrays.update(episode=table.column("episode").to_numpy(), step=table.column("step").to_numpy())
        self._cache[k] = arrays
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return arrays

    def gather(self, rows: np.ndarray, columns: Sequence[str] = STORE_COLUMNS) -> dict[str, np.ndarray]:
        """Columns of the given source rows, in the order given."""
        if len(rows) and (rows.min() < 0 or rows.max() >= self.rows):
            raise IndexError(f"source row out of range 0..{self.rows - 1}")
        shard_of = rows // self.shard_rows
        out: dict[str, np.ndarray] = {}
        for k in np.unique(shard_of):
            sel = np.flatnonzero(shard_of == k)
            local = rows[sel] - k * self.shard_rows
            arrays = self.shard(int(k))
            for name in columns:
                if name not in out:
                    src = arrays[name]
                    out[name] = np.empty((len(rows), *src.shape[1:]), src.dtype)
                out[name][sel] = arrays[name][local]
        return out

    def load_all(self, columns: Sequence[str] = VECTOR_COLUMNS) -> dict[str, np.ndarray]:
        """Every source row of the given columns, read shard by shard into one array each."""
        parts = [pq.read_table(self.out / p, columns=list(columns)) for p in self.paths]
        return {n: np.concatenate([to_matrix(t.column(n)) for t in parts]) for n in columns}


def task_batches(out: Path, manifest: dict[str, Any], rel: str, columns: Sequence[str] | None = None,
                 batch_rows: int = BATCH_ROWS, store: TransitionStore | None = None
                 ) -> Iterator[pa.RecordBatch]:
    """A task's rows as record batches of the effective schema (or of ``columns`` only), in file
    order, from either layout: copies are read as written, views are joined."""
    path = Path(out) / rel
    if not is_views(manifest):
        yield from pq.ParquetFile(path).iter_batches(batch_size=batch_rows, columns=columns)
        return
    schema = effective_schema(manifest["obs_dim"], manifest["act_dim"])
    names = list(columns) if columns is not None else schema.names
    store = store or TransitionStore(out, manifest)
    wanted = [n for n in names if n in STORE_COLUMNS]
    for labels in pq.ParquetFile(path).iter_batches(batch_size=batch_rows):
        rows = labels.column("row").to_numpy()
        joined = store.gather(rows, wanted) if wanted else {}
        arrays = [_arrow(joined[n]) if n in joined else labels.column(n) for n in names]
        yield pa.RecordBatch.from_arrays(arrays, schema=pa.schema([schema.field(n) for n in names]))


def _arrow(values: np.ndarray) -> pa.Array:
    return vectors(values) if values.ndim == 2 else pa.array(values)


def read_task_table(out: Path, manifest: dict[str, Any], rel: str) -> pa.Table:
    """A task's whole effective table from either layout."""
    batches = list(task_batches(out, manifest, rel))
    schema = effective_schema(manifest["obs_dim"], manifest["act_dim"])
    return pa.Table.from_batches(batches, schema=batches[0].schema if batches else schema)


def read_oracle(out: Path, policy: str, task: str) -> np.ndarray | None:
    """(m,) true reward of each row of a rescored policy's task file
    (``OUT/<policy>/oracle/<task>.parquet``), where the build wrote it."""
    path = out / policy / "oracle" / f"{task}.parquet"
    return pq.read_table(path).column(0).to_numpy() if path.exists() else None


def file_batches(path: Path, columns: Sequence[str], batch_rows: int = BATCH_ROWS) -> Iterator[pa.RecordBatch]:
    """Batches of ``columns`` of a task file named by path (``OUT/<policy>/<file>``), either layout."""
    path = Path(path)
    meta = pq.read_schema(path).metadata or {}
    if meta.get(b"layout") != b"views":
        yield from pq.ParquetFile(path).iter_batches(batch_size=batch_rows, columns=list(columns))
        return
    out = path.parent.parent
    yield from task_batches(out, read_manifest(out).dump(), str(path.relative_to(out)), columns, batch_rows)
