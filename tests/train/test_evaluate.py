"""Rollout evaluation in the real simulators: scripted controllers succeed, idle ones fail,
starts follow the documented distribution, and results depend on the seed alone."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest

from train.envs import cell_distances, make_maze_env, xy_to_cell
from train.evaluate import Evaluator, MazeRunner, evaluate, evaluate_many, parse_evaluation

MAZE_ID = "PointMaze_Medium-v3"
GOALS = {"far-corner": [2.5, 2.5], "left-bottom": [-2.5, -2.5], "right-bottom": [2.5, -2.5]}


def maze_manifest(max_episode_steps: int = 600) -> dict:
    return {
        "tasks": list(GOALS),
        "obs_dim": 4,
        "act_dim": 2,
        "spec": {
            "tasks": [{"name": name, "goal": goal} for name, goal in GOALS.items()],
            "observation": ["observation"],
            "reward": {"kind": "goal_reached", "radius": 0.5},
            "evaluation": {
                "kind": "maze",
                "env_id": MAZE_ID,
                "max_episode_steps": max_episode_steps,
                "episodes": 50,
                "seed": 0,
            },
        },
    }


def metaworld_manifest() -> dict:
    return {
        "tasks": ["door-open"],
        "obs_dim": 39,
        "spec": {
            "tasks": [{"name": "door-open"}],
            "observation": ["observation"],
            "evaluation": {
                "kind": "metaworld",
                "envs": {"door-open": "door-open-v3"},
                "max_episode_steps": 200,
                "episodes": 50,
                "seed": 0,
            },
        },
    }


def bfs_controller(gain: float = 10.0):
    """PD controller toward the centre of the next cell on a BFS path; the goal itself once
    in the goal cell or a neighbour. obs[:2] is xy, obs[2:4] the velocity."""
    env = make_maze_env(MAZE_ID, 10)
    maze = env.unwrapped.maze
    tables = []
    for goal in GOALS.values():
        tables.append((np.asarray(goal), cell_distances(maze.maze_map, xy_to_cell(maze, goal))))
    env.close()

    def policy(obs: np.ndarray, task_index: int) -> np.ndarray:
        goal, distances = tables[task_index]
        actions = np.zeros((len(obs), 2), dtype=np.float32)
        for k, (pos, vel) in enumerate(zip(obs[:, :2], obs[:, 2:4], strict=True)):
            cell = xy_to_cell(maze, pos)
            target = goal
            if distances.get(cell, 0) > 1:
                row, col = cell
                neighbours = [(row + 1, col), (row - 1, col), (row, col + 1), (row, col - 1)]
                nearer = min((n for n in neighbours if n in distances), key=distances.get)
                target = maze.cell_rowcol_to_xy(np.array(nearer))
            actions[k] = np.clip(gain * (target - pos) - vel, -1.0, 1.0)
        return actions

    return policy


def zero_policy(obs: np.ndarray, task_index: int) -> np.ndarray:
    return np.zeros((len(obs), 2), dtype=np.float32)


def test_bfs_controller_succeeds_and_idle_policy_fails():
    good, idle = evaluate_many([bfs_controller(), zero_policy], maze_manifest(), episodes=10)
    assert list(good) == list(GOALS)
    assert all(rate >= 0.8 for rate in good.values()), good
    assert all(rate == 0.0 for rate in idle.values()), idle


def test_results_depend_on_the_seed_alone():
    # A short time limit and a weak controller give rates strictly between 0 and 1.
    manifest = maze_manifest(max_episode_steps=120)
    weak = bfs_controller(gain=2.0)
    with Evaluator(manifest, parallel=3) as narrow:
        first = narrow.run([weak], episodes=12, seed=3)[0]
        again = narrow.run([weak], episodes=12, seed=3)[0]
    wide = evaluate(weak, manifest, episodes=12, seed=3, progress=True)
    assert first == again == wide
    assert any(0.0 < rate < 1.0 for rate in first.values()), first
    # The same episodes whether a task is evaluated alone or with the others.
    alone = evaluate(weak, manifest, episodes=12, seed=3, tasks=["right-bottom"])
    assert alone == {"right-bottom": first["right-bottom"]}


def test_starts_keep_their_distance_from_the_goal_and_goal_is_exact():
    evaluation = parse_evaluation(maze_manifest())
    runner = MazeRunner(evaluation, slots=1)
    maze = runner.maze
    for index, (task, goal) in enumerate(GOALS.items()):
        distances = cell_distances(maze.maze_map, xy_to_cell(maze, goal))
        cells = set()
        for episode in range(40):
            obs = runner.reset(0, task, index, episode, seed=0)
            cell = xy_to_cell(maze, obs[:2])
            assert distances[cell] >= 2
            assert np.array_equal(runner.envs[0].unwrapped.goal, goal)
            cells.add(cell)
        assert cells <= set(runner.start_cells(task))
        assert len(cells) >= 5  # spread over the maze, not one fixed start
    # Seeded: same episode, same start; another seed, another start.
    a = runner.reset(0, "far-corner", 0, 7, seed=0)
    b = runner.reset(0, "far-corner", 0, 7, seed=0)
    c = runner.reset(0, "far-corner", 0, 7, seed=1)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    runner.close()


def test_metaworld_scripted_policy_succeeds_and_random_fails():
    from metaworld.policies import SawyerDoorOpenV3Policy

    scripted = SawyerDoorOpenV3Policy()
    seen = []

    def scripted_fn(obs: np.ndarray, task_index: int) -> np.ndarray:
        seen.append(obs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the policy's own gain warning
            return np.stack([scripted.get_action(o.astype(np.float64)) for o in obs])

    rng = np.random.default_rng(0)

    def random_fn(obs: np.ndarray, task_index: int) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(len(obs), 4))

    good, bad = evaluate_many([scripted_fn, random_fn], metaworld_manifest(), episodes=4)
    assert good["door-open"] >= 0.75
    assert bad["door-open"] <= 0.25
    first = seen[0]
    assert first.dtype == np.float32 and first.shape == (4, 39)
    assert np.all(first[:, -3:] == 0.0)  # goal hidden
    assert len({tuple(row[4:7]) for row in first}) == 4  # door placed anew per episode


def _drop(manifest: dict, *path: str | int) -> dict:
    manifest = copy.deepcopy(manifest)
    node = manifest
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    return manifest


def _set(manifest: dict, value, *path: str | int) -> dict:
    manifest = copy.deepcopy(manifest)
    node = manifest
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return manifest


@pytest.mark.parametrize(
    ("manifest", "message"),
    [
        (
            _drop(maze_manifest(), "spec", "evaluation", "env_id"),
            r"^spec\.evaluation\.env_id: missing$",
        ),
        (_drop(maze_manifest(), "spec", "evaluation"), r"^spec\.evaluation: missing$"),
        (
            _drop(maze_manifest(), "spec", "evaluation", "max_episode_steps"),
            r"^spec\.evaluation\.max_episode_steps: missing$",
        ),
        (
            _set(maze_manifest(), "atari", "spec", "evaluation", "kind"),
            r"^spec\.evaluation\.kind: unknown 'atari'",
        ),
        (
            _set(maze_manifest(), 0, "spec", "evaluation", "max_episode_steps"),
            r"^spec\.evaluation\.max_episode_steps: expected a positive integer",
        ),
        (_drop(maze_manifest(), "spec", "reward", "radius"), r"^spec\.reward\.radius: missing$"),
        (_drop(maze_manifest(), "spec", "tasks", 1, "goal"), r"^spec\.tasks\[1\]\.goal: missing$"),
        (
            _set(maze_manifest(), [1.0, 2.0, 3.0], "spec", "tasks", 0, "goal"),
            r"^spec\.tasks\[0\]\.goal: expected 2 numbers, got 3$",
        ),
        (_drop(maze_manifest(), "spec", "observation"), r"^spec\.observation: missing$"),
        (
            _drop(metaworld_manifest(), "spec", "evaluation", "envs", "door-open"),
            r"^spec\.evaluation\.envs\.door-open: missing$",
        ),
    ],
)
def test_bad_evaluation_spec_names_the_field(manifest, message):
    with pytest.raises(ValueError, match=message):
        evaluate(zero_policy, manifest, episodes=1)


def test_bad_runtime_inputs_are_clear_errors():
    manifest = maze_manifest(max_episode_steps=5)
    with pytest.raises(ValueError, match=r"^tasks: unknown task 'nowhere'"):
        evaluate(zero_policy, manifest, episodes=1, tasks=["nowhere"])
    with pytest.raises(ValueError, match=r"^spec\.observation: env has no key 'pixels'"):
        evaluate(zero_policy, _set(manifest, ["pixels"], "spec", "observation"), episodes=1)
    with pytest.raises(ValueError, match=r"manifest obs_dim is 7$"):
        evaluate(zero_policy, _set(manifest, 7, "obs_dim"), episodes=1)
    with pytest.raises(ValueError, match=r"is not in a free cell"):
        evaluate(zero_policy, _set(manifest, [-0.5, -0.5], "spec", "tasks", 0, "goal"), episodes=1)
    with pytest.raises(ValueError, match=r"policy_fn returned actions of shape \(1, 3\)"):
        evaluate(lambda obs, i: np.zeros((len(obs), 3)), manifest, episodes=1)
