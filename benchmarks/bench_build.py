"""Build speed and memory against the floor: pyarrow writing the same tables from numpy.

Source: AntMaze-shaped data (29-dim observations, 8-dim actions, 1000-step episodes) as a
D4RL-style flat HDF5 file (``--source hdf5``) or a Minari dataset with dict observations
(``--source minari``: ``observation`` 27 + ``achieved_goal`` 2), 3 goal tasks, undirected
random_chunks split, policies none and uds, Parquet.

- floor: the same per-task effective tables (same rows, same columns, same compression and
  dictionary settings as relabel's writer) written by pyarrow from numpy arrays already in
  memory; reading the source and splitting are not timed.
- relabel build (CLI): ``relabel build SPEC --quiet`` as a user runs it, a fresh process timed
  from start to exit (interpreter start, imports, reading, planning, writing, hashing).
- relabel build (api): ``relabel.api.build`` in a process, the call only.

Each side runs in its own process so that peak RSS is its own; the ratios of wall times are the
figures to read. ``--layout views`` adds the views layout's build (same spec, layout views).
``--layout stream`` builds views in memory and streamed (``output.stream``: one transitions shard
of 262144 rows at a time) and prints the streamed build's peak RSS as a ratio of the in-memory one.

``--spec SPEC`` measures a shipped spec instead (its source, tasks, reward and split; sharing set
to none + uds, Parquet, copies): one untimed build first warms the caches (the generated dataset,
the columnar cache of its read), then, alternated ``--repeat`` times, ``relabel build`` as a fresh
process against the floor of ``pyarrow.parquet.write_table`` of every output table read back,
with the writer's compression, dictionary and row-group settings; the ratio is the figure.

    python benchmarks/bench_build.py --rows 1000000 --source minari
    python benchmarks/bench_build.py --rows 1000000 --source hdf5 --layout stream
    python benchmarks/bench_build.py --spec specs/pointmaze_medium.yaml --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

OBS, ACT, TASKS, EPISODE = 29, 8, 3, 1000
RELABEL = str(Path(sys.executable).with_name("relabel"))


def _walk(rows: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(rows + 1, OBS)).astype(np.float32)
    obs[:, :2] = np.cumsum(rng.normal(scale=0.05, size=(rows + 1, 2)), axis=0)
    return obs, rng.uniform(-1, 1, (rows, ACT)).astype(np.float32)


def make_hdf5(path: Path, rows: int) -> None:
    import h5py

    obs, act = _walk(rows)
    timeouts = np.zeros(rows, bool)
    timeouts[EPISODE - 1 :: EPISODE] = True
    with h5py.File(path, "w") as f:
        f["observations"], f["next_observations"], f["actions"] = obs[:-1], obs[1:], act
        f["rewards"], f["terminals"], f["timeouts"] = np.zeros(rows, np.float32), np.zeros(rows, bool), timeouts


def make_minari(root: Path, rows: int) -> Path:
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    obs, act = _walk(rows + rows // EPISODE)  # T + 1 observations per episode
    buffers, at = [], 0
    for k in range(0, rows, EPISODE):
        t = min(EPISODE, rows - k)
        o = obs[at : at + t + 1]
        buffers.append(EpisodeBuffer(
            id=len(buffers), observations={"achieved_goal": o[:, :2], "observation": o[:, 2:]},
            actions=act[k : k + t], rewards=np.zeros(t, np.float32), terminations=np.zeros(t, bool),
            truncations=np.arange(t) == t - 1))
        at += t + 1
    box = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    rest = gym.spaces.Box(-np.inf, np.inf, (OBS - 2,), np.float32)
    space = gym.spaces.Dict({"achieved_goal": box, "observation": rest})
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    minari.create_dataset_from_buffers("bench/walk-v0", buffers, observation_space=space,
                                       action_space=gym.spaces.Box(-1, 1, (ACT,), np.float32), algorithm_name="walk")
    return root / "bench" / "walk-v0"


def spec_dict(source: dict, out: Path, layout: str) -> dict:
    position: str | list[int] = "achieved_goal" if source["kind"] == "minari" else [0, 2]
    spec = {
        "name": "bench", "source": source,
        "tasks": [{"name": f"g{i}", "goal": [float(i), 0.0]} for i in range(TASKS)],
        "reward": {"kind": "goal_reached", "radius": 0.5, "position": position},
        "split": {"kind": "random_chunks", "n_chunks": 1000, "seed": 0},
        "sharing": [{"kind": "none"}, {"kind": "uds"}],
        "output": {"dir": str(out), "formats": ["parquet"], "layout": "views" if layout == "stream" else layout,
                   **({"stream": True} if layout == "stream" else {})},
    }
    if source["kind"] == "minari":
        spec["observation"] = ["achieved_goal", "observation"]
    return spec


def run_floor(spec_path: Path, out: Path) -> float:
    """Same rows and columns, written by pyarrow from numpy already in memory (load not timed)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from relabel import api
    from relabel.spec import load_spec
    from relabel.table import vectors

    prep = api.prepare(load_spec(spec_path))
    c, tasks = prep.data.columns, prep.tasks
    t0 = time.perf_counter()
    for policy in ("none", "uds"):
        for i in range(TASKS):
            rows = np.flatnonzero(tasks == i)
            if policy == "uds":
                rows = np.r_[rows, np.flatnonzero(tasks != i)]
            table = pa.table({
                "obs": vectors(c.obs[rows]), "action": vectors(c.actions[rows]), "next_obs": vectors(c.next_obs[rows]),
                "reward": prep.labels.rewards[rows], "terminal": c.terminals[rows], "timeout": c.timeouts[rows],
                "weight": np.ones(len(rows), np.float32), "shared": tasks[rows] != i, "source_task": tasks[rows],
                "episode": c.episodes[rows], "step": c.steps[rows], "row": rows.astype(np.int64),
            })
            (out / policy).mkdir(parents=True, exist_ok=True)
            scalars = [f.name for f in table.schema if not pa.types.is_fixed_size_list(f.type)]
            pq.write_table(table, out / policy / f"g{i}.parquet", compression="zstd", use_dictionary=scalars,
                           row_group_size=262144)
    return time.perf_counter() - t0


