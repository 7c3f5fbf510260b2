"""ManiSkill3 family envs of the ID->OOD suite (state observations, CPU simulation), driven by a :class:`VariantSpec`.

Each family subclasses the ManiSkill task it builds on and replaces its initial-state sampler: every object is drawn
from the variant's distribution for the env's ``condition`` (``VariantSpec.distribution``: the family's ID default,
with the OOD overrides in the OOD condition). A stage-triggered variant, in the OOD condition only, moves an object
by an offset drawn at reset, a drawn number of steps after a family stage first begins. The env also latches which
family stages were reached (:meth:`SuiteEnvMixin.progress`). The trigger state (offset, delay, stage and shift steps,
fired flag), the reached stages and ``elapsed_steps`` are part of :meth:`get_state_dict`, so a snapshot restores a
branch exactly. One env class per variant is made on first use (:func:`env_class`) and registered with ManiSkill.

Frames and units: world frame, metres, radians (ranges in the spec are in degrees); the robot base sits at
x = -0.615 m (ManiSkill's placement); the table top is z = 0.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import sapien
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv
from mani_skill.envs.tasks.tabletop.stack_pyramid import StackPyramidEnv
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from tdagger_dist.sim.registry import check_condition
from tdagger_dist.sim.variants import FAMILIES, Box, Range, VariantSpec

DEG = math.pi / 180.0
AXES = ("x", "y", "z")


def _uniform(low: float, high: float, n: int) -> torch.Tensor:
    return low + torch.rand(n) * (high - low)


def _sample_xy(box: Box, n: int) -> torch.Tensor:
    (x0, y0), (x1, y1) = box
    return torch.stack([_uniform(x0, x1, n), _uniform(y0, y1, n)], dim=1)


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Quaternions (w, x, y, z) of rotations by ``yaw`` (N,) about world z -> (N, 4)."""
    zeros = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zeros, zeros, torch.sin(yaw / 2)], dim=1)


