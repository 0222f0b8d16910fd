"""Dense rewards of the door/drawer tasks: Meta-World v3's shaped rewards, read off the scene.

Each task's reward is the one its own Meta-World v3 env computes (``reward_function_version
"v2"``, the default of every v3 env), with every quantity it reads taken from the door/drawer
scene instead: the hand (``obs[:3]``, the fingers' centre), the task's object in the read-out
that task's env uses (door handle ``obs[4:7]``; drawer handle ``obs[11:14]``, moved to
drawer-close's read-out for drawer-close), the task's target (``SawyerDoorDrawerEnv.target``)
and what the env remembers from its reset (the fingers' centre, the object's start). The shaping
pieces are Meta-World's own ``reward_utils.tolerance`` and ``hamacher_product``. Scale: 0 to 10,
10 at the task's own success test, as in Meta-World.

``tests/relabel/test_collect.py`` puts Meta-World's env of each task in the scene's object and
gripper state and checks the two rewards agree.

| task | reward (Meta-World v3, ``compute_reward``) |
|---|---|
| door-open | 2 h(ready, grab) + 8 opened; 10 once the handle's x is within 0.08 of the target's |
| door-close | 3 hand_in_place + 6 in_place; 10 once the handle is within 0.05 of the target |
| drawer-open | 5 (caging + opening) |
| drawer-close | 10 h(h(reach, closed), in_place); 10 once the handle is within the success radius |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from metaworld.utils import reward_utils as ru

DOOR_HANDLE_SHIFT = np.array([-0.05, 0.0, 0.0])  # door-open aims beside the handle
DRAWER_MAX_DIST = 0.2  # SawyerDrawerOpenEnvV3.maxDist
DOOR_CLOSE_RADIUS = 0.05  # SawyerDoorCloseEnvV3's _TARGET_RADIUS of its reward


@dataclass(frozen=True)
class RewardInputs:
    """What a task's Meta-World reward reads, at one state of the scene.

    Attributes:
        hand: ``obs[:3]``, the fingers' centre as observed (3,).
        tcp: the fingers' centre now (``tcp_center``) (3,).
        obj: the task's object in its own env's read-out (3,).
        target: the task's target (3,).
        door_angle: the door's hinge angle (rad; opening is negative).
        init_tcp: the fingers' centre after the reset's hand move (3,).
        obj_init: the object's start, as the task's env records it (3,): the door's base body
            (door-close), the handle in drawer-close's read-out (drawer-close), else unused.
        hand_init: the hand's start (3,).
        target_radius: ``SawyerXYZEnv.TARGET_RADIUS``.
    """

    hand: np.ndarray
    tcp: np.ndarray
    obj: np.ndarray
    target: np.ndarray
    door_angle: float
    init_tcp: np.ndarray
    obj_init: np.ndarray
    hand_init: np.ndarray
    target_radius: float


def door_open(x: RewardInputs, action: np.ndarray) -> float:
    """SawyerDoorEnvV3's reward (door-open)."""
    grab = float((np.clip(action[3], -1, 1) + 1.0) / 2.0)
    door = x.obj + DOOR_HANDLE_SHIFT
    threshold = 0.12
    radius = float(np.linalg.norm(x.hand[:2] - door[:2]))
    floor = 0.0 if radius <= threshold else 0.04 * np.log(radius - threshold) + 0.4
    above_floor = 1.0 if x.hand[2] >= floor else ru.tolerance(
        floor - x.hand[2], bounds=(0.0, 0.01), margin=floor / 2.0, sigmoid="long_tail")
    in_place = ru.tolerance(float(np.linalg.norm(x.hand - door - np.array([0.05, 0.03, -0.01]))),
                            bounds=(0, threshold / 2.0), margin=0.5, sigmoid="long_tail")
    ready = ru.hamacher_product(above_floor, in_place)
    opened = 0.2 * float(x.door_angle < -np.pi / 90.0) + 0.8 * ru.tolerance(
        np.pi / 2.0 + np.pi / 6 + x.door_angle, bounds=(0, 0.5), margin=np.pi / 3.0,
        sigmoid="long_tail")
    if abs(x.obj[0] - x.target[0]) <= 0.08:
        return 10.0
    return float(2.0 * ru.hamacher_product(ready, grab) + 8.0 * opened)


def door_close(x: RewardInputs, action: np.ndarray) -> float:
    """SawyerDoorCloseEnvV3's reward."""
    del action
    tcp_to_target = float(np.linalg.norm(x.tcp - x.target))
    obj_to_target = float(np.linalg.norm(x.obj - x.target))
    if obj_to_target < DOOR_CLOSE_RADIUS:
        return 10.0
    in_place = ru.tolerance(obj_to_target, bounds=(0, DOOR_CLOSE_RADIUS),
                            margin=float(np.linalg.norm(x.obj_init - x.target)), sigmoid="gaussian")
    hand_margin = float(np.linalg.norm(x.hand_init - x.obj)) + 0.1
    hand_in_place = ru.tolerance(tcp_to_target, bounds=(0, 0.25 * DOOR_CLOSE_RADIUS),
                                 margin=hand_margin, sigmoid="gaussian")
    return float(3 * hand_in_place + 6 * in_place)


def drawer_open(x: RewardInputs, action: np.ndarray) -> float:
    """SawyerDrawerOpenEnvV3's reward."""
    del action
    handle_error = float(np.linalg.norm(x.obj - x.target))
    opening = ru.tolerance(handle_error, bounds=(0, 0.02), margin=DRAWER_MAX_DIST,
                           sigmoid="long_tail")
    handle_init = x.target + np.array([0.0, DRAWER_MAX_DIST, 0.0])
    scale = np.array([3.0, 3.0, 1.0])
    caging = ru.tolerance(float(np.linalg.norm((x.obj - x.hand) * scale)), bounds=(0, 0.01),
                          margin=float(np.linalg.norm((handle_init - x.init_tcp) * scale)),
                          sigmoid="long_tail")
    return float(5.0 * (caging + opening))


def drawer_close(x: RewardInputs, action: np.ndarray) -> float:
    """SawyerDrawerCloseEnvV3's reward."""
    obj_to_target = float(np.linalg.norm(x.obj - x.target))
    if obj_to_target <= x.target_radius + 0.015:
        return 10.0
    init_to_target = float(np.linalg.norm(x.obj_init - x.target))
    in_place = ru.tolerance(obj_to_target, bounds=(0, x.target_radius),
                            margin=abs(init_to_target - x.target_radius), sigmoid="long_tail")
    radius = 0.005
    tcp_to_obj = float(np.linalg.norm(x.obj - x.tcp))
    tcp_to_obj_init = float(np.linalg.norm(x.obj_init - x.init_tcp))
    reach = ru.tolerance(tcp_to_obj, bounds=(0, radius), margin=abs(tcp_to_obj_init - radius),
                         sigmoid="gaussian")
    reach = ru.hamacher_product(reach, min(max(0, action[-1]), 1))
    return float(10.0 * ru.hamacher_product(reach, in_place))


DENSE_REWARDS = {"door-open": door_open, "door-close": door_close, "drawer-open": drawer_open,
                 "drawer-close": drawer_close}


def dense_reward(task: str, inputs: RewardInputs, action: Any) -> float:
    """The dense reward of ``task`` at ``inputs`` after ``action`` (4,)."""
    return DENSE_REWARDS[task](inputs, np.asarray(action, dtype=np.float64))
