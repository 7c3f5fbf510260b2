"""ManiSkill3 task variants of the ID->OOD suite (state observations, CPU simulation).

Each family subclasses the ManiSkill task it builds on and replaces its initial-state sampler with disjoint ID and
OOD regions chosen by the ``condition`` constructor argument. A *static* variant changes the initial-state
distribution; a *stage-triggered* variant starts from the ID distribution and, in the OOD condition only, moves an
object the moment the affected stage begins. The trigger state (fired flag, step, offset) and ``elapsed_steps`` are
part of :meth:`get_state_dict`, so a snapshot restores a branch exactly.

Frames and units: world frame, metres, radians; the robot base sits at x = -0.615 m (ManiSkill's placement);
the table top is z = 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import sapien
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv
from mani_skill.envs.tasks.tabletop.stack_pyramid import StackPyramidEnv
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from tdagger_dist.sim.registry import TaskSpec, check_condition, register_task

Box = tuple[tuple[float, float], tuple[float, float]]  # ((x_lo, y_lo), (x_hi, y_hi)) in metres
DEG = math.pi / 180.0
#: Cube yaw is drawn from this range in ID (and in every variant that does not shift yaw); a cube is symmetric
#: under 90 degree turns, so the OOD yaw range [30, 60] deg of PickCube-Yaw is disjoint from it modulo symmetry.
ID_YAW = (-15 * DEG, 15 * DEG)
OOD_YAW = (30 * DEG, 60 * DEG)


def _uniform(low: float, high: float, n: int) -> torch.Tensor:
    return low + torch.rand(n) * (high - low)


def _sample_xy(box: Box, n: int) -> torch.Tensor:
    (x0, y0), (x1, y1) = box
    return torch.stack([_uniform(x0, x1, n), _uniform(y0, y1, n)], dim=1)


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Quaternions (w, x, y, z) of rotations by ``yaw`` (N,) about world z -> (N, 4)."""
    zeros = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zeros, zeros, torch.sin(yaw / 2)], dim=1)


def _place(actor: Any, xy: torch.Tensor, z: float, yaw: torch.Tensor) -> None:
    xyz = torch.cat([xy, torch.full((xy.shape[0], 1), z)], dim=1)
    actor.set_pose(Pose.create_from_pq(p=xyz, q=_yaw_quat(yaw)))


_C = TypeVar("_C", bound=type)


def suite_variant(spec: TaskSpec) -> Callable[[_C], _C]:
    """Class decorator: register the env with ManiSkill under ``spec.env_id`` and the spec in the suite."""

    def wrap(cls: _C) -> _C:
        register_env(spec.env_id, max_episode_steps=spec.max_episode_steps)(cls)
        return register_task(spec)(cls)

    return wrap


