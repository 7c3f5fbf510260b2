"""Scripted oracle experts over privileged simulator state, for the ``pd_ee_delta_pose`` controller.

The oracle is stateless: on every call it re-derives its phase from the current object, TCP and gripper state,
so a fresh oracle can take over from any state (after random actions, mid-grasp, holding the wrong object...).
It returns the action and the phase name it is in (phases are the TASR target intervals of the suite).

Action layout (normalised to [-1, 1] by ManiSkill): ``[dx, dy, dz, drx, dry, drz, gripper]``; position deltas are
scaled by 0.1 m and rotation deltas by 0.1 rad, gripper +1 opens, -1 closes. ManiSkill 3.0.1 applies the rotation
part in the TCP frame, whose z axis points down, so a positive ``drz`` *decreases* the world yaw: the yaw command
below is sign-flipped accordingly (measured here: +0.5 drz turned the TCP by about -1.1 deg per step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

from tdagger_dist.sim.envs import PYRAMID_SLOT_OFFSET

POS_SCALE = 0.1  # metres per unit of normalised position action
ROT_SCALE = 0.1  # radians per unit of normalised rotation action
CRUISE_Z = 0.12  # TCP height for moves between objects (metres above the table)
OPEN, CLOSE = 1.0, -1.0
GRIPPER_OPEN_Q = 0.035  # finger joint position (m) above which the gripper counts as open (max 0.04)
GRIPPER_EMPTY_Q = 0.004  # fully closed on nothing


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().reshape(-1).astype(np.float64)


def _yaw(q: torch.Tensor) -> float:
    m = quaternion_to_matrix(q.reshape(1, 4))[0].cpu().numpy()
    return math.atan2(m[1, 0], m[0, 0])


def _wrap(angle: float, period: float) -> float:
    """Wrap to [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


@dataclass
class PickPlaceState:
    """What one pick-and-place skill sees (world frame, metres, radians)."""

    tcp: np.ndarray  # (3,)
    tcp_yaw: float
    finger_q: float  # finger joint position, 0 (closed) .. 0.04 (open)
    obj: np.ndarray  # (3,) object centre
    obj_yaw: float
    grasped: bool
    place: np.ndarray  # (3,) where the object's centre must end
    release: bool  # open the gripper at the place point (stack) or hold it there (pick to goal)
    place_yaw: float | None = None  # turn the held object to this yaw (mod 90 deg) before lowering it


def _move(tcp: np.ndarray, target: np.ndarray, gain: float = 1.0) -> np.ndarray:
    return np.clip((target - tcp) * gain / POS_SCALE, -1.0, 1.0)


def pick_place_action(s: PickPlaceState) -> tuple[np.ndarray, str]:
    """One step of pick-and-place: returns (action (7,), phase name)."""
    action = np.zeros(7)
    # Turn the gripper to the cube's nearest equivalent yaw (cube: 90 deg symmetry, gripper: 180 deg).
    yaw_err = _wrap(s.obj_yaw - s.tcp_yaw, math.pi / 2)
    if s.grasped:
        action[6] = CLOSE
        turn = 0.0 if s.place_yaw is None else _wrap(s.place_yaw - s.obj_yaw, math.pi / 2)
        action[5] = np.clip(-turn / ROT_SCALE, -1.0, 1.0)  # sign-flipped: see module docstring
        d_xy = s.place[:2] - s.obj[:2]
        dist = float(np.linalg.norm(d_xy))
        lowering = s.obj[2] < s.place[2] + 0.03
        if dist > 0.03 or (dist > 0.01 and not lowering):
            if lowering and s.tcp[2] < CRUISE_Z - 0.02:
                action[:3] = _move(s.tcp, np.array([s.tcp[0], s.tcp[1], CRUISE_Z]))
                return action, "lift"
            action[:3] = _move(s.tcp, np.array([s.tcp[0] + d_xy[0], s.tcp[1] + d_xy[1], CRUISE_Z]))
            return action, "transport"
        if abs(turn) > 4 * math.pi / 180 and not lowering:
            action[:3] = _move(s.tcp, np.array([s.tcp[0] + d_xy[0], s.tcp[1] + d_xy[1], s.tcp[2]]))
            return action, "transport"
        dz = s.place[2] - s.obj[2]
        if dz < -0.006 or not s.release:
            action[:3] = _move(s.tcp, s.tcp + np.array([d_xy[0], d_xy[1], dz]))
            return action, "lower" if s.release else "transport"
        action[6] = OPEN
        return action, "release"

    action[6] = OPEN
    at_place = float(np.linalg.norm(s.obj[:2] - s.place[:2])) <= 0.015 and abs(s.obj[2] - s.place[2]) <= 0.01
    if s.release and at_place:
        action[:3] = _move(s.tcp, np.array([s.tcp[0], s.tcp[1], CRUISE_Z]))
        return action, "retreat"
    d_xy = s.obj[:2] - s.tcp[:2]
    aligned = float(np.linalg.norm(d_xy)) <= 0.008 and abs(yaw_err) <= 4 * math.pi / 180
    action[5] = np.clip(-yaw_err / ROT_SCALE, -1.0, 1.0)  # sign-flipped: see module docstring
    low = s.tcp[2] < s.obj[2] + 0.03
    if not aligned:
        if low and float(np.linalg.norm(d_xy)) > 0.02:
            action[:3] = _move(s.tcp, np.array([s.tcp[0], s.tcp[1], s.obj[2] + 0.06]))
        else:
            hover = max(s.obj[2] + 0.06, s.tcp[2]) if float(np.linalg.norm(d_xy)) > 0.02 else s.tcp[2]
            action[:3] = _move(s.tcp, np.array([s.obj[0], s.obj[1], hover]))
        return action, "reach"
    if s.finger_q < GRIPPER_OPEN_Q and s.tcp[2] > s.obj[2] + 0.01:
        action[:3] = _move(s.tcp, np.array([s.obj[0], s.obj[1], s.tcp[2]]))
        return action, "reach"  # open fully before descending
    if s.tcp[2] - s.obj[2] > 0.004:
        action[:3] = _move(s.tcp, np.array([s.obj[0], s.obj[1], s.obj[2]]))
        return action, "descend"
    if s.finger_q <= GRIPPER_EMPTY_Q:  # closed on nothing: back off and retry
        action[:3] = _move(s.tcp, np.array([s.tcp[0], s.tcp[1], s.obj[2] + 0.06]))
        return action, "reach"
    action[:3] = _move(s.tcp, s.obj)
    action[6] = CLOSE
    return action, "grasp"


class Oracle:
    """Base oracle: subclasses map the task state to one or more pick-and-place skills."""

    phases: tuple[str, ...] = ()

    def __init__(self, env: Any) -> None:
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.phase = "reach"

    def _common(self) -> tuple[np.ndarray, float, float]:
        agent = self.env.agent
        tcp = agent.tcp.pose
        finger_q = float(agent.robot.get_qpos()[0, -1])
        return _np(tcp.p), _yaw(tcp.q), finger_q

    def _skill(self, obj: Any, place: np.ndarray, release: bool, align_to: Any = None) -> PickPlaceState:
        tcp, tcp_yaw, finger_q = self._common()
        grasped = bool(self.env.agent.is_grasping(obj)[0])
        place_yaw = None if align_to is None else _yaw(align_to.pose.q)
        return PickPlaceState(
            tcp, tcp_yaw, finger_q, _np(obj.pose.p), _yaw(obj.pose.q), grasped, place, release, place_yaw
        )

    def act(self) -> np.ndarray:
        """The oracle's action (7,) float32 at the current state; sets :attr:`phase`."""
        action, self.phase = self._act()
        return action.astype(np.float32)

    def _act(self) -> tuple[np.ndarray, str]:
        raise NotImplementedError


class StackCubeOracle(Oracle):
    """Pick cube A, place it centred on cube B, release, retreat."""

    phases = ("reach", "descend", "grasp", "lift", "transport", "lower", "release", "retreat")

    def _act(self) -> tuple[np.ndarray, str]:
        env = self.env
        place = _np(env.cubeB.pose.p) + np.array([0.0, 0.0, env.half_a + env.half_size_b + 0.002])
        return pick_place_action(self._skill(env.cubeA, place, release=True, align_to=env.cubeB))


class PickCubeOracle(Oracle):
    """Pick the cube and hold it still at the goal point."""

    phases = ("reach", "descend", "grasp", "lift", "transport")

    def _act(self) -> tuple[np.ndarray, str]:
        env = self.env
        s = self._skill(env.cube, _np(env.goal_site.pose.p), release=False)
        if s.grasped:  # go straight to the goal (it is in free space), slowing down near it so the robot settles
            action = np.zeros(7)
            action[6] = CLOSE
            action[:3] = _move(s.tcp, s.tcp + (s.place - s.obj), gain=0.8)
            return action, "transport"
        return pick_place_action(s)


class StackPyramidOracle(Oracle):
    """Stage 1-2: A into the slot next to B, turned to B's yaw. Stage 3: C on top, centred between A and B."""

    phases = ("reach_a", "grasp_a", "place_a", "reach_c", "grasp_c", "place_c", "retreat")
    _stage_names = {
        "reach": "reach",
        "descend": "grasp",
        "grasp": "grasp",
        "lift": "place",
        "transport": "place",
        "lower": "place",
        "release": "place",
    }

    def _act(self) -> tuple[np.ndarray, str]:
        env = self.env
        a, b = _np(env.cubeA.pose.p), _np(env.cubeB.pose.p)
        slot = np.array([b[0] + PYRAMID_SLOT_OFFSET[0], b[1] + PYRAMID_SLOT_OFFSET[1], 0.02])
        holding_a = bool(env.agent.is_grasping(env.cubeA)[0])
        pair_done = float(np.linalg.norm(a[:2] - slot[:2])) <= 0.015 and abs(a[2] - 0.02) <= 0.01 and not holding_a
        if not pair_done:
            action, phase = pick_place_action(self._skill(env.cubeA, slot, release=True, align_to=env.cubeB))
            return action, f"{self._stage_names.get(phase, 'reach')}_a" if phase != "retreat" else "place_a"
        top = np.array([(a[0] + b[0]) / 2, (a[1] + b[1]) / 2, 0.02 + 0.04 + 0.003])
        action, phase = pick_place_action(self._skill(env.cubeC, top, release=True, align_to=env.cubeB))
        return action, "retreat" if phase == "retreat" else f"{self._stage_names.get(phase, 'reach')}_c"


ORACLES: dict[str, type[Oracle]] = {
    "stack_cube": StackCubeOracle,
    "pick_cube": PickCubeOracle,
    "stack_pyramid": StackPyramidOracle,
}


def make_oracle(family: str, env: Any) -> Oracle:
    """The oracle for a task family; unknown families raise with the list of choices."""
    if family not in ORACLES:
        raise ValueError(f"no oracle for family {family!r}; choose one of {sorted(ORACLES)}")
    return ORACLES[family](env)