class SuiteEnvMixin:
    """Condition handling, object sampling, stage latches and the stage trigger shared by every family env.

    A family sets ``family`` and implements :meth:`_stage_reached` for each of its stages and :meth:`_object_z`.
    The per-variant subclass made by :func:`env_class` sets ``task_spec``.
    """

    task_spec: ClassVar[VariantSpec]
    family: ClassVar[str]

    def _load_agent(self, options: dict[str, Any], *args: Any, **kwargs: Any) -> None:
        """Build the robot, then memoise its ``is_grasping`` per simulator state (see :meth:`_memoise_grasping`)."""
        super()._load_agent(options, *args, **kwargs)  # type: ignore[misc]
        self._memoise_grasping()

    def _memoise_grasping(self) -> None:
        """``agent.is_grasping(obj)`` computed once per simulator state instead of at every call.

        ManiSkill's ``evaluate`` (every step), the stage latches and the oracle each ask it of the same state; it
        reads the last physics step's contact forces and finger poses, so between two state changes its value
        cannot change. The memo is cleared wherever the state changes: a step, a reset, a restored state, the
        stage-triggered move.
        """
        compute = self.agent.is_grasping  # type: ignore[attr-defined]
        memo: dict[tuple[int, float, float], Any] = {}

        def is_grasping(object: Any, min_force: float = 0.5, max_angle: float = 85) -> Any:  # noqa: A002
            if self._after_reset:  # contacts are still those of the step before the reset: nothing is held
                return torch.zeros(self.num_envs, dtype=torch.bool)  # type: ignore[attr-defined]
            key = (id(object), min_force, max_angle)
            value = memo.get(key)
            if value is None:
                value = memo[key] = compute(object, min_force, max_angle)
            return value

        self.agent.is_grasping = is_grasping  # type: ignore[attr-defined]
        self._grasp_memo = memo

    #: In ``obs_mode="rgb"``: whether the next observation renders the camera. Rendering costs about 50 ms a frame
    #: here (``benchmarks/bench_render.py``), so :class:`~tdagger_dist.sim.factory.TaskEnv` asks for a frame only
    #: where one is used (:meth:`~tdagger_dist.sim.factory.TaskEnv.image`); other observations repeat the last one.
    render_wanted: bool = True
    _last_sensor_data: dict[str, Any] | None = None

    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict[str, Any]:
        """The camera's data: rendered when :attr:`render_wanted` (or never yet), else the last frame again."""
        if self.render_wanted or self._last_sensor_data is None:
            self._last_sensor_data = super()._get_obs_sensor_data(apply_texture_transforms)  # type: ignore[misc]
        return self._last_sensor_data

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        """ManiSkill's reset, with nothing held until the first step; the grasp memo starts empty.

        A reset places the robot and the objects without a physics step, so the contact forces ``is_grasping``
        reads are those of the previous episode's last step: after an episode that ended holding an object, the
        new episode's first observation said "grasped" (PickCube's ``is_grasped`` entry was 1 where a fresh env
        gives 0). Every initial state of the suite has the gripper away from the objects, so until the first
        step nothing is grasped.
        """
        self._after_reset = True
        out = super().reset(*args, **kwargs)  # type: ignore[misc]
        self._state_changed()
        return out

    def _state_changed(self) -> None:
        memo = getattr(self, "_grasp_memo", None)
        if memo is not None:
            memo.clear()

    def _init_condition(self, condition: str) -> None:
        self._after_reset = True  # nothing is held before the first step
        self.condition = check_condition(condition)
        self._stages = FAMILIES[self.family].stages
        trigger = self.task_spec.trigger
        self.shift_object = trigger.object if trigger is not None and self.condition == "ood" else None
        self._reached = torch.zeros(len(self._stages), dtype=torch.bool)
        self._shift_fired = torch.zeros(1, dtype=torch.bool)
        self._shift_step = torch.full((1,), -1, dtype=torch.int32)
        self._stage_step = torch.full((1,), -1, dtype=torch.int32)
        self._shift_offset = torch.zeros(3)
        self._shift_delay = torch.zeros(1, dtype=torch.int32)

    @property
    def stage_triggered(self) -> bool:
        """Whether this env moves an object mid-episode (a stage-triggered variant in the OOD condition)."""
        return self.shift_object is not None

    @property
    def shift_fired(self) -> bool:
        """Whether the stage-triggered change has happened in this episode."""
        return bool(self._shift_fired[0])

    @property
    def shift_step(self) -> int:
        """Step index (elapsed steps) at which the change happened, -1 if it has not."""
        return int(self._shift_step[0])

    @property
    def stage_step(self) -> int:
        """Step at which a stage-triggered variant's trigger stage was first reached (either condition), -1 if not."""
        return int(self._stage_step[0])

    @property
    def shift_offset(self) -> tuple[float, float, float]:
        """The episode's drawn offset (metres, world frame) of the stage-triggered change."""
        return tuple(float(v) for v in self._shift_offset)  # type: ignore[return-value]

    @property
    def shift_delay(self) -> int:
        """The episode's drawn delay (steps after the stage begins) of the stage-triggered change."""
        return int(self._shift_delay[0])

    def region(self, obj: str) -> Box:
        """Initial xy box of object ``obj`` under this env's condition."""
        return self.task_spec.distribution(self.condition, obj).region

    def progress(self) -> frozenset[str]:
        """The family stages reached so far in this episode (latched; see ``Family.stages``)."""
        return frozenset(s for s, hit in zip(self._stages, self._reached.tolist(), strict=True) if hit)

    def _sample_objects(self, n: int) -> None:
        """Place every object of the family from its distribution; draw the episode's trigger; clear the latches."""
        for name in FAMILIES[self.family].objects:
            d = self.task_spec.distribution(self.condition, name)
            xy = _sample_xy(d.region, n)
            z = _uniform(*d.height, n) if d.height is not None else torch.full((n,), self._object_z(name))
            yaw = _uniform(d.yaw_deg[0] * DEG, d.yaw_deg[1] * DEG, n) if d.yaw_deg else torch.zeros(n)
            pose = Pose.create_from_pq(p=torch.cat([xy, z[:, None]], dim=1), q=_yaw_quat(yaw))
            getattr(self, name).set_pose(pose)
        self._state_changed()  # a reset places the objects
        self._reached[:] = False
        self._shift_fired[:] = False
        self._shift_step[:] = -1
        self._stage_step[:] = -1
        trigger = self.task_spec.trigger
        if self.stage_triggered and trigger is not None:
            ranges: dict[str, Range] = {a: trigger.offset.get(a, (0.0, 0.0)) for a in AXES}  # type: ignore[call-overload]
            self._shift_offset[:] = torch.tensor([float(_uniform(*ranges[a], 1)) for a in AXES])
            lo, hi = trigger.delay
            self._shift_delay[:] = int(torch.randint(lo, hi + 1, (1,)))

    def _object_z(self, name: str) -> float:
        return 0.02

    def _stage_reached(self, stage: str, info: dict[str, Any]) -> bool:
        """Whether ``stage`` holds now; ``info`` is this step's evaluation (reuse it rather than evaluate again)."""
        raise NotImplementedError

    def step(self, action: Any) -> Any:
        """Step the task, latch the stages reached and, in a stage-triggered OOD episode, apply the change when due."""
        self._state_changed()
        self._after_reset = False  # this step's physics gives fresh contacts
        obs, reward, terminated, truncated, info = super().step(action)  # type: ignore[misc]
        for i, stage in enumerate(self._stages):
            if not self._reached[i] and self._stage_reached(stage, info):
                self._reached[i] = True
        self._latch_trigger_stage()
        if self.stage_triggered and not self.shift_fired and self._trigger_due():
            actor = getattr(self, self.shift_object)  # type: ignore[arg-type]
            pose = actor.pose
            actor.set_pose(Pose.create_from_pq(p=pose.p + self._shift_offset[None], q=pose.q))
            if not self.shift_is_kinematic(self.shift_object):  # type: ignore[arg-type]
                actor.set_linear_velocity(torch.zeros(1, 3))
            self._shift_fired[:] = True
            self._shift_step[:] = int(self.elapsed_steps[0])
            self._state_changed()
            info = self.get_info()
            obs = self.get_obs(info)
            terminated = info["success"].clone()
        return obs, reward, terminated, truncated, info

    def _latch_trigger_stage(self) -> None:
        # The step the trigger's stage is first reached, in both conditions of a stage-triggered variant: in OOD the
        # change comes its delay later; in ID nothing moves, but a detection window can be anchored there too.
        trigger = self.task_spec.trigger
        if trigger is not None and self._stage_step[0] < 0 and self._reached[self._stages.index(trigger.stage)]:
            self._stage_step[:] = int(self.elapsed_steps[0])

    def _trigger_due(self) -> bool:
        return bool(self._stage_step[0] >= 0 and self.elapsed_steps[0] - self._stage_step[0] >= self._shift_delay[0])

    def shift_is_kinematic(self, name: str) -> bool:
        """Kinematic actors (PickCube's goal marker) have no velocity to zero."""
        return name == "goal_site"

    def get_state_dict(self) -> dict[str, Any]:
        """Simulator state plus task state (elapsed steps, stage latches, trigger) so branches restore exactly."""
        state = super().get_state_dict()  # type: ignore[misc]
        state["task"] = {
            "elapsed_steps": self.elapsed_steps.clone().reshape(1, 1).float(),
            "reached": self._reached.clone().reshape(1, -1).float(),
            "shift_fired": self._shift_fired.clone().reshape(1, 1).float(),
            "shift_step": self._shift_step.clone().reshape(1, 1).float(),
            "stage_step": self._stage_step.clone().reshape(1, 1).float(),
            "shift_offset": self._shift_offset.clone().reshape(1, 3),
            "shift_delay": self._shift_delay.clone().reshape(1, 1).float(),
        }
        return state

    def set_state_dict(self, state: dict[str, Any], env_idx: Any = None) -> None:
        """Restore :meth:`get_state_dict` output, including ``elapsed_steps`` (ManiSkill does not restore it)."""
        state = dict(state)
        task = state.pop("task", None)
        super().set_state_dict(state, env_idx)  # type: ignore[misc]
        self._state_changed()
        if task is not None:
            self._elapsed_steps[:] = task["elapsed_steps"].reshape(-1).to(self._elapsed_steps.dtype)
            self._reached[:] = task["reached"].reshape(-1) > 0.5
            self._shift_fired[:] = task["shift_fired"].reshape(-1) > 0.5
            self._shift_step[:] = task["shift_step"].reshape(-1).round().to(torch.int32)
            self._stage_step[:] = task["stage_step"].reshape(-1).round().to(torch.int32)
            self._shift_offset[:] = task["shift_offset"].reshape(3)
            self._shift_delay[:] = task["shift_delay"].reshape(-1).round().to(torch.int32)


