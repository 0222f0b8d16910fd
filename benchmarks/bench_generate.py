"""Generation throughput against a bare env step loop replaying the same actions.

    .venv/bin/python benchmarks/bench_generate.py [--pointmaze N] [--metaworld N] [--door-drawer N]
        [--collector N]

"generate" times the generator's episode loop (planner/policy, stepping, recording);
"+ write" adds writing the Minari dataset. "bare env" steps the plain gymnasium env
(PointMaze: ``gym.make`` with its wrappers; Meta-World: the raw v3 env; door/drawer scene: its
``SawyerDoorDrawerEnv``) with the actions the generator took, resetting at the same episode
boundaries. Target: ratio >= 0.7 (generation within 1.5x of the bare loop's time). 0 skips a part.
The door/drawer rows take the best of ``--repeats`` alternating runs of each side.
"collector": the online SAC collector (``quality: replay``, the spec's SAC settings: one update
per step after ``learning_starts``, one torch thread) over N environment steps against the bare
loop of the scene's dense env with the same actions; its ratio is what the learner costs per
step (an ideal collector would be the env's speed).
"success": episodes solved at some step (two-scene Meta-World) or solved at their last step
(door/drawer scene).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from relabel.sources.generate import door_drawer, door_drawer_data, metaworld, pointmaze
from relabel.sources.generate.scripted import ScriptedGenerator, scripted_episodes
from relabel.sources.generate.writing import episode_lengths


def _bare_rate(env, actions_per_episode: list[np.ndarray]) -> float:
    n = sum(len(a) for a in actions_per_episode)
    start = time.perf_counter()
    for actions in actions_per_episode:
        env.reset()
        for action in actions:
            env.step(action)
    return n / (time.perf_counter() - start)


def bench_pointmaze(transitions: int) -> dict:
    episodes = pointmaze._Episodes("medium", 1000, 0.5, seed=0)
    lengths = episode_lengths(transitions, 1000)
    start = time.perf_counter()
    buffers = [episodes.run(n) for n in lengths]
    gen = transitions / (time.perf_counter() - start)
    env = pointmaze.make_pointmaze_env("medium", 10**9)
    env.reset(seed=0)
    bare = _bare_rate(env, [b.actions for b in buffers])
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        pointmaze.generate_pointmaze("medium", transitions, 0, progress=False, root=Path(tmp))
        total = transitions / (time.perf_counter() - start)
    return {"name": "pointmaze medium", "n": transitions, "gen": gen, "bare": bare, "total": total}


def _scripted_episodes(gen: ScriptedGenerator, task: str, quality: str, transitions: int) -> tuple[list, float]:
    """The generator's episode loop on a fresh env; returns (buffers, transitions/s)."""
    env_seed, rng_seed = gen.derived_seeds(task, 0)
    env = gen.make_env(task, seed=env_seed)
    policy = gen.make_policy(task)
    rng = np.random.default_rng(rng_seed)
    start = time.perf_counter()
    buffers = scripted_episodes(gen.run_episode, env, policy, rng, transitions, gen.episode_steps, quality)
    return buffers, transitions / (time.perf_counter() - start)


def bench_metaworld(task: str, quality: str, transitions: int) -> dict:
    buffers, gen = _scripted_episodes(metaworld.SCRIPTED, task, quality, transitions)
    raw = metaworld._raw_env(task)
    raw.seed(metaworld.derived_seeds(task, 0)[0])
    bare = _bare_rate(raw, [b.actions for b in buffers])
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        metaworld.generate_metaworld(task, quality, transitions, 0, progress=False,
                                     root=Path(tmp))
        total = transitions / (time.perf_counter() - start)
    success = np.mean([b.rewards.max() == 1.0 for b in buffers])
    return {"name": f"metaworld {task} {quality}", "n": transitions, "gen": gen, "bare": bare,
            "total": total, "success": success}


def bench_door_drawer(task: str, quality: str, transitions: int, repeats: int) -> dict:
    """Best of ``repeats`` alternating runs of each loop: the machine is shared, and the best
    run of each is the one least slowed by other processes."""
    env_seed, _ = door_drawer_data.derived_seeds(task, 0)
    gens, bares, totals = [], [], []
    for _ in range(repeats):
        buffers, gen = _scripted_episodes(door_drawer_data.SCRIPTED, task, quality, transitions)
        gens.append(gen)
        bares.append(_bare_rate(door_drawer.make_door_drawer_env(task, seed=env_seed),
                                [b.actions for b in buffers]))
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            door_drawer_data.generate_door_drawer(task, quality, transitions, 0, progress=False,
                                                  root=Path(tmp))
            totals.append(transitions / (time.perf_counter() - start))
    success = np.mean([b.rewards[-1] == 1.0 for b in buffers])
    return {"name": f"door-drawer {task} {quality}", "n": transitions, "gen": max(gens),
            "bare": max(bares), "total": max(totals), "success": success}


def bench_collector(task: str, steps: int) -> dict:
    """The online collector's steps/s (SAC updating at every step) against the bare env loop."""
    from relabel.sources.generate import collector, door_drawer_learner

    make = door_drawer_learner._env_maker(task)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        collection, _ = collector.collect_replay(
            make, door_drawer_learner.record, rows=steps, seed=0,
            stop=collector.StopRule(every=10**9, threshold=None), state_dir=Path(tmp) / "state",
            checkpoint_every=10**9, progress=False)
        gen = steps / (time.perf_counter() - start)
    bare = _bare_rate(make(), [ep.actions for ep in collection.episodes])
    updates = max(steps - collector.SACSettings().learning_starts, 0)
    return {"name": f"collector {task} SAC ({updates} updates)", "n": steps, "gen": gen,
            "bare": bare, "total": float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pointmaze", type=int, default=200_000)
    parser.add_argument("--metaworld", type=int, default=4_000)
    parser.add_argument("--door-drawer", type=int, default=4_000)
    parser.add_argument("--repeats", type=int, default=3, help="door/drawer: best of N runs")
    parser.add_argument("--collector", type=int, default=3_000,
                        help="online collector steps (the first 1000 without updates)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    rows = [bench_pointmaze(args.pointmaze)] if args.pointmaze else []
    for task, quality in [("door-open", "expert"), ("drawer-close", "medium")]:
        if args.metaworld:
            rows.append(bench_metaworld(task, quality, args.metaworld))
    for task, quality in [("door-open", "scripted-mix"), ("door-close", "expert"),
                          ("drawer-open", "expert"), ("drawer-close", "scripted-mix")]:
        if args.door_drawer:
            rows.append(bench_door_drawer(task, quality, args.door_drawer, args.repeats))
    if args.collector:
        rows.append(bench_collector("drawer-close", args.collector))
    print(f"{'dataset':<36}{'steps':>9}{'generate/s':>12}{'bare env/s':>12}{'ratio':>7}"
          f"{'+ write/s':>11}{'success':>9}")
    for r in rows:
        success = f"{r['success']:.2f}" if "success" in r else "-"
        print(f"{r['name']:<36}{r['n']:>9}{r['gen']:>12.0f}{r['bare']:>12.0f}"
              f"{r['gen'] / r['bare']:>7.2f}{r['total']:>11.0f}{success:>9}")


if __name__ == "__main__":
    main()
