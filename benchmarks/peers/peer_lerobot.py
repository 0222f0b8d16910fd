"""Peer check: the real ``lerobot`` package loads our LeRobot export and reads every frame.

In this venv the build is exported (``relabel export OUT --format lerobot --policy P``, unless
``--export`` names a finished export); then, in lerobot's own venv
(``benchmarks/peers/lerobot_venv.sh``), ``LeRobotDataset(repo_id, root=...)`` opens it offline
and every frame is read as a LeRobot trainer reads it (``dataset[i]``, tensors). Each frame is
checked against the export's Parquet, read there with pyarrow: its episode and frame index, its
task string, reward, done flags, weight and state. Then one task's episodes are opened alone
(``episodes=``, from ``meta/relabel.json``), and a ``DataLoader`` batch is drawn. The result
goes to ``DEST/peer_lerobot.json``; any mismatch exits non-zero.

    python benchmarks/peers/peer_lerobot.py runs/pointmaze_medium --policy uds --dest results/peers/lerobot
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_worker(args: argparse.Namespace) -> dict:
    """In lerobot's venv: open the export with LeRobotDataset and read every frame."""
    import lerobot
    import numpy as np
    import pyarrow.parquet as pq
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(args.export)
    start = time.perf_counter()
    ds = LeRobotDataset(f"relabel/{root.name}", root=root)
    frames = pq.read_table(sorted((root / "data").glob("*/*.parquet"))).sort_by("index")
    info = json.loads((root / "meta" / "info.json").read_text())
    relabel = json.loads((root / "meta" / "relabel.json").read_text())
    tasks = list(relabel["tasks"])
    problems: list[str] = []
    if len(ds) != frames.num_rows or ds.num_episodes != info["total_episodes"]:
        problems.append(f"{len(ds)} frames, {ds.num_episodes} episodes; the files have {frames.num_rows}, "
                        f"{info['total_episodes']}")
    expected = {k: frames.column(k).to_numpy() for k in
                ("episode_index", "frame_index", "task_index", "next.reward", "next.done", "next.truncated", "weight")}
    states = np.stack(frames.column("observation.state").to_numpy(zero_copy_only=False))
    for i in range(len(ds)):
        item = ds[i]
        for key, values in expected.items():
            if item[key].item() != values[i]:
                problems.append(f"frame {i}: {key} {item[key].item()} != {values[i]}")
        if item["task"] != tasks[expected["task_index"][i]]:
            problems.append(f"frame {i}: task {item['task']!r}")
        if not np.array_equal(item["observation.state"].numpy(), states[i]):
            problems.append(f"frame {i}: observation.state differs")
        if len(problems) > 20:
            break
    read_s = time.perf_counter() - start
    first, end = relabel["tasks"][tasks[-1]]["episodes"]
    one_task = LeRobotDataset(f"relabel/{root.name}", root=root, episodes=list(range(first, end)))
    in_task = int((expected["task_index"] == len(tasks) - 1).sum())
    if len(one_task) != in_task or any(one_task[j]["task"] != tasks[-1] for j in range(len(one_task))):
        problems.append(f"episodes of {tasks[-1]}: {len(one_task)} frames, expected {in_task}")
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True)))
    return {"peer": f"lerobot {lerobot.__version__}", "export": str(root), "frames": len(ds),
            "episodes": ds.num_episodes, "tasks": tasks, "read_seconds": round(read_s, 1),
            "batch_keys": sorted(batch), "problems": problems}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", nargs="?", help="a relabel build folder (omit with --export)")
    parser.add_argument("--policy", default="uds")
    parser.add_argument("--export", help="a LeRobot export folder already written (skips the export)")
    parser.add_argument("--dest", required=True)
    parser.add_argument("--load-worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.load_worker:
        print(json.dumps(load_worker(args)))
        return
    Path(args.dest).mkdir(parents=True, exist_ok=True)
    if args.export is None:
        if args.out is None:
            parser.error("give a build folder or --export")
        from relabel.export import export_build

        [args.export] = export_build(Path(args.out), "lerobot", Path(args.dest) / "export", [args.policy])
    made = subprocess.run(["bash", str(ROOT / "benchmarks/peers/lerobot_venv.sh")], capture_output=True, text=True)
    if made.returncode != 0:
        raise SystemExit(f"could not make the lerobot venv:\n{made.stderr[-2000:]}")
    peer_python = made.stdout.strip().splitlines()[-1]
    cmd = [peer_python, __file__, "--load-worker", "--export", str(Path(args.export).resolve()), "--dest", args.dest]
    done = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": "", "HF_HUB_OFFLINE": "1"},
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"lerobot could not read the export (exit {done.returncode}):\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["command"] = " ".join(sys.argv)
    from relabel.manifest import write_json  # the project's venv: atomic, so a present file is whole

    write_json(Path(args.dest) / "peer_lerobot.json", result)
    print(json.dumps({k: result[k] for k in ("peer", "frames", "episodes", "read_seconds", "problems")}))
    if result["problems"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
