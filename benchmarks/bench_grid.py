"""Throughput of an experiment grid: 15 runs sequentially vs trained as one stacked ensemble.

A grid of R runs is timed at one of two shapes (``--shape``):

- ``paper``: the paper profile, 3x256 MLPs for actor and twin critics, 3 tasks x 128 rows per
  batch, 10 sampled actions per source, so 1 + 3 * 10 actions per row;
- ``experiments``: the configs in ``experiments/`` (2x128 MLPs, 3 tasks x 32 rows, 4 sampled
  actions per source);

as

- ``sequential fp32``: R separate R=1 models, one update each (the baseline: a grid run with
  ``train fit`` one run after the other);
- ``ensemble fp32`` / ``ensemble bf16``: one ``CQL`` with R stacked runs, one update for all
  (what ``train.ensemble.fit_many`` does), for each ``--chunks`` value of ``run_chunk``
  (runs per forward/backward pass; the default is what ``CQL`` picks);
- ``sequential bf16`` for reference;
- ``ensemble bf16, no native``: the default ensemble with the native backward kernels
  (:mod:`train.kernels`) switched off, so torch ops do their work (what they save).

Batches are synthetic and held in memory (sampling is not timed; it is a few gathers per run).
Cases are timed round-robin, ``--updates`` updates per case per round, so load from other
processes hits them alike; the table shows the median over rounds of total run-updates/s.
With CUDA available the same cases also run on the GPU (ratios against the GPU's sequential
fp32).

    python benchmarks/bench_grid.py [--shape paper|experiments] [--runs 15] [--rounds 3]
        [--updates 1] [--chunks default,5]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from train import kernels
from train.config import make_config
from train.cql import CQL, Batch
from train.runtime import tune_allocator

OBS, ACT, TASKS = 4, 2, 3


@dataclass(frozen=True)
class Shape:
    per_task: int  # rows per task in a batch
    hidden: tuple[int, ...]  # actor and critic widths
    n_actions: int  # sampled actions per source


SHAPES = {"paper": Shape(128, (256, 256, 256), 10), "experiments": Shape(32, (128, 128), 4)}


def make_batch(shape: Shape, runs: int, device: str, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    rows = TASKS * shape.per_task
    batch = Batch(
        obs=torch.randn(runs, rows, OBS, generator=g),
        action=torch.rand(runs, rows, ACT, generator=g) * 2 - 1,
        reward=(torch.rand(runs, rows, generator=g) < 0.1).float(),
        next_obs=torch.randn(runs, rows, OBS, generator=g),
        terminal=(torch.rand(runs, rows, generator=g) < 0.01).float(),
        weight=torch.rand(runs, rows, generator=g),
        task=torch.arange(TASKS).repeat_interleave(shape.per_task).expand(runs, rows).contiguous(),
    )
    return Batch(**{n: getattr(batch, n).to(device) for n in Batch.__dataclass_fields__})


def config(shape: Shape, precision: str, device: str):
    return make_config(
        "paper",
        precision=precision,
        device=device,
        actor_hidden=shape.hidden,
        critic_hidden=shape.hidden,
        batch_per_task=shape.per_task,
        n_sampled_actions=shape.n_actions,
    )


def ensemble(
    shape: Shape, precision: str, runs: int, device: str, chunk: int | None, native: bool = True
) -> Callable[[], None]:
    model = CQL(config(shape, precision, device), OBS, ACT, TASKS, runs, list(range(runs)), run_chunk=chunk)
    batch = make_batch(shape, runs, device)

    def step() -> None:
        with contextlib.nullcontext() if native else kernels.disabled():
            model.update(batch)

    return step


def sequential(shape: Shape, precision: str, runs: int, device: str) -> Callable[[], None]:
    models = [CQL(config(shape, precision, device), OBS, ACT, TASKS, 1, [r]) for r in range(runs)]
    batches = [make_batch(shape, 1, device, seed=r) for r in range(runs)]

    def step() -> None:
        for model, batch in zip(models, batches, strict=True):
            model.update(batch)

    return step


def round_robin(cases: dict[str, Callable[[], None]], rounds: int, updates: int, device: str) -> dict[str, list[float]]:
    def timed(fn: Callable[[], None]) -> float:
        start = time.perf_counter()
        for _ in range(updates):
            fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - start

    for fn in cases.values():
        fn()  # warm-up (allocations, oneDNN/cuBLAS kernel choice)
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, fn in cases.items():
            times[name].append(timed(fn))
    return times


def run_device(device: str, args: argparse.Namespace) -> None:
    shape, runs = SHAPES[args.shape], args.runs
    chunks = [None if c == "default" else int(c) for c in args.chunks.split(",")]
    cases: dict[str, Callable[[], None]] = {"sequential fp32": sequential(shape, "fp32", runs, device)}
    for precision in ("fp32", "bf16"):
        for chunk in chunks:
            label = "default" if chunk is None else str(chunk)
            cases[f"ensemble {precision} chunk={label}"] = ensemble(shape, precision, runs, device, chunk)
    cases["sequential bf16"] = sequential(shape, "bf16", runs, device)
    if device == "cpu" and kernels.available():
        cases["ensemble bf16, no native"] = ensemble(shape, "bf16", runs, device, None, native=False)
    default = CQL(config(shape, "fp32", device), OBS, ACT, TASKS, runs, run_chunk=None)
    kernel = "per-member fused matmuls" if default.per_member else "one bmm per layer"
    print(f"\n[{device}] shape {args.shape}: R={runs} runs, batch {TASKS}x{shape.per_task} rows, "
          f"1+3x{shape.n_actions} actions/row, actor/critics {'x'.join(map(str, shape.hidden))}, obs {OBS} "
          f"act {ACT}; ensemble default: run_chunk {default.run_chunk}, {default.run_threads} "
          f"thread(s), {kernel}; {args.rounds} rounds x {args.updates} update(s) per case")  # fmt: skip
    times = round_robin(cases, args.rounds, args.updates, device)
    base = runs * args.updates / statistics.median(times["sequential fp32"])
    print(f"native backward kernels: {kernels.available()}")
    print(f"{'case':28} {'run-upd/s':>10} {'best':>8} {'vs seq fp32':>12}")
    for name, ts in times.items():
        rate = runs * args.updates / statistics.median(ts)
        best = runs * args.updates / min(ts)
        print(f"{name:28} {rate:10.2f} {best:8.2f} {rate / base:11.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shape", choices=sorted(SHAPES), default="paper")
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=1, help="updates per case per round")
    parser.add_argument("--chunks", default="default", help="run_chunk values, e.g. default,1,5,15")
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--cpu", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # every case (baselines included) runs under the allocator settings CQL applies on CPU
    print(f"allocator tuned: {tune_allocator()}")
    print(f"torch {torch.__version__}, {args.threads} CPU threads")
    if args.cpu:
        run_device("cpu", args)
    if torch.cuda.is_available():
        run_device("cuda", args)


if __name__ == "__main__":
    main()
