"""Grid throughput of the trainer engine: this checkout against another commit's engine.

A grid of R runs (default 15) trained as one stacked ensemble, at one of two shapes:

- ``experiments``: the configs in ``experiments/`` (2x128 MLPs, 3 tasks x 32 rows, 4 sampled
  actions per source);
- ``paper``: the paper profile (3x256 MLPs, 3 tasks x 128 rows, 10 sampled actions per source);
- ``iql-grid``: the IQL grids of ``RESULTS.md`` (``experiments/learner/iql_grid.yaml``: 2x256 MLPs,
  4 tasks x 128 rows, Meta-World's 39-dim observations and 4-dim actions; run with ``--runs 5``,
  one run per policy as the grids train them). Engines from before IQL have no baseline here.

Cases: this checkout's engine (``train.agent.Agent``) in fp32 and bf16, each with and without
``compile``, and, with ``--baseline REF``, the engine of git commit REF (checked out into a
temporary worktree, e.g. the commit before the single-engine change) in fp32 and bf16 with its
own defaults. Every case runs in a fresh subprocess (so the two engines never share a process),
warms up, then times ``--updates`` updates; cases are run round-robin for ``--rounds`` rounds
so load from other processes hits them alike. The table shows the median run-updates/s and the
ratio against this checkout's fp32 case of the same round, and a roofline: the FLOPs of one
update (``torch.utils.flop_counter`` on an eager copy of the model: forward and backward of every
loss), the GFLOP/s the case reached, and that as a percentage of the ``torch.mm`` rate measured in
the same subprocess at the case's dtype (a square product of the batch's size class, so the
ceiling is the matmul rate this machine reaches, not a datasheet's).

    python benchmarks/bench_grid.py [--shape experiments|paper] [--runs 15] [--rounds 3]
        [--updates 20] [--baseline ab61fd5] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# shape: (rows per task, hidden sizes, sampled actions, algorithm, tasks, obs dim, act dim)
SHAPES = {
    "experiments": (32, [128, 128], 4, "cql", 3, 4, 2),
    "paper": (128, [256, 256, 256], 10, "cql", 3, 4, 2),
    "iql-grid": (128, [256, 256], 10, "iql", 4, 39, 4),
}


def worker(args: argparse.Namespace) -> None:
    """Time one case in this process and print one JSON line."""
    if args.engine_root:
        # the project's editable install would map `train` to this checkout: drop its finder
        editable = [f for f in sys.meta_path if str(getattr(f, "__module__", "")).startswith("__editable__")]
        sys.meta_path[:] = [f for f in sys.meta_path if f not in editable]
        sys.path.insert(0, args.engine_root)
    import torch

    torch.set_num_threads(args.threads)
    from train.config import make_config

    per_task, hidden, n_actions, algorithm, tasks, obs_dim, act_dim = SHAPES[args.shape]
    overrides = dict(actor_hidden=tuple(hidden), critic_hidden=tuple(hidden), batch_per_task=per_task,
                     n_sampled_actions=n_actions, precision=args.precision, device=args.device)  # fmt: skip
    if algorithm != "cql":
        overrides["algorithm"] = algorithm
    if args.compile:
        overrides["compile"] = True
    cfg = make_config("paper", **overrides)
    try:
        from train.agent import Agent as Model
        from train.losses import Batch
    except ImportError:  # an engine from before train.agent
        from train.cql import CQL as Model  # type: ignore[no-redef]
        from train.cql import Batch  # type: ignore[no-redef]
    runs, rows = args.runs, tasks * per_task
    g = torch.Generator().manual_seed(0)
    batch = Batch(
        obs=torch.randn(runs, rows, obs_dim, generator=g), action=torch.rand(runs, rows, act_dim, generator=g) * 2 - 1,
        reward=(torch.rand(runs, rows, generator=g) < 0.1).float(),
        next_obs=torch.randn(runs, rows, obs_dim, generator=g),
        terminal=(torch.rand(runs, rows, generator=g) < 0.01).float(), weight=torch.rand(runs, rows, generator=g),
        task=torch.arange(tasks).repeat_interleave(per_task).expand(runs, rows).contiguous(),
    )  # fmt: skip
    batch = batch.map(lambda v: v.to(args.device))
    model = Model(cfg, obs_dim, act_dim, tasks, n_runs=runs, seeds=list(range(runs)))
    flops = update_flops(Model, cfg, batch, obs_dim, act_dim, tasks, runs)
    peak = mm_rate(torch, args.device, torch.bfloat16 if args.precision == "bf16" else torch.float32)
    start = time.perf_counter()
    for _ in range(args.warmup):
        model.update(batch)
    warm_s = time.perf_counter() - start
    _sync(torch, args.device)
    start = time.perf_counter()
    for _ in range(args.updates):
        model.update(batch)
    _sync(torch, args.device)
    seconds = time.perf_counter() - start
    gflops = flops * args.updates / seconds / 1e9
    print(json.dumps({"run_updates_per_s": runs * args.updates / seconds, "warmup_s": warm_s,
                      "gflop_per_update": flops / 1e9, "gflops": gflops, "mm_gflops": peak}))  # fmt: skip


def update_flops(Model: type, cfg: object, batch: object, obs_dim: int, act_dim: int, tasks: int, runs: int) -> float:
    """FLOPs of one update of the whole ensemble, counted on an eager model of the same config
    (``torch.compile`` changes how the work runs, not how much there is)."""
    from torch.utils.flop_counter import FlopCounterMode

    eager = Model(cfg.model_copy(update={"compile": False}), obs_dim, act_dim, tasks, n_runs=runs,  # type: ignore[attr-defined]
                  seeds=list(range(runs)))  # fmt: skip
    eager.update(batch)  # lazily built state (optimiser moments) outside the count
    with FlopCounterMode(display=False) as counter:
        eager.update(batch)
    return float(counter.get_total_flops())


def mm_rate(torch: object, device: str, dtype: object, n: int = 1024, reps: int = 20) -> float:
    """GFLOP/s of an n x n x n ``torch.mm`` at ``dtype`` on ``device``, the best of 3 timings."""
    a = torch.randn(n, n, device=device).to(dtype)  # type: ignore[attr-defined]
    b = torch.randn(n, n, device=device).to(dtype)  # type: ignore[attr-defined]
    best = float("inf")
    for _ in range(3):
        torch.mm(a, b)  # type: ignore[attr-defined]
        _sync(torch, device)
        start = time.perf_counter()
        for _ in range(reps):
            torch.mm(a, b)  # type: ignore[attr-defined]
        _sync(torch, device)
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 * reps / best / 1e9


def _sync(torch: object, device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()  # type: ignore[attr-defined]


def cases(baseline: str | None) -> list[tuple[str, str | None, str, bool]]:
    """(label, engine root or None for this checkout, precision, compile)."""
    out = [(f"this {p}{' compile' if c else ''}", None, p, c) for p in ("fp32", "bf16") for c in (False, True)]
    if baseline:
        out += [(f"{baseline} {p}", "BASELINE", p, False) for p in ("fp32", "bf16")]
    return out


def run_case(args: argparse.Namespace, root: str | None, precision: str, compile_: bool) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--shape", args.shape, "--runs", str(args.runs),
           "--updates", str(args.updates), "--warmup", str(args.warmup), "--threads", str(args.threads),
           "--precision", precision, "--device", args.device]  # fmt: skip
    if compile_:
        cmd.append("--compile")
    if root:
        cmd += ["--engine-root", root]
    env = {**os.environ, "PYTHONPATH": root or str(ROOT)}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False, cwd=root or ROOT)
    if done.returncode != 0:
        raise SystemExit(f"case failed ({' '.join(cmd[2:])}):\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shape", choices=sorted(SHAPES), default="experiments")
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--baseline", help="git commit whose engine to time beside this one")
    parser.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    parser.add_argument("--compile", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--engine-root", help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.baseline and SHAPES[args.shape][3] != "cql":
        parser.error(f"--baseline: the engines before the single-engine change train CQL only; shape {args.shape} "
                     f"is {SHAPES[args.shape][3]}")
    if args.worker:
        worker(args)
        return
    tree = tempfile.mkdtemp(prefix="bench-engine-") if args.baseline else None
    try:
        if tree:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", tree, args.baseline],
                           check=True, capture_output=True)  # fmt: skip
        table: dict[str, list[float]] = {}
        ratios: dict[str, list[float]] = {}
        warm: dict[str, float] = {}
        roof: dict[str, list[tuple[float, float, float]]] = {}
        for _ in range(args.rounds):
            got = {}
            for label, root, precision, compile_ in cases(args.baseline):
                result = run_case(args, tree if root else None, precision, compile_)
                got[label] = result["run_updates_per_s"]
                warm[label] = result["warmup_s"]
                if "gflops" in result:  # engines before the roofline print no FLOPs
                    line = (result["gflop_per_update"], result["gflops"], result["mm_gflops"])
                    roof.setdefault(label, []).append(line)
                table.setdefault(label, []).append(got[label])
            for label, value in got.items():
                ratios.setdefault(label, []).append(value / got["this fp32"])
        print(f"shape {args.shape}, {args.runs} runs, {args.threads} threads, {args.device}; "
              f"median of {args.rounds} rounds x {args.updates} updates")  # fmt: skip
        print(f"{'case':28s} {'run-updates/s':>14s} {'vs this fp32':>13s} {'warm-up s':>10s} "
              f"{'GFLOP/update':>13s} {'GFLOP/s':>8s} {'mm GFLOP/s':>11s} {'of mm':>6s}")  # fmt: skip
        for label, values in table.items():
            line = (f"{label:28s} {statistics.median(values):14.1f} {statistics.median(ratios[label]):12.2f}x "
                    f"{warm[label]:10.1f}")  # fmt: skip
            if label in roof:
                per, got, mm = (statistics.median(r[i] for r in roof[label]) for i in range(3))
                line += f" {per:13.3f} {got:8.1f} {mm:11.1f} {100 * got / mm:5.0f}%"
            print(line)
    finally:
        if tree:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", tree], check=False)
            shutil.rmtree(tree, ignore_errors=True)


if __name__ == "__main__":
    main()
