"""One Meta-World scene with a door and a drawer, and its four tasks on one observation space.

``SawyerDoorDrawerEnv`` subclasses Meta-World's ``SawyerXYZEnv`` on the scene of
``door_drawer_scene`` (Meta-World's Sawyer base, the door of ``sawyer_door_pull.xml`` on the
left, the drawer of ``sawyer_drawer.xml`` on the right). Registered as
``relabel/DoorDrawer-<task>-v1`` for the tasks door-open, door-close, drawer-open, drawer-close.

Observation (39 floats, Meta-World's layout; every task sees the same meaning)::

    0:3    hand xyz                  18:36  the same 18 values of the previous frame
    3      gripper opening in [0, 1]  36:39  goal xyz: always zero (hidden), as for the
    4:7    door handle xyz                  single-object data (``metaworld.py``)
    7:11   door handle quaternion (x, y, z, w: Meta-World door envs' read-out)
    11:14  drawer handle xyz (drawer-open's read-out: drawer_link + (0, -0.16, 0))
    14:18  drawer_link quaternion (w, x, y, z: Meta-World drawer envs' read-out)

Start state of task t (drawn at every reset from the env's seeded ``np_random``): the hand at
``HAND_INIT``; door and drawer bodies at their nominal positions plus uniform noise of
+-``POSITION_NOISE`` (door x and y, drawer x; Meta-World also keeps the drawer's y fixed); the
task's own object in the state Meta-World's env of the task starts it in (door-close: door open
at -pi/2 as ``SawyerDoorCloseEnvV3``; drawer-close: drawer out by 0.15 as
``SawyerDrawerCloseEnvV3``), the other object closed.

Reward: 1.0 when the task's own Meta-World success test holds, else 0.0; with ``dense=True``
the task's Meta-World v3 shaped reward instead (``door_drawer_reward``, 0 to 10), which the
online collector learns from. ``info["success"]``
is that test; ``info["successes"]`` holds all four tests, (4,) bool in ``TASKS`` order, each
the success test of that task's Meta-World env with the target its ``reset_model`` derives from
the object's base position (``task_successes``). Episodes: ``EPISODE_STEPS`` steps, never ended
at success (``terminated`` is always False).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.spaces import Box
from metaworld.sawyer_xyz_env import RenderMode, SawyerXYZEnv

from relabel.sources.generate.door_drawer_reward import RewardInputs, dense_reward
from relabel.sources.generate.door_drawer_scene import DOOR_POS, DRAWER_POS, scene_path

TASKS = ("door-open", "door-close", "drawer-open", "drawer-close")
EPISODE_STEPS = 200
HAND_INIT = np.array([0.0, 0.6, 0.2])
POSITION_NOISE = 0.03
DOOR_OPEN_ANGLE = -1.5708  # SawyerDoorCloseEnvV3 starts its door here
DRAWER_OPEN_SLIDE = -0.15  # SawyerDrawerCloseEnvV3 starts its drawer here (-maxDist)
DRAWER_HANDLE = np.array([0.0, -0.16, 0.0])  # drawer_link -> handle, drawer-open's read-out
DRAWER_CLOSE_HANDLE = np.array([0.0, -0.16, 0.05])  # drawer-close's read-out of the handle
#: task -> (object, offset of its Meta-World target from the object's base body position)
TARGET_OFFSETS = {
    "door-open": ("door", np.array([-0.3, -0.45, 0.0])),
    "door-close": ("door", np.array([0.2, -0.2, 0.0])),
    "drawer-open": ("drawer", np.array([0.0, -0.36, 0.09])),
    "drawer-close": ("drawer", np.array([0.0, -0.16, 0.09])),
}
#: success radii of the Meta-World envs' ``evaluate_state``
DOOR_OPEN_RADIUS = 0.08  # |handle x - target x|
DOOR_CLOSE_RADIUS = 0.08  # |handle - target|
DRAWER_OPEN_RADIUS = 0.03  # |handle - target|
DRAWER_CLOSE_RADIUS = SawyerXYZEnv.TARGET_RADIUS + 0.015  # |handle (close read-out) - target|


def env_id(task: str) -> str:
    """The gymnasium id of a task in the door/drawer scene."""
    return f"relabel/DoorDrawer-{task}-v1"


def check_task(task: str) -> None:
    """``ValueError`` (one line) unless ``task`` is one of ``TASKS``."""
    if task not in TASKS:
        raise ValueError(f"door-drawer: task must be one of {', '.join(TASKS)}; got {task!r}")


def task_successes(model: Any, data: Any) -> np.ndarray:
    """The four tasks' success tests on one simulator state, (4,) bool in ``TASKS`` order."""
    handle = data.geom("handle").xpos
    door = model.body("door").pos
    link = data.body("drawer_link").xpos
    drawer = model.body("drawer").pos
    door_open = abs(handle[0] - (door[0] + TARGET_OFFSETS["door-open"][1][0]))
    door_close = np.linalg.norm(handle - (door + TARGET_OFFSETS["door-close"][1]))
    drawer_open = np.linalg.norm(link + DRAWER_HANDLE - drawer - TARGET_OFFSETS["drawer-open"][1])
    drawer_close = np.linalg.norm(
        link + DRAWER_CLOSE_HANDLE - drawer - TARGET_OFFSETS["drawer-close"][1])
    return np.array([door_open <= DOOR_OPEN_RADIUS, door_close <= DOOR_CLOSE_RADIUS,
                     drawer_open <= DRAWER_OPEN_RADIUS, drawer_close <= DRAWER_CLOSE_RADIUS])