class SuiteEnvMixin:
    """Condition handling, the stage trigger and task state shared by every suite env.

    Subclasses set ``regions`` (object name -> Box per condition), and stage-triggered ones set ``shift_object``,
    ``shift_offset`` (metres, world frame) and implement :meth:`_stage_begins`.
    """

    task_spec: ClassVar[TaskSpec]
    regions: ClassVar[dict[str, dict[str, Box]]] = {}
    yaw_range: ClassVar[dict[str, tuple[float, float]]] = {"id": ID_YAW, "ood": ID_YAW}
    shift_object: ClassVar[str | None] = None
    shift_offset: ClassVar[tuple[float, float, float]] = (0.0, 0.0, 0.0)
    shift_is_kinematic: ClassVar[bool] = False  # kinematic actors (PickCube's goal marker) have no velocity to zero

    def _init_condition(self, condition: str) -> None:
        self.condition = check_condition(condition)
        self._shift_fired = torch.zeros(1, dtype=torch.bool)
        self._shift_step = torch.full((1,), -1, dtype=torch.int32)

    @property
    def stage_triggered(self) -> bool:
        """Whether this variant's OOD change happens mid-episode."""
        return self.shift_object is not None

    @property
    def shift_fired(self) -> bool:
        """Whether the stage-triggered change has happened in this episode."""
        return bool(self._shift_fired[0])

    @property
    def shift_step(self) -> int:
        """Step index (elapsed steps) at which the change happened, -1 if it has not."""
        return int(self._shift_step[0])

    def region(self, obj: str) -> Box:
        """Initial xy box of object ``obj`` under this env's condition."""
        per_condition = self.regions[obj]
        return per_condition.get(self.condition, per_condition["id"])

    def _sample_objects(self, names: list[str], heights: list[float], n: int) -> None:
        lo, hi = self.yaw_range[self.condition]
        for name, z in zip(names, heights, strict=True):
            _place(getattr(self, name), _sample_xy(self.region(name), n), z, _uniform(lo, hi, n))
        self._shift_fired[:] = False
        self._shift_step[:] = -1

    def _stage_begins(self) -> bool:
        raise NotImplementedError

    def step(self, action: Any) -> Any:
        """Step the task; in a stage-triggered OOD episode, apply the shift the first time its stage begins."""
        obs, reward, terminated, truncated, info = super().step(action)  # type: ignore[misc]
        if self.stage_triggered and self.condition == "ood" and not self.shift_fired and self._stage_begins():
            actor = getattr(self, self.shift_object)  # type: ignore[arg-type]
            pose = actor.pose
            actor.set_pose(Pose.create_from_pq(p=pose.p + torch.tensor([self.shift_offset]), q=pose.q))
            if not self.shift_is_kinematic:
                actor.set_linear_velocity(torch.zeros(1, 3))
            self._shift_fired[:] = True
            self._shift_step[:] = int(self.elapsed_steps[0])
            info = self.get_info()
            obs = self.get_obs(info)
            terminated = info["success"].clone()
        return obs, reward, terminated, truncated, info

    def get_state_dict(self) -> dict[str, Any]:
        """Simulator state plus task state (elapsed steps, trigger flag and step) so branches restore exactly."""
        state = super().get_state_dict()  # type: ignore[misc]
        state["task"] = {
            "elapsed_steps": self.elapsed_steps.clone().reshape(1, 1).float(),
            "shift_fired": self._shift_fired.clone().reshape(1, 1).float(),
            "shift_step": self._shift_step.clone().reshape(1, 1).float(),
        }
        return state

    def set_state_dict(self, state: dict[str, Any], env_idx: Any = None) -> None:
        """Restore :meth:`get_state_dict` output, including ``elapsed_steps`` (ManiSkill does not restore it)."""
        state = dict(state)
        task = state.pop("task", None)
        super().set_state_dict(state, env_idx)  # type: ignore[misc]
        if task is not None:
            self._elapsed_steps[:] = task["elapsed_steps"].reshape(-1).to(self._elapsed_steps.dtype)
            self._shift_fired[:] = task["shift_fired"].reshape(-1) > 0.5
            self._shift_step[:] = task["shift_step"].reshape(-1).round().to(torch.int32)


# ----------------------------------------------------------------------------------------------------------
# StackCube: pick the red cube A and stack it on the green cube B.
# ----------------------------------------------------------------------------------------------------------
class SuiteStackCubeEnv(SuiteEnvMixin, StackCubeEnv):
    """StackCube with disjoint ID/OOD regions.

    **Task Description:** pick up the red cube A and place it on the green cube B, then let go.

    **Randomizations:** A and B xy uniform in their condition's box, yaw in ``yaw_range``; A's half size is
    ``half_size_a[condition]`` (the Size variant changes it).

    **Success Conditions:** A on B (xy within A's half diagonal + 5 mm, z offset = hA + hB within 5 mm), A static,
    A not grasped.
    """

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        "cubeA": {"id": ((-0.05, -0.15), (0.05, -0.05))},
        "cubeB": {"id": ((-0.05, 0.05), (0.05, 0.15))},
    }
    half_size_a: ClassVar[dict[str, float]] = {"id": 0.02, "ood": 0.02}
    half_size_b = 0.02

    def __init__(self, *args: Any, condition: str = "id", **kwargs: Any) -> None:
        self._init_condition(condition)
        self.half_a = self.half_size_a[condition]
        super().__init__(*args, robot_uids="panda", **kwargs)

    def _load_scene(self, options: dict[str, Any]) -> None:
        self.cube_half_size = torch.tensor([0.02] * 3)  # read by the base reward only
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.cubeA = actors.build_cube(
            self.scene,
            half_size=self.half_a,
            color=[1, 0, 0, 1],
            name="cubeA",
            initial_pose=sapien.Pose(p=[0, 0, 0.1]),
        )
        self.cubeB = actors.build_cube(
            self.scene,
            half_size=self.half_size_b,
            color=[0, 1, 0, 1],
            name="cubeB",
            initial_pose=sapien.Pose(p=[1, 0, 0.1]),
        )

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict[str, Any]) -> None:
        self.table_scene.initialize(env_idx)
        self._sample_objects(["cubeA", "cubeB"], [self.half_a, self.half_size_b], len(env_idx))

    def evaluate(self) -> dict[str, torch.Tensor]:
        """Success with per-cube half sizes (the base task assumes equal cubes)."""
        offset = self.cubeA.pose.p - self.cubeB.pose.p
        xy_flag = torch.linalg.norm(offset[..., :2], axis=1) <= math.sqrt(2) * self.half_a + 0.005
        z_flag = torch.abs(offset[..., 2] - (self.half_a + self.half_size_b)) <= 0.005
        on_b = xy_flag & z_flag
        static = self.cubeA.is_static(lin_thresh=1e-2, ang_thresh=0.5)
        grasped = self.agent.is_grasping(self.cubeA)
        return {
            "is_cubeA_grasped": grasped,
            "is_cubeA_on_cubeB": on_b,
            "is_cubeA_static": static,
            "success": (on_b & static & ~grasped).bool(),
        }

    def _get_obs_extra(self, info: dict[str, Any]) -> dict[str, Any]:
        obs = super()._get_obs_extra(info)
        obs["cube_half_sizes"] = torch.tensor([[self.half_a, self.half_size_b]])
        return obs

    def _stage_begins(self) -> bool:
        return bool(self.agent.is_grasping(self.cubeA)[0])


