"""Generated datasets: planner quality, dynamics, layout, determinism, cache, oracle, CLI."""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence

import minari
import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

from relabel.generate_cli import generate_app
from relabel.sources.generate import antmaze, cache, metaworld, planner, pointmaze


@pytest.fixture(autouse=True)
def _isolated_roots(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("RELABEL_CACHE", str(tmp_path / "cache"))


def _load(path):
    ds = minari.MinariDataset(path)
    return ds, list(ds.iterate_episodes())


# --- PointMaze --------------------------------------------------------------------------------


def pd_planner_policy(maze_map: Sequence[Sequence[int | str]], target_xy: Sequence[float]):
    """A noise-free policy ``obs -> action`` that drives the point mass to ``target_xy``.

    ``obs`` is either the PointMaze dict observation or its (4,) ``observation`` entry
    (x, y, vx, vy). The plan runs to the cell containing the target, then straight at it.
    """
    waypoints = planner.WaypointPlanner(maze_map)
    tx, ty = float(target_xy[0]), float(target_xy[1])
    waypoints.set_target(waypoints.grid.xy_cell(tx, ty), (tx, ty))

    def policy(obs) -> np.ndarray:
        state = obs["observation"] if isinstance(obs, dict) else obs
        x, y, vx, vy = (float(v) for v in state[:4])
        return np.asarray(waypoints.act(x, y, vx, vy), dtype=np.float32)

    return policy


def test_planner_reaches_random_goals_in_medium_maze():
    env = pointmaze.make_pointmaze_env("medium", episode_steps=600)
    env.reset(seed=0)
    maze_map = env.unwrapped.maze.maze_map
    cells = planner.maze_grid(maze_map).cells
    rng = np.random.default_rng(0)
    reached = 0
    for _ in range(40):
        start, goal = rng.choice(len(cells), 2, replace=False)
        obs, _ = env.reset(options={"reset_cell": np.array(cells[start]),
                                    "goal_cell": np.array(cells[goal])})
        policy = pd_planner_policy(maze_map, obs["desired_goal"])
        for _ in range(600):
            obs, _, _, _, info = env.step(policy(obs))
            if info["success"]:
                reached += 1
                break
    assert reached / 40 >= 0.95


def test_bfs_next_cell_is_one_step_closer():
    grid = planner.maze_grid(pointmaze_map("large"))
    target = grid.cells[-1]
    nxt = planner.bfs_next_cells(grid, target)
    assert set(nxt) == set(grid.cells)  # the large maze is connected
    for cell, step in nxt.items():
        if cell != target:
            assert abs(cell[0] - step[0]) + abs(cell[1] - step[1]) == 1
            assert grid.free[step]


def pointmaze_map(maze):
    env = pointmaze.make_pointmaze_env(maze)
    return env.unwrapped.maze.maze_map


def test_direct_step_equals_env_step():
    env_a = pointmaze.make_pointmaze_env("medium")
    env_b = pointmaze.make_pointmaze_env("medium")
    env_a.reset(seed=3)
    env_b.reset(seed=3)
    b = env_b.unwrapped
    actions = np.random.default_rng(0).uniform(-1, 1, size=(400, 2)).astype(np.float32)
    for ax, ay in actions:  # full-force random pushes: wall contacts and the velocity clip
        obs, *_ = env_a.step(np.array([ax, ay], dtype=np.float32))
        pointmaze.direct_step(b.model, b.data, float(ax), float(ay))
        state = np.concatenate([b.data.qpos, b.data.qvel])
        np.testing.assert_array_equal(obs["observation"], state)


def test_pointmaze_dataset_layout(tmp_path):
    path = pointmaze.generate_pointmaze("umaze", 2500, seed=1, episode_steps=1000,
                                        progress=False, root=tmp_path)
    ds, episodes = _load(path)
    assert ds.total_steps == 2500
    assert [len(ep.rewards) for ep in episodes] == [1000, 1000, 500]
    grid = planner.maze_grid(pointmaze_map("umaze"))
    centres = {grid.cell_xy(c) for c in grid.cells}
    for ep in episodes:
        obs = ep.observations
        t = len(ep.rewards)
        assert obs["observation"].shape == (t + 1, 4)
        assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (t + 1, 2)
        assert ep.actions.shape == (t, 2) and np.abs(ep.actions).max() <= 1.0
        np.testing.assert_array_equal(obs["achieved_goal"], obs["observation"][:, :2])
        assert {tuple(g) for g in obs["desired_goal"]} <= centres
        assert not ep.terminations.any() and ep.truncations[-1] and not ep.truncations[:-1].any()
        dist = np.linalg.norm(obs["achieved_goal"][1:] - obs["desired_goal"][1:], axis=1)
        np.testing.assert_array_equal(ep.rewards, (dist <= pointmaze.GOAL_RADIUS).astype(float))
        assert ep.rewards.sum() >= 1  # the planner reaches targets in 500-1000 steps
    env = ds.recover_environment()
    assert env.spec.id == "PointMaze_UMaze-v3" and env.spec.max_episode_steps == 1000


def _arrays(path):
    _, episodes = _load(path)
    obs = [ep.observations["observation"] if isinstance(ep.observations, dict)
           else ep.observations for ep in episodes]
    return np.concatenate(obs), np.concatenate([ep.actions for ep in episodes])


@pytest.mark.parametrize("generate", [
    lambda seed, root: pointmaze.generate_pointmaze("medium", 600, seed, episode_steps=300,
                                                    progress=False, root=root),
    lambda seed, root: metaworld.generate_metaworld("drawer-open", "medium", 200, seed,
                                                    progress=False, root=root),
    lambda seed, root: antmaze.generate_antmaze_shaped("medium", 100, seed, episode_steps=50,
                                                       progress=False, root=root),
], ids=["pointmaze", "metaworld", "antmaze"])
def test_generation_is_deterministic_per_seed(tmp_path, generate):
    obs_a, act_a = _arrays(generate(5, tmp_path / "a"))
    obs_b, act_b = _arrays(generate(5, tmp_path / "b"))
    obs_c, act_c = _arrays(generate(6, tmp_path / "c"))
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(act_a, act_b)
    assert not np.array_equal(act_a, act_c)


# --- cache --------------------------------------------------------------------------------------


def test_cache_hit_returns_same_path_without_regenerating(tmp_path, monkeypatch):
    params = {"maze": "umaze", "transitions": 300, "seed": 0, "episode_steps": 100}
    assert cache.dataset_path_if_cached("pointmaze", params) is None
    first = cache.ensure_dataset("pointmaze", params, progress=False)
    assert first.is_relative_to(tmp_path / "cache")
    assert minari.MinariDataset(first).total_steps == 300

    def fail(**_):
        raise AssertionError("regenerated on a cache hit")

    monkeypatch.setattr(pointmaze, "generate_pointmaze", fail)
    # Defaults spelled out hash to the same entry.
    assert cache.ensure_dataset("pointmaze", {**params, "noise": 0.5}, progress=False) == first
    assert cache.dataset_path_if_cached("pointmaze", params) == first
    entry = json.loads((first.parents[1] / cache.ENTRY_FILE).read_text())
    assert entry["params"] == {**params, "noise": 0.5}


def test_cache_key_changes_with_params_and_version(monkeypatch):
    base = {"maze": "umaze", "transitions": 300, "seed": 0}
    key = cache.cache_key("pointmaze", base)
    assert cache.cache_key("pointmaze", {**base, "seed": 1}) != key
    monkeypatch.setattr(cache, "GENERATOR_VERSION", cache.GENERATOR_VERSION + 1)
    assert cache.cache_key("pointmaze", base) != key


def test_interrupted_generation_leaves_nothing_complete(tmp_path, monkeypatch):
    real = pointmaze.generate_pointmaze

    def interrupted(**kwargs):
        real(**kwargs)  # the dataset is fully written into the temp folder ...
        raise KeyboardInterrupt  # ... but the entry is never renamed into place

    monkeypatch.setattr(pointmaze, "generate_pointmaze", interrupted)
    params = {"maze": "umaze", "transitions": 100, "seed": 0, "episode_steps": 100}
    with pytest.raises(KeyboardInterrupt):
        cache.ensure_dataset("pointmaze", params, progress=False)
    assert cache.dataset_path_if_cached("pointmaze", params) is None
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [".locks"]  # lock files only


@pytest.mark.parametrize("generator, params, message", [
    ("nope", {}, r"unknown generator 'nope' \(expected one of: pointmaze, metaworld"),
    ("pointmaze", {"maze": "tiny", "transitions": 1, "seed": 0}, r"maze must be one of"),
    ("pointmaze", {"maze": "medium", "transitions": 0, "seed": 0}, r"transitions must be a pos"),
    ("pointmaze", {"maze": "medium", "transitions": True, "seed": 0}, r"must be an integer"),
    ("pointmaze", {"maze": "medium", "transitions": 10, "seed": -1}, r"seed must be an integer >= 0"),
    ("pointmaze", {"maze": "medium", "transitions": 10, "seed": 0, "noise": -1},
     r"noise must be a finite number >= 0"),
    ("pointmaze", {"maze": "medium", "seed": 0}, r"missing parameter 'transitions'"),
    ("metaworld", {"task": "door-open", "quality": "expert", "transitions": 10, "seed": 0,
                   "colour": 1}, r"unknown parameter 'colour'"),
    ("metaworld", {"task": "door-lock", "quality": "expert", "transitions": 10, "seed": 0},
     r"task must be one of door-open"),
    ("antmaze-shaped", {"maze": "umaze", "transitions": 10, "seed": 0}, r"maze must be one of"),
])
def test_bad_input_is_a_one_line_value_error(generator, params, message):
    with pytest.raises(ValueError, match=message) as info:
        cache.ensure_dataset(generator, params, progress=False)
    assert "\n" not in str(info.value)


# --- Meta-World ---------------------------------------------------------------------------------


def _success_rate(path) -> float:
    _, episodes = _load(path)
    return float(np.mean([ep.rewards.max() == 1.0 for ep in episodes]))


def test_metaworld_expert_succeeds_and_medium_less(tmp_path):
    rates = {}
    for task, quality, n in [("door-close", "expert", 1000), ("drawer-open", "expert", 1000),
                             ("door-open", "medium", 2000)]:
        path = metaworld.generate_metaworld(task, quality, n, seed=0, progress=False,
                                            root=tmp_path / task)
        rates[task] = _success_rate(path)
    assert rates["door-close"] >= 0.8 and rates["drawer-open"] >= 0.8
    assert rates["door-open"] < min(rates["door-close"], rates["drawer-open"])


def test_metaworld_dataset_layout(tmp_path):
    path = metaworld.generate_metaworld("drawer-close", "expert", 450, seed=2, progress=False,
                                        root=tmp_path)
    ds, episodes = _load(path)
    assert [len(ep.rewards) for ep in episodes] == [200, 200, 50]
    for ep in episodes:
        t = len(ep.rewards)
        assert ep.observations.shape == (t + 1, 39) and ep.actions.shape == (t, 4)
        assert ep.rewards.dtype == np.float32 and set(np.unique(ep.rewards)) <= {0.0, 1.0}
        assert not ep.observations[:, 36:].any()  # goal hidden
        assert not ep.terminations.any() and ep.truncations[-1]
        np.testing.assert_array_equal(ep.rewards, ep.infos["success"][1:].astype(np.float32))
        assert set(ep.infos["oracle"]) == {"drawer-close", "drawer-open"}
        np.testing.assert_array_equal(ep.infos["oracle"]["drawer-close"],
                                      ep.infos["success"].astype(np.float32))
    env = ds.recover_environment()
    assert env.spec.id == metaworld.env_id("drawer-close")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (39,) and not obs[36:].any()


def _synced(sibling, raw):
    """``sibling`` (a raw env on the same object model) put into ``raw``'s simulator state."""
    sibling.data.qpos[:] = raw.data.qpos
    sibling.data.qvel[:] = raw.data.qvel
    sibling.data.mocap_pos[:] = raw.data.mocap_pos
    sibling.data.mocap_quat[:] = raw.data.mocap_quat
    mujoco.mj_forward(sibling.model, sibling.data)
    return sibling


def _reset_like(sibling, raw):
    """Reset ``sibling`` with ``raw``'s object position, through the sibling's own reset."""
    sibling._last_rand_vec = raw._last_rand_vec.copy()
    sibling._freeze_rand_vec = True
    sibling.reset()


@pytest.mark.parametrize("task", list(metaworld.TASKS))
def test_oracle_and_observations_agree_with_sibling_env(tmp_path, task):
    """Replay a generated episode; at every state the sibling env's own check gives the oracle."""
    path = metaworld.generate_metaworld(task, "medium", 400, seed=4, progress=False,
                                        root=tmp_path)
    _, episodes = _load(path)
    sibling_task = metaworld.TASKS[task][2]
    env = metaworld.make_metaworld_env(task, seed=metaworld.derived_seeds(task, 4)[0])
    sibling = metaworld._raw_env(sibling_task)
    seen = set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for ep in episodes:
            obs, _ = env.reset()
            _reset_like(sibling, env.unwrapped)
            for t, action in enumerate(ep.actions):
                np.testing.assert_array_equal(obs, ep.observations[t])  # the replay is exact
                sib = _synced(sibling, env.unwrapped)
                sib_obs = sib._get_obs()
                _, info = sib.evaluate_state(sib_obs, action)
                assert float(info["success"]) == ep.infos["oracle"][sibling_task][t]
                seen.add(bool(info["success"]))
                if sibling_task == "drawer-open":  # drawer-close obs use drawer-open's convention
                    np.testing.assert_allclose(obs[:18], sib_obs[:18], atol=1e-12)
                elif task.startswith("door"):
                    np.testing.assert_allclose(obs[:18], sib_obs[:18], atol=1e-12)
                obs, *_ = env.step(action)
    if task != "drawer-close":  # drawer-open is rarely solved by closing data
        assert seen == {True, False}


# --- AntMaze-shaped -----------------------------------------------------------------------------


def test_antmaze_shaped_matches_d4rl_shapes(tmp_path):
    path = antmaze.generate_antmaze_shaped("large", 120, seed=0, episode_steps=60,
                                           progress=False, root=tmp_path)
    ds, episodes = _load(path)
    assert len(episodes) == 2
    for ep in episodes:
        assert ep.observations["observation"].shape == (61, 27)
        assert ep.observations["achieved_goal"].shape == (61, 2)
        assert ep.observations["desired_goal"].shape == (61, 2)
        assert ep.actions.shape == (60, 8) and ep.actions.dtype == np.float32
        assert ep.truncations[-1] and not ep.terminations.any()
    assert ds.recover_environment().spec.id == "AntMaze_Large-v4"


# --- CLI ----------------------------------------------------------------------------------------

runner = CliRunner()


def test_cli_prints_dataset_path(tmp_path):
    result = runner.invoke(generate_app, ["pointmaze", "--maze", "umaze", "--transitions", "200",
                                          "--episode-steps", "100", "--cache",
                                          str(tmp_path / "c"), "--quiet"])
    assert result.exit_code == 0, result.output
    path = result.stdout.strip().splitlines()[-1]
    assert minari.MinariDataset(path).total_steps == 200


def test_cli_bad_input_is_one_line_and_exit_code_2(tmp_path):
    result = runner.invoke(generate_app, ["metaworld", "--task", "window-open",
                                          "--cache", str(tmp_path), "--quiet"])
    assert result.exit_code == 2
    assert "task must be one of" in result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("command", ["pointmaze", "metaworld", "metaworld-door-drawer",
                                     "antmaze-shaped"])
def test_every_command_has_help(command):
    result = runner.invoke(generate_app, [command, "--help"])
    assert result.exit_code == 0 and "--transitions" in result.output
    if command == "antmaze-shaped":
        assert "not a substitute for D4RL" in " ".join(result.output.split())