# ----------------------------------------------------------------------------------------------------------
# StackCube: pick the red cube A and stack it on the green cube B.
# ----------------------------------------------------------------------------------------------------------
class SuiteStackCubeEnv(SuiteEnvMixin, StackCubeEnv):
    """StackCube with the variant's ID/OOD distributions.

    **Task Description:** pick up the red cube A and place it on the green cube B, then let go.

    **Randomizations:** A and B xy uniform in their condition's box, yaw in their yaw range; A's half size is drawn
    from its range when the scene is built (a drawn size makes :class:`~tdagger_dist.sim.factory.TaskEnv` rebuild
    the scene at every reset); B's half size is 2 cm.

    **Success Conditions:** A on B (xy within A's half diagonal + 5 mm, z offset = hA + hB within 5 mm), A static,
    A not grasped. Stages: ``grasp`` (A grasped), ``placed`` (A on B).
    """

    family = "stack_cube"
    half_size_b = 0.02

    def __init__(self, *args: Any, condition: str = "id", **kwargs: Any) -> None:
        self._init_condition(condition)
        self.half_a = 0.02
        super().__init__(*args, robot_uids="panda", **kwargs)

    def _load_scene(self, options: dict[str, Any]) -> None:
        lo, hi = self.task_spec.distribution(self.condition, "cubeA").half_size  # type: ignore[misc]
        self.half_a = float(_uniform(lo, hi, 1)) if hi > lo else float(lo)  # torch RNG: seeded by the reset
        self.cube_half_size = torch.tensor([0.02] * 3)  # read by the base reward only
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.cubeA = actors.build_cube(
            self.scene, half_size=self.half_a, color=[1, 0, 0, 1], name="cubeA", initial_pose=sapien.Pose(p=[0, 0, 0.1])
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
        self._sample_objects(len(env_idx))

    def _object_z(self, name: str) -> float:
        return self.half_a if name == "cubeA" else self.half_size_b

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
        if "state" in self.obs_mode:  # privileged, like the base task's poses: the camera shows the sizes
            obs["cube_half_sizes"] = torch.tensor([[self.half_a, self.half_size_b]])
        return obs

    def _stage_reached(self, stage: str, info: dict[str, Any]) -> bool:
        if stage == "grasp":
            return bool(info["is_cubeA_grasped"][0])
        return bool(info["is_cubeA_on_cubeB"][0])  # "placed"


# ----------------------------------------------------------------------------------------------------------
# PickCube: pick the red cube and bring it to a goal point in the air.
# ----------------------------------------------------------------------------------------------------------
class SuitePickCubeEnv(SuiteEnvMixin, PickCubeEnv):
    """PickCube with the variant's ID/OOD distributions.

    **Task Description:** grasp the red cube and move it to the goal point (the green sphere).

    **Randomizations:** cube xy in its box, yaw in its range; goal xy in its box, height in its range.

    **Success Conditions:** cube within 2.5 cm of the goal and the robot static (ManiSkill's rule). Stages:
    ``grasp`` (cube grasped), ``lifted`` (cube grasped and 3 cm above the table), ``at_goal`` (cube within the goal
    radius, robot moving or not).
    """

    family = "pick_cube"

    def __init__(self, *args: Any, condition: str = "id", **kwargs: Any) -> None:
        self._init_condition(condition)
        super().__init__(*args, robot_uids="panda", **kwargs)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict[str, Any]) -> None:
        self.table_scene.initialize(env_idx)
        self._sample_objects(len(env_idx))

    def _object_z(self, name: str) -> float:
        return float(self.cube_half_size)

    def _stage_reached(self, stage: str, info: dict[str, Any]) -> bool:
        if stage == "at_goal":
            return bool(torch.linalg.norm(self.goal_site.pose.p - self.cube.pose.p, axis=1)[0] <= self.goal_thresh)
        grasped = bool(self.agent.is_grasping(self.cube)[0])
        if stage == "grasp":
            return grasped
        return grasped and float(self.cube.pose.p[0, 2]) >= float(self.cube_half_size) + 0.03  # "lifted"