class SawyerDoorDrawerEnv(SawyerXYZEnv):
    """The door/drawer scene with one of its four tasks (see the module docstring).

    Args:
        task: one of ``TASKS``.
        render_mode: gymnasium MuJoCo render mode ("rgb_array" for offscreen pictures).
        camera_name: camera of rendered frames (Meta-World's, e.g. "corner").
        width: rendered width in pixels.
        height: rendered height in pixels.
        dense: reward the task's Meta-World v3 shaped reward instead of binary success.
    """

    def __init__(self, task: str = "door-open", render_mode: RenderMode | None = None,
                 camera_name: str | None = None, width: int = 480, height: int = 480,
                 dense: bool = False) -> None:
        check_task(task)
        self._scene_file = str(scene_path())  # read by model_name inside super().__init__
        super().__init__(hand_low=(-0.5, 0.40, 0.05), hand_high=(0.5, 1.0, 0.5),
                         render_mode=render_mode, camera_name=camera_name, width=width,
                         height=height)
        self.task = task
        self.task_index = TASKS.index(task)
        self.hand_init_pos = HAND_INIT.copy()
        noise = np.full(3, POSITION_NOISE)
        self._random_reset_space = Box(-noise, noise, dtype=np.float64)  # door x, y; drawer x
        self.goal_space = Box(self.hand_low, self.hand_high, dtype=np.float64)
        self._partially_observable = True
        self._set_task_called = True  # one fixed task: no Meta-World task object to set
        self._freeze_rand_vec = False
        self.seeded_rand_vec = True  # positions from self.np_random, seeded by seed()
        self.max_path_length = EPISODE_STEPS
        self._door_qpos = self.model.joint("doorjoint").qposadr.item()
        self._door_qvel = self.model.joint("doorjoint").dofadr.item()
        self._drawer_qpos = self.model.joint("goal_slidey").qposadr.item()
        self._drawer_qvel = self.model.joint("goal_slidey").dofadr.item()
        self.successes = np.zeros(len(TASKS), dtype=bool)
        self.dense = dense
        self.obj_init = np.zeros(3)

    @property
    def model_name(self) -> str:
        return self._scene_file

    @property
    def _target_site_config(self) -> list[tuple[str, Any]]:
        return []

    def _get_pos_objects(self) -> np.ndarray:
        return np.concatenate([self.data.geom("handle").xpos,
                               self.data.body("drawer_link").xpos + DRAWER_HANDLE])

    def _get_quat_objects(self) -> np.ndarray:
        # The door envs' read-out, scipy's Rotation.from_matrix(xmat).as_quat() (x, y, z, w),
        # computed by MuJoCo (a quarter of the step's time in scipy); the sign is scipy's, w >= 0.
        wxyz = np.empty(4)
        mujoco.mju_mat2Quat(wxyz, self.data.geom("handle").xmat)
        door = wxyz[[1, 2, 3, 0]] if wxyz[0] >= 0 else -wxyz[[1, 2, 3, 0]]
        return np.concatenate([door, self.data.body("drawer_link").xquat])

    def target(self, task: str | None = None) -> np.ndarray:
        """The Meta-World target of ``task`` (default: this env's task) in the current layout."""
        obj, offset = TARGET_OFFSETS[task or self.task]
        return self.model.body(obj).pos + offset

    def reset_model(self) -> np.ndarray:
        # The hand moves to its start with both objects closed, then the objects take their
        # start state: an open door would be in the hand's way.
        self._reset_hand()
        noise = self._get_state_rand_vec()
        self.model.body("door").pos = DOOR_POS + np.array([noise[0], noise[1], 0.0])
        self.model.body("drawer").pos = DRAWER_POS + np.array([noise[2], 0.0, 0.0])
        qpos, qvel = self.data.qpos.copy(), self.data.qvel.copy()
        qpos[self._door_qpos] = DOOR_OPEN_ANGLE if self.task == "door-close" else 0.0
        qpos[self._drawer_qpos] = DRAWER_OPEN_SLIDE if self.task == "drawer-close" else 0.0
        qvel[self._door_qvel] = qvel[self._drawer_qvel] = 0.0
        self._target_pos = self.target()
        self.model.site("goal").pos = self._target_pos
        self.set_state(qpos, qvel)  # runs mj_forward
        self.obj_init = self._task_object_start()
        self.successes = task_successes(self.model, self.data)
        return self._get_obs()

    def _task_object_start(self) -> np.ndarray:
        """The object start the task's own env records (``RewardInputs.obj_init``)."""
        if self.task == "drawer-close":
            return self.data.body("drawer_link").xpos + DRAWER_CLOSE_HANDLE
        return self.model.body("door" if self.task.startswith("door") else "drawer").pos.copy()

    def reward_inputs(self, obs: np.ndarray) -> RewardInputs:
        """What the task's Meta-World reward reads, at the current state (``obs`` its reading)."""
        if self.task.startswith("door"):
            obj = obs[4:7]
        elif self.task == "drawer-open":
            obj = obs[11:14]
        else:
            obj = obs[11:14] + DRAWER_CLOSE_HANDLE - DRAWER_HANDLE
        return RewardInputs(
            hand=np.array(obs[:3]), tcp=np.array(self.tcp_center), obj=np.array(obj),
            target=self.target(), door_angle=float(self.data.qpos[self._door_qpos]),
            init_tcp=np.array(self.init_tcp), obj_init=np.array(self.obj_init),
            hand_init=np.array(self.hand_init_pos), target_radius=float(self.TARGET_RADIUS))

    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``seed`` reseeds the position noise (Meta-World's ``seed``).

        Meta-World's own reset runs ``reset_model`` twice (and ignores ``seed``); once is enough.
        """
        if seed is not None:
            self.seed(seed)
        self.curr_path_length = 0
        mujoco.mj_resetData(self.model, self.data)
        obs = self.reset_model()
        self._prev_obs = obs[:18].copy()
        obs[18:36] = self._prev_obs
        if self.render_mode == "human":
            self.render()
        return obs.astype(np.float64), {"success": bool(self.successes[self.task_index]),
                                        "successes": self.successes.copy()}

    def evaluate_state(self, obs: np.ndarray, action: np.ndarray) -> tuple[float, dict[str, Any]]:
        self.successes = task_successes(self.model, self.data)
        own = bool(self.successes[self.task_index])
        reward = dense_reward(self.task, self.reward_inputs(obs), action) if self.dense else float(own)
        return reward, {"success": own, "successes": self.successes.copy()}


def make_door_drawer_env(task: str, seed: int | None = None, **kwargs: Any) -> SawyerDoorDrawerEnv:
    """The env of ``task`` in the door/drawer scene, seeded if ``seed`` is given."""
    env = SawyerDoorDrawerEnv(task, **kwargs)
    if seed is not None:
        env.seed(seed)
    return env


def register_envs() -> None:
    """Register ``relabel/DoorDrawer-<task>-v1`` for the four tasks (idempotent)."""
    for task in TASKS:
        if env_id(task) not in gym.registry:
            gym.register(id=env_id(task),
                         entry_point="relabel.sources.generate.door_drawer:make_door_drawer_env",
                         kwargs={"task": task}, max_episode_steps=EPISODE_STEPS)


register_envs()
