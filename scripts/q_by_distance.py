"""Diagnostic: mean critic Q of a task's own rows by distance of the row to the task's goal.

If the value of reaching the goal has propagated, Q rises as rows get closer to the goal.

    python scripts/q_by_distance.py BUILD RUN_DIR [--policy none] [--bins 0,0.5,1,2,3,5,8]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from relabel.scoring import load_critic
from relabel.table import to_matrix


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("build", type=Path)
    ap.add_argument("run", type=Path)
    ap.add_argument("--policy", default="none")
    ap.add_argument("--bins", default="0,0.5,1,2,3,5,8")
    ap.add_argument("--rows", type=int, default=50000)
    args = ap.parse_args()
    manifest = json.loads((args.build / "manifest.json").read_text())
    critic = load_critic(args.run / "critic")
    edges = [float(x) for x in args.bins.split(",")]
    print(f"run {args.run} (critic step {critic.meta.get('step')})")
    print("task".ljust(14) + "".join(f"d<{hi:<6g}" for hi in edges[1:]))
    for i, task in enumerate(manifest["tasks"]):
        goal = np.asarray(manifest["spec"]["tasks"][i]["goal"], np.float32)
        t = pq.read_table(args.build / args.policy / f"{task}.parquet", columns=["obs", "action", "shared"])
        own = ~t.column("shared").to_numpy()
        obs, act = to_matrix(t.column("obs"))[own][: args.rows], to_matrix(t.column("action"))[own][: args.rows]
        q = critic(obs, act, i)
        dist = np.linalg.norm(obs[:, :2] - goal, axis=1)
        cells = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = (dist >= lo) & (dist < hi)
            cells.append(f"{q[sel].mean():8.2f}" if sel.any() else "       -")
        print(task.ljust(14) + "".join(cells))


if __name__ == "__main__":
    main()