# ----------------------------------------------------------------------------------------------------------
# StackPyramid: red A next to green B, then blue C on top of both.
# ----------------------------------------------------------------------------------------------------------
#: Where stage 2 puts A: this offset (metres) from B's centre, towards the robot, 1.2 cm of clearance (the oracle turns
#: A to B's yaw first; ManiSkill's "next to" allows up to 6.2 cm). Along x, not y: with the gripper
#: at yaw 0 its fingers sit on A's +-y faces and would hit B if A were set beside B along y.
PYRAMID_SLOT_OFFSET = (-0.052, 0.0)


class SuiteStackPyramidEnv(SuiteEnvMixin, StackPyramidEnv):
    """StackPyramid with the variant's ID/OOD distributions.

    **Task Description:** place the red cube A next to the green cube B (stages 1-2), then stack the blue cube C
    on top of both (stage 3).

    **Randomizations:** each cube's xy in its box, yaw in its range.

    **Success Conditions:** ManiSkill's: A next to B, C on top of A and B, C static, no cube grasped. Stages:
    ``grasp_a`` (A grasped), ``pair`` (A released in B's slot), ``grasp_c`` (C grasped).
    """

    family = "stack_pyramid"

    def __init__(self, *args: Any, condition: str = "id", **kwargs: Any) -> None:
        self._init_condition(condition)
        super().__init__(*args, robot_uids="panda", **kwargs)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict[str, Any]) -> None:
        self.table_scene.initialize(env_idx)
        self._sample_objects(len(env_idx))

    def pair_stacked(self) -> bool:
        """Stage 2 complete: A released next to B (in B's slot, on the table)."""
        a, b = self.cubeA.pose.p[0], self.cubeB.pose.p[0]
        slot = b[:2] + torch.tensor(PYRAMID_SLOT_OFFSET)
        near = bool(torch.linalg.norm(a[:2] - slot) <= 0.015) and abs(float(a[2]) - 0.02) <= 0.01
        return near and not bool(self.agent.is_grasping(self.cubeA)[0])

    def _stage_reached(self, stage: str, info: dict[str, Any]) -> bool:
        if stage == "grasp_a":
            return bool(self.agent.is_grasping(self.cubeA)[0])
        if stage == "grasp_c":
            return bool(self.agent.is_grasping(self.cubeC)[0])
        return self.pair_stacked()  # "pair"


FAMILY_ENVS: dict[str, type] = {
    "stack_cube": SuiteStackCubeEnv,
    "pick_cube": SuitePickCubeEnv,
    "stack_pyramid": SuiteStackPyramidEnv,
}
_CLASSES: dict[str, type] = {}


def env_class(spec: VariantSpec) -> type:
    """The env class of ``spec`` (its family's, with ``task_spec`` set), registered with ManiSkill on first use."""
    cls = _CLASSES.get(spec.env_id)
    if cls is not None:
        if cls.task_spec != spec:  # type: ignore[attr-defined]
            raise ValueError(f"env {spec.env_id} is already registered with another definition of {spec.name!r}")
        return cls
    name = "".join(part.capitalize() for part in spec.name.replace("_", "-").split("-")) + "Env"
    cls = type(name, (FAMILY_ENVS[spec.family],), {"task_spec": spec, "__doc__": f"{spec.name}: {spec.change}"})
    register_env(spec.env_id, max_episode_steps=spec.horizon)(cls)
    _CLASSES[spec.env_id] = cls
    return cls