_SC_PHASES_EARLY = ("reach", "descend", "grasp")
_SC_PHASES_LATE = ("transport", "lower", "release")
_SC_INSTR = "pick up the red cube and stack it on the green cube"


@suite_variant(
    TaskSpec(
        "StackCube-Red",
        "stack_cube",
        "TD-StackCube-Red-v1",
        _SC_INSTR,
        "static",
        "red (picked) cube spawns 14 cm nearer the robot (x shifted by -0.14 m)",
        _SC_PHASES_EARLY,
        100,
    )
)
class StackCubeRedEnv(SuiteStackCubeEnv):
    """StackCube, OOD: the picked cube's spawn region shifted (affects reach/grasp)."""

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        "cubeA": {"id": ((-0.05, -0.15), (0.05, -0.05)), "ood": ((-0.19, -0.15), (-0.09, -0.05))},
        "cubeB": {"id": ((-0.05, 0.05), (0.05, 0.15))},
    }


@suite_variant(
    TaskSpec(
        "StackCube-Green",
        "stack_cube",
        "TD-StackCube-Green-v1",
        _SC_INSTR,
        "static",
        "green (target) cube spawns 15 cm further out (y shifted by +0.15 m)",
        _SC_PHASES_LATE,
        100,
    )
)
class StackCubeGreenEnv(SuiteStackCubeEnv):
    """StackCube, OOD: the target cube's spawn region shifted (affects transport/place)."""

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        "cubeA": {"id": ((-0.05, -0.15), (0.05, -0.05))},
        "cubeB": {"id": ((-0.05, 0.05), (0.05, 0.15)), "ood": ((-0.05, 0.20), (0.05, 0.30))},
    }


@suite_variant(
    TaskSpec(
        "StackCube-Size",
        "stack_cube",
        "TD-StackCube-Size-v1",
        _SC_INSTR,
        "static",
        "red cube is 2.8 cm instead of 4 cm wide (identity)",
        ("descend", "grasp", "lower", "release"),
        100,
    )
)
class StackCubeSizeEnv(SuiteStackCubeEnv):
    """StackCube, OOD: the picked cube's size changed (affects grasp and placement height)."""

    half_size_a: ClassVar[dict[str, float]] = {"id": 0.02, "ood": 0.014}


@suite_variant(
    TaskSpec(
        "StackCube-Green-Late",
        "stack_cube",
        "TD-StackCube-Green-Late-v1",
        _SC_INSTR,
        "stage_triggered",
        "green cube moves 20 cm (y +0.20 m) the moment the red cube is first grasped",
        _SC_PHASES_LATE,
        100,
    )
)
class StackCubeGreenLateEnv(SuiteStackCubeEnv):
    """StackCube, OOD: the target cube moves when the picked cube is first grasped (affects place)."""

    shift_object = "cubeB"
    shift_offset = (0.0, 0.20, 0.0)


