"""The Meta-World door/drawer scene: one observation space, Meta-World's own success tests,
scripted experts, oracle columns for all four tasks, and evaluation in the same scene."""

from __future__ import annotations

import warnings

import minari
import mujoco
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from relabel import api
from relabel.sources.generate import cache
from relabel.sources.generate import door_drawer as dd
from relabel.sources.generate import door_drawer_data as data
from relabel.sources.generate import door_drawer_scene as scene
from relabel.spec import load_spec

SPEC = "specs/metaworld_door_drawer.yaml"


@pytest.fixture(scope="module")
def envs():
    return {task: dd.make_door_drawer_env(task, seed=3) for task in dd.TASKS}


def test_scene_is_composed_from_metaworld_assets():
    text = scene.compose_scene_xml()
    assets = scene.metaworld_assets()
    assert str(assets / "objects" / "assets" / "doorlockB.xml") in text
    assert str(assets / "objects" / "assets" / "drawer.xml") in text
    model = mujoco.MjModel.from_xml_path(str(scene.scene_path()))
    assert {model.joint(i).name for i in range(model.njnt)} >= {"doorjoint", "goal_slidey"}
    np.testing.assert_allclose(model.body("door").pos, scene.DOOR_POS)
    np.testing.assert_allclose(model.body("drawer").pos, scene.DRAWER_POS)


def test_four_tasks_share_one_observation_space(envs):
    spaces = [env.observation_space for env in envs.values()]
    assert all(space == spaces[0] for space in spaces) and spaces[0].shape == (39,)
    for env in envs.values():
        obs, info = env.reset(seed=0)
        assert env.model_name == envs["door-open"].model_name  # one scene file
        np.testing.assert_array_equal(obs[4:7], env.data.geom("handle").xpos)
        handle = Rotation.from_matrix(env.data.geom("handle").xmat.reshape(3, 3)).as_quat()
        np.testing.assert_allclose(obs[7:11], handle, atol=1e-12)  # Meta-World's read-out
        np.testing.assert_allclose(obs[11:14], env.data.body("drawer_link").xpos + dd.DRAWER_HANDLE)
        np.testing.assert_array_equal(obs[:18], obs[18:36])
        assert not obs[36:].any()  # goal hidden for every task
        assert info["successes"].shape == (4,)


def test_start_states_per_task(envs):
    for task, env in envs.items():
        for _ in range(3):
            env.reset()
            door = env.data.qpos[env._door_qpos]
            drawer = env.data.qpos[env._drawer_qpos]
            assert door == pytest.approx(dd.DOOR_OPEN_ANGLE if task == "door-close" else 0, abs=0.02)
            assert drawer == pytest.approx(dd.DRAWER_OPEN_SLIDE if task == "drawer-close" else 0,
                                           abs=0.01)
            offset = env.model.body("door").pos - scene.DOOR_POS
            assert np.abs(offset).max() <= dd.POSITION_NOISE and offset[2] == 0
    a, b = dd.make_door_drawer_env("door-open"), dd.make_door_drawer_env("door-open")
    np.testing.assert_array_equal(a.reset(seed=7)[0], b.reset(seed=7)[0])
    assert not np.array_equal(a.reset(seed=7)[0], a.reset(seed=8)[0])


def _metaworld_env(task: str, base_pos: np.ndarray):
    """Meta-World's own single-object env of ``task``, reset with its object at ``base_pos``."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[f"{task}-v3"]()
    env._set_task_called = True
    env._freeze_rand_vec = True
    env._last_rand_vec = base_pos.copy()
    env.reset()
    return env


def test_success_tests_are_metaworlds_own(envs):
    """At many door angles and drawer slides, each task's test agrees with its Meta-World env."""
    env = envs["door-open"]
    env.reset(seed=1)
    door_pos, drawer_pos = env.model.body("door").pos.copy(), env.model.body("drawer").pos.copy()
    refs = {t: _metaworld_env(t, door_pos if t.startswith("door") else drawer_pos) for t in dd.TASKS}
    rng = np.random.default_rng(0)
    angles = np.r_[np.linspace(-2.0, 0.0, 40), rng.uniform(-2.0, 0.0, 20)]
    slides = np.r_[np.linspace(-0.17, 0.0, 40), rng.uniform(-0.17, 0.0, 20)]
    seen = np.zeros((2, 4), dtype=bool)
    for angle, slide in zip(angles, slides, strict=True):
        env.data.qpos[env._door_qpos], env.data.qpos[env._drawer_qpos] = angle, slide
        mujoco.mj_forward(env.model, env.data)
        ours = dd.task_successes(env.model, env.data)
        for i, task in enumerate(dd.TASKS):
            ref = refs[task]
            joint = "doorjoint" if task.startswith("door") else "goal_slidey"
            ref.data.qpos[ref.model.joint(joint).qposadr.item()] = angle if joint == "doorjoint" else slide
            mujoco.mj_forward(ref.model, ref.data)
            _, info = ref.evaluate_state(ref._get_obs(), np.zeros(4))
            assert bool(info["success"]) == ours[i], (task, angle, slide)
            seen[int(ours[i]), i] = True
    assert seen.all()  # every test was seen both true and false