def rewrite_outputs(out: Path, floor: Path) -> tuple[float, float]:
    """Wall and CPU seconds ``pq.write_table`` takes to write every Parquet table of ``out`` again
    (read back first, not timed) with the build writer's compression, dictionary and row-group
    settings."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from relabel.api import BATCH_ROWS

    wall = cpu = 0.0
    for path in sorted(out.glob("*/*.parquet")):
        table = pq.read_table(path)
        scalars = [f.name for f in table.schema if not pa.types.is_fixed_size_list(f.type)]
        target = floor / path.relative_to(out)
        target.parent.mkdir(parents=True, exist_ok=True)
        t0, c0 = time.perf_counter(), time.process_time()
        pq.write_table(table, target, compression="zstd", use_dictionary=scalars, row_group_size=BATCH_ROWS)
        wall, cpu = wall + time.perf_counter() - t0, cpu + time.process_time() - c0
    return wall, cpu


def child(which: str, spec_path: str, out: str) -> None:
    cpu = None
    if which == "rewrite":  # spec_path: the build's output folder, out: where to write again
        wall, cpu = rewrite_outputs(Path(spec_path), Path(out))
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    elif which == "floor":
        wall = run_floor(Path(spec_path), Path(out))
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    elif which == "api":
        from relabel import api

        t0 = time.perf_counter()
        api.build_file(spec_path, out=out)
        wall, peak = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    else:  # the CLI as a user runs it: a fresh process, start to exit
        t0 = time.perf_counter()
        subprocess.run([RELABEL, "build", spec_path, "--out", out, "--quiet"], check=True, capture_output=True)
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall, peak, cpu = time.perf_counter() - t0, usage.ru_maxrss * 1024, usage.ru_utime + usage.ru_stime
    print(json.dumps({"wall_s": wall, "peak_rss": peak, "cpu_s": cpu}))


def measure(which: str, spec: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, __file__, "--child", which, str(spec), str(out)],
                         check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--source", choices=["hdf5", "minari"], default="hdf5")
    ap.add_argument("--layout", choices=["copies", "views", "both", "stream"], default="copies")
    ap.add_argument("--repeat", type=int, default=1, help="alternate the sides this often; report the best")
    ap.add_argument("--spec", type=Path, help="measure this spec (none + uds, Parquet) on a warm cache")
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    if args.spec:
        bench_spec(args.spec, args.repeat)
        return
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.source == "hdf5":
            make_hdf5(tmp / "src.hdf5", args.rows)
            source = {"kind": "hdf5", "path": str(tmp / "src.hdf5")}
        else:
            source = {"kind": "minari", "path": str(make_minari(tmp / "minari", args.rows))}
        layouts = {"both": ["copies", "views"], "stream": ["views", "stream"]}.get(args.layout, [args.layout])
        specs = {}
        for layout in layouts:
            specs[layout] = tmp / f"spec-{layout}.yaml"
            specs[layout].write_text(yaml.safe_dump(spec_dict(source, tmp / f"out-{layout}", layout)))
        runs: dict[str, list[dict]] = {}
        for _ in range(args.repeat):  # alternated, so every side sees the same machine load
            runs.setdefault("floor", []).append(measure("floor", specs[layouts[0]], tmp / "floor"))
            for layout in layouts:
                runs.setdefault(f"cli {layout}", []).append(measure("cli", specs[layout], tmp / f"out-{layout}"))
                runs.setdefault(f"api {layout}", []).append(measure("api", specs[layout], tmp / f"out-{layout}"))
        report(args, runs, {k: folder_bytes(tmp / f"out-{k}") for k in layouts}, folder_bytes(tmp / "floor"))


def bench_spec(spec_path: Path, repeat: int) -> None:
    """The CLI build of ``spec_path`` (none + uds, Parquet) on a warm cache against the floor."""
    spec = yaml.safe_load(spec_path.read_text())
    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        spec["sharing"] = [{"kind": "none"}, {"kind": "uds"}]
        spec["output"] = {"dir": str(tmp / "out"), "formats": ["parquet"]}
        (tmp / "spec.yaml").write_text(yaml.safe_dump(spec))
        warm = measure("cli", tmp / "spec.yaml", tmp / "out")  # generates / caches what a first build reads
        runs: dict[str, list[dict]] = {"cli": [], "floor": []}
        for _ in range(repeat):  # alternated, so both sides see the same machine load
            runs["cli"].append(measure("cli", tmp / "spec.yaml", tmp / "out"))
            runs["floor"].append(measure("rewrite", tmp / "out", tmp / "floor"))
        rows = json.loads((tmp / "out" / "manifest.json").read_text())["source_rows"]
        size = folder_bytes(tmp / "out" / "none") + folder_bytes(tmp / "out" / "uds")
    cli, floor = (min(r["wall_s"] for r in runs[k]) for k in ("cli", "floor"))
    print(f"spec={spec_path} source_rows={rows} policies=none,uds format=parquet(zstd) repeat={repeat} (best of); "
          f"load average {load[0]:.1f} before, {os.getloadavg()[0]:.1f} after, {os.cpu_count()} CPUs")
    print(f"first build (warms the caches)          {warm['wall_s']:8.2f} s")
    print(f"floor (write_table of the outputs)      {floor:8.2f} s   {size / 2**20:8.1f} MiB on disk")
    print(f"relabel build (CLI, warm cache)         {cli:8.2f} s   ratio {cli / floor:.2f}x   "
          f"peak RSS {min(r['peak_rss'] for r in runs['cli']) / 2**20:7.0f} MiB")
    ratios = [c["wall_s"] / f["wall_s"] for c, f in zip(runs["cli"], runs["floor"], strict=True)]
    print("per repeat (wall): " + ", ".join(f"{r:.2f}x" for r in ratios) + f"; median {np.median(ratios):.2f}x")
    cli_cpu, floor_cpu = (min(r["cpu_s"] for r in runs[k]) for k in ("cli", "floor"))
    print(f"CPU seconds (user + system, best of): build {cli_cpu:.2f}, floor {floor_cpu:.2f}, "
          f"ratio {cli_cpu / floor_cpu:.2f}x (the load moves it less than wall time)")


def report(args: argparse.Namespace, runs: dict[str, list[dict]], sizes: dict[str, int], floor_bytes: int) -> None:
    best = {k: min(v, key=lambda r: r["wall_s"]) for k, v in runs.items()}
    floor = best["floor"]["wall_s"]
    print(f"rows={args.rows} source={args.source} obs={OBS} act={ACT} tasks={TASKS} policies=none,uds "
          f"format=parquet(zstd) repeat={args.repeat} (best of)")
    print(f"floor (pyarrow writes from memory)  {floor:8.2f} s   {floor_bytes / 2**20:8.1f} MiB on disk")
    for key, r in best.items():
        if key == "floor":
            continue
        layout = key.split()[1]
        print(f"relabel build ({key:<12})        {r['wall_s']:8.2f} s   ratio {r['wall_s'] / floor:.2f}x   "
              f"peak RSS {r['peak_rss'] / 2**20:7.0f} MiB   {sizes[layout] / 2**20:8.1f} MiB on disk")
    for side in ("cli", "api"):
        if f"{side} stream" in best:
            s, v = best[f"{side} stream"], best[f"{side} views"]
            print(f"streamed / in-memory views ({side}): peak RSS {s['peak_rss'] / v['peak_rss']:.2f}x "
                  f"({s['peak_rss'] / 2**20:.0f} vs {v['peak_rss'] / 2**20:.0f} MiB), "
                  f"wall {s['wall_s'] / v['wall_s']:.2f}x")


if __name__ == "__main__":
    main()