# ----------------------------------------------------------------------------------------------------------
# PickCube: pick the red cube and bring it to a goal point in the air.
# ----------------------------------------------------------------------------------------------------------
class SuitePickCubeEnv(SuiteEnvMixin, PickCubeEnv):
    """PickCube with disjoint ID/OOD regions.

    **Task Description:** grasp the red cube and move it to the goal point (the green sphere).

    **Randomizations:** cube xy in its box, yaw in ``yaw_range``; goal xy in its box, height in ``goal_height``.

    **Success Conditions:** cube within 2.5 cm of the goal and the robot static (ManiSkill's rule).
    """

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        "cube": {"id": ((-0.05, -0.10), (0.05, 0.0))},
        "goal_site": {"id": ((-0.05, 0.0), (0.05, 0.10))},
    }
    goal_height = (0.08, 0.20)
    shift_is_kinematic = True

    def __init__(self, *args: Any, condition: str = "id", **kwargs: Any) -> None:
        self._init_condition(condition)
        super().__init__(*args, robot_uids="panda", **kwargs)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict[str, Any]) -> None:
        n = len(env_idx)
        self.table_scene.initialize(env_idx)
        self._sample_objects(["cube"], [self.cube_half_size], n)
        goal = torch.cat([_sample_xy(self.region("goal_site"), n), _uniform(*self.goal_height, n)[:, None]], dim=1)
        self.goal_site.set_pose(Pose.create_from_pq(goal))

    def _stage_begins(self) -> bool:
        return bool(self.agent.is_grasping(self.cube)[0])


_PC_INSTR = "pick up the red cube and move it to the green goal"


@suite_variant(
    TaskSpec(
        "PickCube-Goal",
        "pick_cube",
        "TD-PickCube-Goal-v1",
        _PC_INSTR,
        "static",
        "goal region shifted 20 cm (y +0.20 m)",
        ("transport",),
        80,
    )
)
class PickCubeGoalEnv(SuitePickCubeEnv):
    """PickCube, OOD: the goal region shifted (affects transport)."""

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        "cube": {"id": ((-0.05, -0.10), (0.05, 0.0))},
        "goal_site": {"id": ((-0.05, 0.0), (0.05, 0.10)), "ood": ((-0.05, 0.20), (0.05, 0.30))},
    }


@suite_variant(
    TaskSpec(
        "PickCube-Yaw",
        "pick_cube",
        "TD-PickCube-Yaw-v1",
        _PC_INSTR,
        "static",
        "cube yaw in [30, 60] deg instead of [-15, 15] deg (pose)",
        ("reach", "descend", "grasp"),
        80,
    )
)
class PickCubeYawEnv(SuitePickCubeEnv):
    """PickCube, OOD: the cube's yaw outside the ID range (affects grasp)."""

    yaw_range: ClassVar[dict[str, tuple[float, float]]] = {"id": ID_YAW, "ood": OOD_YAW}


@suite_variant(
    TaskSpec(
        "PickCube-Goal-Late",
        "pick_cube",
        "TD-PickCube-Goal-Late-v1",
        _PC_INSTR,
        "stage_triggered",
        "goal moves 30 cm (y +0.30 m) the moment the cube is first grasped",
        ("transport",),
        80,
    )
)
class PickCubeGoalLateEnv(SuitePickCubeEnv):
    """PickCube, OOD: the goal moves when the cube is first grasped (affects transport)."""

    shift_object = "goal_site"
    shift_offset = (0.0, 0.30, 0.0)


# ----------------------------------------------------------------------------------------------------------
# StackPyramid: red A next to green B, then blue C on top of both.
# ----------------------------------------------------------------------------------------------------------
#: Where stage 2 puts A: this offset (metres) from B's centre, towards the robot, 1.2 cm of clearance (the oracle turns
#: A to B's yaw first; ManiSkill's "next to" allows up to 6.2 cm). Along x, not y: with the gripper
#: at yaw 0 its fingers sit on A's +-y faces and would hit B if A were set beside B along y.
PYRAMID_SLOT_OFFSET = (-0.052, 0.0)


