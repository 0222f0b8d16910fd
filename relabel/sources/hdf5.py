"""Read a D4RL-style flat HDF5 file into columns.

Episodes are the runs between rows whose ``terminals`` or ``timeouts`` is set. Where the file
has no ``next_observations``, a row's next observation is the following row's observation
within the same episode; the last row of an episode that was cut off (timeout) has no known
successor and is dropped, as D4RL's ``qlearning_dataset`` does, and a terminal row keeps its own
observation as ``next_obs`` (never read: nothing bootstraps past a terminal).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relabel.errors import SourceError
from relabel.sources.base import SourceData, fingerprint_arrays
from relabel.table import Columns

REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")


def read_hdf5(path: str) -> SourceData:
    """Read a flat file; raises SourceError naming the file and the missing or bad key."""
    import h5py

    p = Path(path)
    if not p.exists():
        raise SourceError(f"{path}: no such file")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise SourceError(f"{path}: not an HDF5 file ({exc})") from None
    with f:
        missing = [k for k in REQUIRED if k not in f]
        if missing:
            raise SourceError(f"{path}: missing key {missing[0]!r} (needs {', '.join(REQUIRED)})")
        obs = np.asarray(f["observations"], dtype=np.float32)
        n = len(obs)
        arrays = {k: np.asarray(f[k]) for k in REQUIRED[1:]}
        nxt = np.asarray(f["next_observations"], np.float32) if "next_observations" in f else None
        oracle = {}
        if "infos/oracle" in f:
            oracle = {k: np.asarray(v, np.float32) for k, v in f["infos/oracle"].items()}
    for k, v in [*arrays.items(), *oracle.items()]:
        if len(v) != n:
            raise SourceError(f"{path}: {k} has {len(v)} rows, observations has {n}")
    obs = obs.reshape(n, -1)
    terminals = arrays["terminals"].astype(bool).reshape(n)
    timeouts = arrays["timeouts"].astype(bool).reshape(n)
    ends = terminals | timeouts
    ends[-1] = True
    episodes = np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)
    starts = np.concatenate([[True], ends[:-1]])
    steps = _steps_since(starts)
    keep = np.ones(n, dtype=bool)
    if nxt is None:
        nxt = np.empty_like(obs)
        nxt[:-1] = obs[1:]
        nxt[terminals] = obs[terminals]
        keep = ~ends | terminals
        timeouts = timeouts.copy()
        # The row before a dropped timeout row becomes the episode's last row.
        prev = np.flatnonzero(ends & ~terminals) - 1
        prev = prev[(prev >= 0) & ~ends[np.clip(prev, 0, None)]]
        timeouts[prev] = True
    else:
        nxt = nxt.reshape(n, -1)
        timeouts = timeouts | (ends & ~terminals)
    cols = Columns(
        obs=obs[keep],
        actions=arrays["actions"].astype(np.float32).reshape(n, -1)[keep],
        next_obs=nxt[keep],
        rewards=arrays["rewards"].astype(np.float32).reshape(n)[keep],
        terminals=terminals[keep],
        timeouts=timeouts[keep],
        episodes=episodes[keep],
        steps=steps[keep],
    )
    if not len(cols.rewards):
        raise SourceError(f"{path}: no transitions")
    fp = fingerprint_arrays(cols.obs, cols.actions, cols.rewards, cols.episodes)
    return SourceData(cols, None, {k: v[keep] for k, v in oracle.items()}, fp, str(path))


def _steps_since(starts: np.ndarray) -> np.ndarray:
    idx = np.arange(len(starts))
    last_start = np.maximum.accumulate(np.where(starts, idx, 0))
    return (idx - last_start).astype(np.int32)
