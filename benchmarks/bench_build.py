"""Build speed and memory against the floor: pyarrow writing the same tables from numpy.

Source: a D4RL-style flat HDF5 file shaped like AntMaze (29-dim observations, 8-dim actions,
1000-step episodes), 3 goal tasks, undirected random_chunks split, policies none and uds, Parquet.
Floor: the same per-task effective tables (same rows, same columns, same compression) written
with pyarrow straight from numpy arrays already in memory. Each side runs in its own process so
that peak RSS is its own; the ratio of wall times is the figure to read.

    python benchmarks/bench_build.py --rows 1000000
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OBS, ACT, TASKS = 29, 8, 3


def make_source(path: Path, rows: int) -> None:
    import h5py

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(rows + 1, OBS)).astype(np.float32)
    obs[:, :2] = np.cumsum(rng.normal(scale=0.05, size=(rows + 1, 2)), axis=0)
    timeouts = np.zeros(rows + 1, bool)
    timeouts[999::1000] = True
    with h5py.File(path, "w") as f:
        f["observations"] = obs[:-1]
        f["next_observations"] = obs[1:]
        f["actions"] = rng.uniform(-1, 1, (rows, ACT)).astype(np.float32)
        f["rewards"] = np.zeros(rows, np.float32)
        f["terminals"] = np.zeros(rows, bool)
        f["timeouts"] = timeouts[:-1]


def spec_dict(src: Path, out: Path) -> dict:
    return {
        "name": "bench", "source": {"kind": "hdf5", "path": str(src)},
        "tasks": [{"name": f"g{i}", "goal": [float(i), 0.0]} for i in range(TASKS)],
        "reward": {"kind": "goal_reached", "radius": 0.5, "position": [0, 2]},
        "split": {"kind": "random_chunks", "n_chunks": 1000, "seed": 0},
        "sharing": [{"kind": "none"}, {"kind": "uds"}],
        "output": {"dir": str(out), "formats": ["parquet"]},
    }


def run_ours(src: Path, out: Path) -> None:
    from relabel import api
    from relabel.spec import parse_spec

    api.build(parse_spec(spec_dict(src, out)))


def run_floor(src: Path, out: Path) -> None:
    """Same rows and columns, written by pyarrow from numpy already in memory (load not timed)."""
    import h5py
    import pyarrow as pa
    import pyarrow.parquet as pq

    from relabel.table import vectors

    with h5py.File(src) as f:
        obs, nxt, act = f["observations"][:], f["next_observations"][:], f["actions"][:]
        timeouts = f["timeouts"][:]
    n = len(obs)
    bounds = np.linspace(0, n, 1001).astype(np.int64)
    deal = np.random.default_rng(0).permutation(np.arange(1000) % TASKS)
    tasks = np.repeat(deal, np.diff(bounds)).astype(np.int16)
    episodes = np.cumsum(np.r_[0, timeouts[:-1]]).astype(np.int64)
    steps = np.zeros(n, np.int32)
    t0 = time.perf_counter()
    for policy in ("none", "uds"):
        for i in range(TASKS):
            rows = np.flatnonzero(tasks == i)
            if policy == "uds":
                rows = np.r_[rows, np.flatnonzero(tasks != i)]
            table = pa.table({
                "obs": vectors(obs[rows]), "action": vectors(act[rows]), "next_obs": vectors(nxt[rows]),
                "reward": np.zeros(len(rows), np.float32), "terminal": np.zeros(len(rows), bool),
                "timeout": timeouts[rows], "weight": np.ones(len(rows), np.float32),
                "shared": tasks[rows] != i, "source_task": tasks[rows], "episode": episodes[rows],
                "step": steps[rows], "row": rows.astype(np.int64),
            })
            (out / policy).mkdir(parents=True, exist_ok=True)
            pq.write_table(table, out / policy / f"g{i}.parquet", compression="zstd")
    print(json.dumps({"write_s": time.perf_counter() - t0}))


def child(which: str, src: str, out: str) -> None:
    t0 = time.perf_counter()
    extra = {}
    if which == "ours":
        run_ours(Path(src), Path(out))
    else:
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            run_floor(Path(src), Path(out))
        extra = json.loads(buf.getvalue())
    wall = extra.get("write_s", time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"wall_s": wall, "peak_rss": peak}))


def measure(which: str, src: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, __file__, "--child", which, str(src), str(out)],
                         check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        src = tmp / "src.hdf5"
        make_source(src, args.rows)
        base = subprocess.run([sys.executable, "-c",
                               "import resource, relabel.api, h5py, pyarrow.parquet;"
                               "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss*1024)"],
                              check=True, capture_output=True, text=True)
        idle = int(base.stdout.strip())
        floor = measure("floor", src, tmp / "floor")
        ours = measure("ours", src, tmp / "ours")
        table_bytes = args.rows * (2 * OBS + ACT) * 4 + args.rows * (4 + 1 + 1 + 8 + 4 + 2)
        print(f"rows={args.rows} obs={OBS} act={ACT} tasks={TASKS} policies=none,uds format=parquet(zstd)")
        print(f"source table size       {table_bytes / 2**20:8.1f} MiB")
        print(f"floor (pyarrow writes)  {floor['wall_s']:8.2f} s")
        print(f"relabel build           {ours['wall_s']:8.2f} s   ratio {ours['wall_s'] / floor['wall_s']:.2f}x")
        over = ours["peak_rss"] - idle
        print(f"build peak RSS above an idle interpreter {over / 2**20:8.1f} MiB = "
              f"{over / table_bytes:.2f}x the source table")


if __name__ == "__main__":
    main()
