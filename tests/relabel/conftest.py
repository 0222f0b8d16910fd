"""Small datasets the relabel tests make themselves: a 2-D point in dict observations (Minari)
and a D4RL-style flat HDF5 file with dense rewards and oracle infos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

GOALS = [[1.0, 1.0], [-1.0, 1.0], [0.0, -1.0]]


@pytest.fixture(autouse=True)
def _minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari-root"))
    monkeypatch.setenv("RELABEL_CACHE", str(tmp_path / "cache"))


def point_episodes(n_episodes: int, length: int, seed: int) -> list[dict]:
    """Random walks of a 2-D point; observations carry T + 1 entries like Minari's."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n_episodes):
        actions = rng.uniform(-1, 1, (length, 2)).astype(np.float32)
        pos = np.zeros((length + 1, 2), np.float32)
        pos[0] = rng.uniform(-1.5, 1.5, 2)
        pos[1:] = pos[0] + np.cumsum(0.2 * actions, axis=0)
        vel = np.r_[np.zeros((1, 2)), 0.2 * actions].astype(np.float32)
        eps.append({"pos": pos, "vel": vel, "actions": actions})
    return eps


def write_point_minari(root: Path, dataset_id: str, n_episodes=12, length=40, seed=0) -> Path:
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for k, ep in enumerate(point_episodes(n_episodes, length, seed)):
        obs = {
            "observation": np.concatenate([ep["pos"], ep["vel"]], axis=1),
            "achieved_goal": ep["pos"].copy(),
            "desired_goal": np.zeros_like(ep["pos"]),
        }
        t = len(ep["actions"])
        buffers.append(EpisodeBuffer(
            id=k, observations=obs, actions=ep["actions"],
            rewards=np.zeros(t, np.float32), terminations=np.zeros(t, bool),
            truncations=np.r_[np.zeros(t - 1, bool), True],
            infos={"step": np.arange(t + 1)},
        ))
    box = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    obs_space = gym.spaces.Dict({"observation": gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
                                 "achieved_goal": box, "desired_goal": box})
    import os
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        minari.create_dataset_from_buffers(
            dataset_id, buffers, observation_space=obs_space,
            action_space=gym.spaces.Box(-1, 1, (2,), np.float32), algorithm_name="random-walk",
        )
    finally:
        if old is not None:
            os.environ["MINARI_DATASETS_PATH"] = old
    return root / dataset_id


def write_flat_hdf5(path: Path, n_episodes=6, length=30, seed=0, oracle_shift=0.0) -> Path:
    """Dense rewards (negative distance to a per-task target) and oracle infos for 2 tasks."""
    import h5py

    rng = np.random.default_rng(seed)
    n = n_episodes * length
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    rewards = -np.abs(obs[:, 0]).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1 :: length] = True
    terminals = np.zeros(n, bool)
    terminals[5] = True  # one early termination in the first episode
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        f["rewards"] = rewards
        f["terminals"] = terminals
        f["timeouts"] = timeouts
        f["infos/oracle/a"] = rewards + oracle_shift
        f["infos/oracle/b"] = -np.abs(obs[:, 1]) + oracle_shift
    return path


def point_spec(tmp_path: Path, source: dict, **over) -> Path:
    spec = {
        "name": "point",
        "source": source,
        "observation": ["observation"],
        "tasks": [{"name": f"g{i}", "goal": g} for i, g in enumerate(GOALS)],
        "reward": {"kind": "goal_reached", "radius": 0.5, "terminate_on_success": True},
        "split": {"kind": "random_chunks", "n_chunks": 24, "seed": 0},
        "sharing": [{"kind": "none"}, {"kind": "all"}, {"kind": "uds"}],
        "output": {"dir": str(tmp_path / "out"), "formats": ["parquet", "hdf5", "minari"]},
    }
    spec.update(over)
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


@pytest.fixture
def point_source(tmp_path) -> dict:
    path = write_point_minari(tmp_path / "src-root", "point-random-v0")
    return {"kind": "minari", "path": str(path)}


def plan_task(kind: str, ctx, task: int, params=None):
    """The plan of one task under the policy ``kind`` (default parameters unless given), through
    the registry as a build calls it."""
    from relabel.registry import policy_kind

    entry = policy_kind(kind)
    return entry.plan(ctx, task, params if params is not None else entry.params(kind=kind))