class SuiteStackPyramidEnv(SuiteEnvMixin, StackPyramidEnv):
    """StackPyramid with disjoint ID/OOD regions.

    **Task Description:** place the red cube A next to the green cube B (stages 1-2), then stack the blue cube C
    on top of both (stage 3).

    **Randomizations:** each cube's xy in its box, yaw in ``yaw_range``.

    **Success Conditions:** ManiSkill's: A next to B, C on top of A and B, C static, no cube grasped.
    """

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        "cubeA": {"id": ((-0.04, -0.25), (0.04, -0.17))},
        "cubeB": {"id": ((-0.04, -0.07), (0.04, 0.01))},
        "cubeC": {"id": ((-0.04, 0.17), (0.04, 0.25))},
    }

    def __init__(self, *args: Any, condition: str = "id", **kwargs: Any) -> None:
        self._init_condition(condition)
        super().__init__(*args, robot_uids="panda", **kwargs)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict[str, Any]) -> None:
        self.table_scene.initialize(env_idx)
        self._sample_objects(["cubeA", "cubeB", "cubeC"], [0.02, 0.02, 0.02], len(env_idx))

    def pair_stacked(self) -> bool:
        """Stage 2 complete: A released next to B (in B's slot, on the table)."""
        a, b = self.cubeA.pose.p[0], self.cubeB.pose.p[0]
        slot = b[:2] + torch.tensor(PYRAMID_SLOT_OFFSET)
        near = bool(torch.linalg.norm(a[:2] - slot) <= 0.015) and abs(float(a[2]) - 0.02) <= 0.01
        return near and not bool(self.agent.is_grasping(self.cubeA)[0])

    def _stage_begins(self) -> bool:
        return self.pair_stacked()


_SP_INSTR = "put the red cube next to the green cube and stack the blue cube on top of both"


@suite_variant(
    TaskSpec(
        "StackPyramid-Red",
        "stack_pyramid",
        "TD-StackPyramid-Red-v1",
        _SP_INSTR,
        "static",
        "red cube spawns 17 cm nearer the robot (x -0.17 m)",
        ("reach_a", "grasp_a"),
        200,
    )
)
class StackPyramidRedEnv(SuiteStackPyramidEnv):
    """StackPyramid, OOD: red cube region shifted (stage 1)."""

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        **SuiteStackPyramidEnv.regions,
        "cubeA": {"id": ((-0.04, -0.25), (0.04, -0.17)), "ood": ((-0.21, -0.25), (-0.13, -0.17))},
    }


@suite_variant(
    TaskSpec(
        "StackPyramid-Green",
        "stack_pyramid",
        "TD-StackPyramid-Green-v1",
        _SP_INSTR,
        "static",
        "green cube spawns 12 cm towards the blue one (y +0.12 m)",
        ("place_a",),
        200,
    )
)
class StackPyramidGreenEnv(SuiteStackPyramidEnv):
    """StackPyramid, OOD: green cube region shifted (stage 2)."""

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        **SuiteStackPyramidEnv.regions,
        "cubeB": {"id": ((-0.04, -0.07), (0.04, 0.01)), "ood": ((-0.04, 0.05), (0.04, 0.13))},
    }


@suite_variant(
    TaskSpec(
        "StackPyramid-Blue",
        "stack_pyramid",
        "TD-StackPyramid-Blue-v1",
        _SP_INSTR,
        "static",
        "blue cube spawns 17 cm nearer the robot (x -0.17 m)",
        ("reach_c", "grasp_c", "place_c"),
        200,
    )
)
class StackPyramidBlueEnv(SuiteStackPyramidEnv):
    """StackPyramid, OOD: blue cube region shifted (stage 3)."""

    regions: ClassVar[dict[str, dict[str, Box]]] = {
        **SuiteStackPyramidEnv.regions,
        "cubeC": {"id": ((-0.04, 0.17), (0.04, 0.25)), "ood": ((-0.21, 0.17), (-0.13, 0.25))},
    }


@suite_variant(
    TaskSpec(
        "StackPyramid-Blue-Late",
        "stack_pyramid",
        "TD-StackPyramid-Blue-Late-v1",
        _SP_INSTR,
        "stage_triggered",
        "blue cube moves 15 cm (x -0.15 m) when the red-green pair completes",
        ("reach_c", "grasp_c", "place_c"),
        200,
    )
)
class StackPyramidBlueLateEnv(SuiteStackPyramidEnv):
    """StackPyramid, OOD: the last cube moves when the second stage completes (stage 3)."""

    shift_object = "cubeC"
    shift_offset = (-0.15, 0.0, 0.0)