@pytest.mark.parametrize("task", dd.TASKS)
def test_scripted_policy_succeeds_in_a_seeded_episode(envs, task):
    env, policy = envs[task], data.ScriptedPolicy(task)
    obs, _ = env.reset(seed=11)
    solved = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(dd.EPISODE_STEPS):
            obs, reward, terminated, truncated, info = env.step(policy.act(env, obs))
            solved.append(info["success"])
            assert reward == float(info["success"]) and not terminated
    assert solved[-1] and any(solved)
    assert truncated  # the 200th step is the time limit, success does not end the episode


def test_generated_data_carries_oracle_for_all_tasks_and_is_seeded(tmp_path):
    path = data.generate_door_drawer("drawer-close", "scripted-mix", 300, seed=2, progress=False,
                                     root=tmp_path / "a")
    episodes = list(minari.MinariDataset(path).iterate_episodes())
    assert [len(ep.rewards) for ep in episodes] == [200, 100]
    for ep in episodes:
        assert ep.observations.shape == (len(ep.rewards) + 1, 39)
        assert set(ep.infos["oracle"]) == set(dd.TASKS)
        np.testing.assert_array_equal(ep.rewards, ep.infos["oracle"]["drawer-close"][1:])
        assert ep.infos["oracle"]["drawer-close"][0] == 0  # starts open
        assert ep.infos["oracle"]["door-close"].all()  # the door stays closed meanwhile
    again = data.generate_door_drawer("drawer-close", "scripted-mix", 300, seed=2, progress=False,
                                      root=tmp_path / "b")
    for ep, ep2 in zip(episodes, minari.MinariDataset(again).iterate_episodes(), strict=True):
        np.testing.assert_array_equal(ep.observations, ep2.observations)
        np.testing.assert_array_equal(ep.actions, ep2.actions)


def test_tiny_build_has_oracle_success_of_shared_data(tmp_path):
    spec = yaml.safe_load(open(SPEC))
    for task in spec["tasks"]:
        task["source"]["params"]["transitions"] = 200
    spec["sharing"] = [{"kind": "none"}, {"kind": "all"}, {"kind": "uds"}]
    spec["output"]["dir"] = str(tmp_path / "out")
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    manifest = api.build(load_spec(path), spec_path=str(path))
    text = str(manifest)
    assert "oracle_success_shared" in text
    stats = _shared_success(manifest, "uds")
    assert set(stats) == set(dd.TASKS) and all(0.0 <= v <= 1.0 for v in stats.values())
    # Door data leaves the drawer closed (a drawer-close success); nothing but drawer-open's own
    # data pulls it fully out.
    assert stats["drawer-open"] < 0.05 < 0.5 < stats["drawer-close"]


def _shared_success(manifest: dict, policy: str) -> dict[str, float]:
    found = {}

    def walk(node, path):
        if isinstance(node, dict):
            if "oracle_success_shared" in node and policy in path:
                found[path[-1]] = node["oracle_success_shared"]
            for key, value in node.items():
                walk(value, (*path, str(key)))
        elif isinstance(node, list):
            for value in node:
                walk(value, path)

    walk(manifest, ())
    return found


def test_evaluation_env_is_the_data_env():
    from train.envs import metaworld_env
    from train.evaluate import parse_evaluation

    spec = load_spec(SPEC)
    manifest = {"spec": spec.model_dump(mode="json"), "tasks": spec.task_names}
    evaluation = parse_evaluation(manifest)
    for task in dd.TASKS:
        ev = metaworld_env(evaluation.envs[task], seed=0, max_episode_steps=300).unwrapped
        gen = data.scene.make_door_drawer_env(task)
        assert isinstance(ev, dd.SawyerDoorDrawerEnv) and ev.task == task
        assert open(ev.model_name).read() == open(gen.model_name).read()
        assert ev.max_path_length >= 300
        np.testing.assert_array_equal(ev.reset(seed=5)[0], gen.reset(seed=5)[0])


def test_bad_params_are_one_line_errors():
    with pytest.raises(ValueError, match=r"metaworld-door-drawer: task must be one of door-open"):
        cache.ensure_dataset("metaworld-door-drawer",
                             {"task": "window-open", "quality": "expert", "transitions": 10,
                              "seed": 0}, progress=False)
    with pytest.raises(ValueError, match=r"unknown parameter 'scene'"):
        cache.cache_key("metaworld-door-drawer", {"task": "door-open", "quality": "expert",
                                                  "transitions": 10, "seed": 0, "scene": 1})
