"""The transitions table: one row per transition, episode-ordered, as an Arrow table.

How rows line up with an episode of T steps (Minari stores T + 1 observations)::

    step t    :   0     1    ...   T-1
    obs       :   o0    o1   ...   o(T-1)
    action    :   a0    a1   ...   a(T-1)
    next_obs  :   o1    o2   ...   oT          <- never taken from another episode
    reward    :   r0    r1   ...   r(T-1)      <- label for the row's own task only
    terminal  :   .     .    ...   term(T-1)   <- set where the episode terminated
    timeout   :   .     .    ...   trunc(T-1)  <- set where it was cut off
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa


def vector_type(dim: int) -> pa.DataType:
    return pa.list_(pa.float32(), dim)


def _step_fields(obs_dim: int, act_dim: int) -> list[pa.Field]:
    """The columns every table shares: one transition and its end flags."""
    return [
        pa.field("obs", vector_type(obs_dim)),
        pa.field("action", vector_type(act_dim)),
        pa.field("next_obs", vector_type(obs_dim)),
        pa.field("reward", pa.float32()),
        pa.field("terminal", pa.bool_()),
        pa.field("timeout", pa.bool_()),
    ]


def effective_schema(obs_dim: int, act_dim: int) -> pa.Schema:
    """Schema of one task's effective dataset as the writers write it (see docs/CONTRACTS.md)."""
    return pa.schema(_step_fields(obs_dim, act_dim) + [
        pa.field("weight", pa.float32()),
        pa.field("shared", pa.bool_()),
        pa.field("source_task", pa.int16()),
        pa.field("episode", pa.int64()),
        pa.field("step", pa.int32()),
        pa.field("row", pa.int64()),
    ])


def vectors(values: np.ndarray) -> pa.FixedSizeListArray:
    """(n, d) float array -> fixed_size_list<float32>[d] without a per-row copy."""
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(arrow_array(flat), values.shape[1])


def arrow_array(values: np.ndarray) -> pa.Array:
    """(n,) numeric or bool array -> the Arrow array ``pa.array(values)`` makes, with no nulls.

    Numbers are wrapped without a copy, bools packed into Arrow's bitmap. ``pa.array`` asks
    pandas whether a numpy array is categorical, which imports pandas (0.5-1 s of a fresh
    build's start) although nothing here uses it.
    """
    values = np.ascontiguousarray(values)
    if values.dtype == np.bool_:
        bits = np.packbits(values, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(values), [None, pa.py_buffer(bits)])
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), len(values), [None, pa.py_buffer(values)])


def to_matrix(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """fixed_size_list<float32>[d] column -> (n, d) float32 array."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    dim = column.type.list_size
    return column.flatten().to_numpy(zero_copy_only=False).reshape(-1, dim)


@dataclass(frozen=True)
class Columns:
    """Numpy columns of a source table, before they become Arrow."""

    obs: np.ndarray  # (n, obs_dim) float32
    actions: np.ndarray  # (n, act_dim) float32
    next_obs: np.ndarray  # (n, obs_dim) float32
    rewards: np.ndarray  # (n,) float32
    terminals: np.ndarray  # (n,) bool
    timeouts: np.ndarray  # (n,) bool
    episodes: np.ndarray  # (n,) int64
    steps: np.ndarray  # (n,) int32


def segment_ends(rows: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """(m,) bool for an effective row list: True where the next row does not continue this one.

    ``rows`` are source row indices in write order; ``episodes`` the source episode ids of those
    rows. A row continues into the next only when the next is the very next source row of the
    same episode, so readers that follow rows as episodes never join unrelated transitions.
    """
    ends = np.ones(len(rows), dtype=bool)
    if len(rows) > 1:
        ends[:-1] = (rows[1:] != rows[:-1] + 1) | (episodes[1:] != episodes[:-1])
    return ends
