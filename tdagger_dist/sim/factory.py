"""Env factory, a numpy-facing task env, snapshot/restore, and the oracle episode runner."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tdagger_dist.sim.registry import TaskSpec, check_condition, get_task

#: ManiSkill settings every suite env uses (docs/design.md §5): CPU physics, state observations, no renderer.
SIM_KWARGS = {
    "obs_mode": "state",
    "control_mode": "pd_ee_delta_pose",
    "sim_backend": "cpu",
    "render_backend": "none",
    "reward_mode": "sparse",  # nothing reads the reward; the dense one costs ~7 % of a step
}


#: Observation modes: ``state`` (ManiSkill's flat state, privileged object poses included) or ``rgb`` (the
#: proprioceptive part of it, the robot's joints and TCP pose and what the task says of itself, plus one fixed
#: camera, rendered on demand by :meth:`TaskEnv.image`).
OBS_MODES = ("state", "rgb")
#: The camera every family defines (ManiSkill's ``base_camera``), placed closer than ManiSkill's default (eye
#: (0.3, 0, 0.6), field of view pi/2), where a 4 cm cube is 2-3 pixels at 64x64: here it is about 6, and the arm,
#: both StackCube cubes and StackPyramid's third cube stay in the frame (looked at for seed 1 of five variants).
CAMERA = "base_camera"
CAMERA_EYE, CAMERA_TARGET, CAMERA_FOV = (0.25, 0.0, 0.45), (-0.05, 0.0, 0.0), 1.0


#: What to do when SAPIEN finds no Vulkan device (it needs one even with rendering off).
VULKAN_HINT = (
    "ManiSkill's SAPIEN needs a Vulkan device even with rendering off, and none is usable here. Install a Vulkan "
    "driver: on Debian 12 `apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1` (Mesa >= 25; "
    "`scripts/setup.sh` does this), elsewhere your distribution's Mesa >= 25 or a GPU driver"
)


class NoRenderDevice(RuntimeError):
    """SAPIEN found no Vulkan device; the message says how to install one."""


def check_render_device() -> None:
    """Raise :class:`NoRenderDevice` unless SAPIEN can create its render objects (0.5 s; needed before any env)."""
    import sapien

    try:
        sapien.render.RenderMaterial()
    except RuntimeError as err:
        icd = os.environ.get("VK_ICD_FILENAMES")
        where = f" (VK_ICD_FILENAMES={icd!r})" if icd else ""
        raise NoRenderDevice(f"{err}{where}. {VULKAN_HINT}") from None


def _quiet_imports() -> None:
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import torch

    torch.set_num_threads(1)  # single-env CPU sim: more threads only add overhead
    from mani_skill.utils.logging_utils import logger as ms_logger

    ms_logger.setLevel(logging.ERROR)  # its "no initial pose set for articulation builder" warning is harmless


@dataclass
class Snapshot:
    """A restorable copy of the env's full state (simulator, controller, task trigger and ``elapsed_steps``)."""

    state: dict[str, Any]


class TaskEnv:
    """One suite variant in one condition: numpy observations (obs_dim,) float32 and actions (7,) float32.

    ``step`` returns ``(obs, success)``; the episode ends at success or at ``spec.max_episode_steps``.

    Determinism: a reset with the same seed gives the identical initial state, and an episode is bit-identical
    for the same seed, actions *and* episode history (a fresh env, or the same sequence of episodes). PhysX keeps
    contact-pair data across resets that no state dict holds, so after a different history the same seed diverged
    at the first grasp (measured: 1e-2 in observations). ``fresh_scene_each_reset=True`` rebuilds the scene on every
    reset (about 0.25 s here instead of 4 ms) and makes every episode history-independent. ``restore`` rebuilds the
    scene too by default, so branches restored from one snapshot are bit-identical whatever ran in between; they
    match the live branch that continued from the snapshot point only until its first new contact.
    """

    def __init__(
        self,
        task: str,
        condition: str,
        *,
        fresh_scene_each_reset: bool = False,
        obs_mode: str = "state",
        camera_size: int = 64,
        view_size: int = 0,
    ) -> None:
        _quiet_imports()
        import gymnasium as gym

        from tdagger_dist.sim.envs import env_class

        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode={obs_mode!r} must be one of {list(OBS_MODES)}")
        if isinstance(camera_size, bool) or not isinstance(camera_size, int) or not 8 <= camera_size <= 512:
            raise ValueError(f"camera_size={camera_size!r} must be an integer in [8, 512] (pixels, square)")
        self.spec: TaskSpec = get_task(task)
        self.condition = check_condition(condition)
        if (
            isinstance(view_size, bool)
            or not isinstance(view_size, int)
            or not (view_size == 0 or 8 <= view_size <= 512)
        ):
            raise ValueError(f"view_size={view_size!r} must be 0 (no view) or an integer in [8, 512] (pixels, square)")
        self.obs_mode, self.camera_size, self.view_size = obs_mode, camera_size, view_size
        env_class(self.spec)  # registers the variant with ManiSkill on first use
        kwargs: dict[str, Any] = dict(SIM_KWARGS)
        if obs_mode == "rgb":
            from mani_skill.utils import sapien_utils

            pose = sapien_utils.look_at(eye=list(CAMERA_EYE), target=list(CAMERA_TARGET))
            camera = {"width": camera_size, "height": camera_size, "pose": pose, "fov": CAMERA_FOV}
            kwargs.update(obs_mode="rgb", render_backend="cpu", sensor_configs=camera)
        if view_size:  # a person's view (ManiSkill's render camera), rendered only when :meth:`view` asks
            view = {"width": view_size, "height": view_size}
            kwargs.update(render_backend="cpu", render_mode="rgb_array", human_render_camera_configs=view)
        try:
            self._env = gym.make(self.spec.env_id, condition=condition, **kwargs)
        except RuntimeError as err:
            if "rendering device" in str(err):
                check_render_device()  # raises NoRenderDevice with the install hint
            raise
        self.raw = self._env.unwrapped
        if obs_mode == "rgb":
            self.raw.render_wanted = False  # frames only where :meth:`image` asks for one
            self.obs_dim = int(self.observation().shape[0])
        else:
            self.obs_dim = int(self._env.observation_space.shape[-1])
        self.act_dim = int(self._env.action_space.shape[-1])
        self.steps = 0
        self.seed = 0
        # an object size drawn per episode is fixed when the scene is built, so such an env rebuilds at every reset
        self.fresh_scene_each_reset = fresh_scene_each_reset or (condition == "ood" and self.spec.rebuild_each_reset)

    def reset(self, seed: int) -> np.ndarray:
        """Reset with an integer seed (deterministic); returns the first observation."""
        options = {"reconfigure": True} if self.fresh_scene_each_reset else None
        obs, _ = self._env.reset(seed=int(seed), options=options)  # the observation of the new state: no 2nd query
        self.steps, self.seed = 0, int(seed)
        return self._obs(obs)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Apply one action (7,) in [-1, 1]; returns (observation, success)."""
        a = np.asarray(action, dtype=np.float32).reshape(self.act_dim)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        obs, _, _, _, info = self._env.step(a)
        self.steps += 1
        return self._obs(obs), bool(info["success"][0])

    @property
    def horizon(self) -> int:
        """The task's episode limit in env steps."""
        return self.spec.max_episode_steps

    def observation(self) -> np.ndarray:
        """The current observation without stepping."""
        return self._obs(self.raw.get_obs())

    def success(self) -> bool:
        """Whether the task is solved in the current state."""
        return bool(self.raw.evaluate()["success"][0])

    def tcp_position(self) -> np.ndarray:
        """TCP position (3,) in the world frame, metres."""
        return self.raw.agent.tcp.pose.p.detach().numpy().reshape(3).astype(np.float64)

    def flat_state(self) -> np.ndarray:
        """The full state as a flat float32 vector (stored per step for replay and TASR alignment)."""
        return self.raw.get_state().detach().numpy().reshape(-1).astype(np.float32)

    def snapshot(self) -> Snapshot:
        """Copy of the full state, ``elapsed_steps`` and the stage trigger included."""
        import torch

        def clone(x: Any) -> Any:
            return {k: clone(v) for k, v in x.items()} if isinstance(x, dict) else torch.clone(x)

        return Snapshot(state={"sim": clone(self.raw.get_state_dict()), "steps": self.steps, "seed": self.seed})

    def restore(self, snap: Snapshot, *, exact: bool = True) -> None:
        """Return to a :meth:`snapshot`.

        ``exact`` (default) first rebuilds the scene (about 0.25 s), so every restore followed by the same actions
        gives the bit-identical trajectory whatever ran before; ``exact=False`` only sets the state (about 0.1 ms)
        and is identical only until the first new contact when the history differs (see the class docstring).
        """
        if exact:  # the episode's seed: a scene built with drawn sizes is rebuilt with the same sizes
            self._env.reset(seed=int(snap.state.get("seed", 0)), options={"reconfigure": True})
        self.raw.set_state_dict(snap.state["sim"])
        self.steps = int(snap.state["steps"])

    def progress(self) -> frozenset[str]:
        """The family stages (``Family.stages``) reached so far in this episode, e.g. ``{"grasp"}``."""
        return self.raw.progress()

    def image(self) -> np.ndarray:
        """The fixed camera's frame of the current state, (camera_size, camera_size, 3) uint8 (``obs_mode="rgb"``).

        Renders now (about 50 ms here); stepping never renders.
        """
        if self.obs_mode != "rgb":
            raise ValueError(f"image() needs obs_mode='rgb'; this env has obs_mode={self.obs_mode!r}")
        self.raw.render_wanted = True
        try:
            data = self.raw._get_obs_sensor_data()
        finally:
            self.raw.render_wanted = False
        return data[CAMERA]["rgb"].detach().numpy().reshape(self.camera_size, self.camera_size, 3).astype(np.uint8)

    def view(self) -> np.ndarray:
        """What a person sees of the current state: (view_size, view_size, 3) uint8 from ManiSkill's render camera.

        Renders now (about 60 ms at 160 px here, the first call some seconds more: the renderer warms up); the
        policy never sees it. Needs ``view_size > 0``.
        """
        if not self.view_size:
            raise ValueError("view() needs an env made with view_size > 0 (a person's view)")
        frame = self._env.render()
        return np.asarray(frame.detach().numpy() if hasattr(frame, "detach") else frame, dtype=np.uint8).reshape(
            self.view_size, self.view_size, 3
        )

    def close(self) -> None:
        """Release the simulator."""
        self._env.close()

    def _obs(self, obs: Any) -> np.ndarray:
        """The observation vector: ManiSkill's flat state, or in ``rgb`` mode the proprioceptive part of its dict."""
        if self.obs_mode == "rgb":
            from mani_skill.utils.common import flatten_state_dict

            obs = flatten_state_dict({"agent": obs["agent"], "extra": obs["extra"]}, use_torch=True)
        return obs.detach().numpy().reshape(-1).astype(np.float32)


def env_dims(env: TaskEnv) -> dict[str, Any]:
    """``obs_dim``, ``act_dim`` and ``state_dim`` (flat simulator state) of an env (resets it with seed 0).

    A camera env (``obs_mode="rgb"``) adds ``image_size`` (H, W): the store's frames.
    """
    env.reset(0)
    dims: dict[str, Any] = {"obs_dim": env.obs_dim, "act_dim": env.act_dim, "state_dim": int(env.flat_state().shape[0])}
    if env.obs_mode == "rgb":
        dims["image_size"] = (env.camera_size, env.camera_size)
    return dims


def object_position_columns(task: str) -> list[int]:
    """The flat-state columns (``TaskEnv.flat_state``) of the x, y, z of the task's camera-visible objects.

    The family's objects but the goal marker, which the camera does not show, in the family's order; read off an
    env's state layout (actors first, 13 numbers each: position, quaternion, velocities). Training-time targets of a
    camera policy's auxiliary loss (``learner.TrainConfig.aux_weight``), never a policy input.
    """
    from tdagger_dist.sim.variants import FAMILIES

    env = make_env(task, "id")
    try:
        env.reset(0)
        offsets, at = {}, 0
        for name, value in env.raw.get_state_dict()["actors"].items():
            offsets[name] = at
            at += int(value.reshape(-1).shape[0])
        family = FAMILIES[env.spec.family]
    finally:
        env.close()
    names = [n for n in family.objects if n != "goal_site"]
    return [offsets[n] + k for n in names for k in range(3)]


def camera_kwargs(camera_size: int) -> dict[str, Any]:
    """:func:`make_env` keyword arguments of a camera size: ``rgb`` at that size, or the state env for 0."""
    if isinstance(camera_size, bool) or not isinstance(camera_size, int) or camera_size < 0:
        raise ValueError(f"camera_size={camera_size!r} must be an integer >= 0 (0: state observations)")
    return {"obs_mode": "rgb", "camera_size": camera_size} if camera_size else {}


def task_dims(task: str, condition: str = "id", **options: Any) -> dict[str, int]:
    """:func:`env_dims` of a task on a throwaway env: the store's and policy's shapes.

    ``options`` are :func:`make_env`'s, e.g. :func:`camera_kwargs` for a camera policy's env.
    """
    env = make_env(task, condition, **options)
    try:
        return env_dims(env)
    finally:
        env.close()


def run_seed_block(
    task: str,
    condition: str,
    episodes: int,
    seed: int,
    run: Callable[[TaskEnv, int], Any],
    on_episode: Any = None,
    *,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[int, list[int], float]:
    """``run(env, seed)`` on seeds ``seed .. seed + episodes - 1`` of one env; (successes, lengths, seconds).

    ``run`` returns anything with ``success`` and ``length``; ``on_episode`` sees each result.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    env = make_env(task, condition, **(env_kwargs or {}))
    start = time.perf_counter()
    successes, lengths = 0, []
    try:
        for i in range(episodes):
            result = run(env, seed + i)
            successes += bool(result.success)
            lengths.append(int(result.length))
            if on_episode is not None:
                on_episode(result)
    finally:
        env.close()
    return successes, lengths, time.perf_counter() - start


def make_env(task: str, condition: str, **options: Any) -> TaskEnv:
    """Build the env of a registered task in a condition (``id`` or ``ood``); ``options`` are :class:`TaskEnv`'s."""
    return TaskEnv(task, condition, **options)


@dataclass
class OracleEpisode:
    """An oracle-run episode: time-first arrays (T, ...) and the outcome."""

    obs: np.ndarray  # (T, obs_dim) float32, observation before each action
    action: np.ndarray  # (T, 7) float32
    phase: list[str] = field(default_factory=list)  # (T,) oracle phase names
    success: bool = False
    shift_step: int = -1  # stage-triggered change step (-1: none)
    env_state: np.ndarray | None = None  # (T, state_dim) float32 flat state before each action, if recorded
    phase_id: np.ndarray | None = None  # (T,) int8 index of each phase in the oracle's ``phases``
    image: np.ndarray | None = None  # (T, H, W, 3) uint8 camera frames where ``image_mask``, if rendered
    image_mask: np.ndarray | None = None  # (T,) bool

    @property
    def length(self) -> int:
        """Number of actions taken."""
        return int(self.action.shape[0])


def run_oracle_episode(
    env: TaskEnv,
    seed: int,
    *,
    random_prefix: int = 0,
    rng_seed: int | None = None,
    record_state: bool = False,
    image_stride: int = 0,
    action_noise: float = 0.0,
) -> OracleEpisode:
    """Reset with ``seed``, optionally take ``random_prefix`` uniform random actions, then let a fresh oracle finish.

    The random prefix is not part of the returned arrays; the oracle stops at success or the episode limit.
    ``action_noise`` σ > 0 executes each oracle action plus N(0, σ²) on its arm dimensions (clipped to [-1, 1]; the
    gripper as commanded) while the clean action is recorded: the oracle, closed-loop, corrects the drift, so the
    demos show recoveries from states a noiseless oracle never visits (DART, Laskey et al. 2017).
    ``record_state`` also records the flat simulator state before each action (for the store); ``image_stride``
    > 0 renders the camera (``obs_mode="rgb"``) before every ``image_stride``-th action (the policy's query
    steps), the frames a camera policy trains on.
    """
    if image_stride and env.obs_mode != "rgb":
        raise ValueError(f"image_stride={image_stride} needs a camera env (obs_mode='rgb'), not {env.obs_mode!r}")
    if not action_noise >= 0.0:
        raise ValueError(f"action_noise={action_noise!r} must be >= 0 (the sd of the executed actions' noise)")
    from tdagger_dist.sim.oracle import make_oracle

    obs = env.reset(seed)
    rng = np.random.default_rng(seed if rng_seed is None else rng_seed)
    success = False
    for _ in range(random_prefix):
        obs, success = env.step(rng.uniform(-1, 1, size=env.act_dim).astype(np.float32))
    oracle = make_oracle(env.spec.family, env.raw)
    observations, actions, phases, states, frames = [], [], [], [], {}
    while not success and env.steps < env.horizon:
        if record_state:
            states.append(env.flat_state())
        if image_stride and len(actions) % image_stride == 0:
            frames[len(actions)] = env.image()
        action = oracle.act()
        observations.append(obs)
        actions.append(action)
        phases.append(oracle.phase)
        if action_noise:
            executed = np.asarray(action, dtype=np.float32).copy()
            executed[:-1] = np.clip(executed[:-1] + rng.normal(0.0, action_noise, executed.shape[0] - 1), -1, 1)
            obs, success = env.step(executed)
        else:
            obs, success = env.step(action)
    return OracleEpisode(
        obs=np.asarray(observations, dtype=np.float32).reshape(-1, env.obs_dim),
        action=np.asarray(actions, dtype=np.float32).reshape(-1, env.act_dim),
        phase=phases,
        success=success,
        shift_step=int(getattr(env.raw, "shift_step", -1)),
        env_state=np.asarray(states, dtype=np.float32) if record_state else None,
        phase_id=np.array([oracle.phases.index(p) for p in phases], dtype=np.int8),
        **(frame_arrays(frames, len(actions), env.camera_size) if image_stride else {}),
    )


def frame_arrays(frames: dict[int, np.ndarray], length: int, size: int) -> dict[str, np.ndarray]:
    """The :class:`~tdagger_dist.core.episode.Episode` camera arrays of rendered ``frames`` {row: frame}.

    ``image`` (T, size, size, 3) uint8 holds each frame at its row and zeros elsewhere; ``image_mask`` (T,) says
    which rows hold one.
    """
    image = np.zeros((length, size, size, 3), dtype=np.uint8)
    mask = np.zeros(length, dtype=bool)
    for row, frame in frames.items():
        if row < length:
            image[row], mask[row] = frame, True
    return {"image": image, "image_mask": mask}


@dataclass(frozen=True)
class OracleSummary:
    """Oracle success over a block of seeds in one task and condition."""

    task: str
    condition: str
    episodes: int
    successes: int
    lengths: tuple[int, ...]
    random_prefix: int
    seconds: float

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes."""
        return self.successes / self.episodes

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        lengths = np.asarray(self.lengths)
        return {
            "task": self.task,
            "condition": self.condition,
            "episodes": self.episodes,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "random_prefix": self.random_prefix,
            "length_mean": float(lengths.mean()),
            "length_max": int(lengths.max()),
            "seconds": self.seconds,
        }


def evaluate_oracle(
    task: str,
    condition: str,
    episodes: int,
    *,
    seed: int = 0,
    random_prefix: int = 0,
    on_episode: Any = None,
) -> OracleSummary:
    """Run the oracle for ``episodes`` seeds ``seed, seed+1, ...``; ``on_episode(ep)`` is called after each one."""
    if random_prefix < 0:
        raise ValueError(f"random_prefix={random_prefix} must be >= 0")
    successes, lengths, seconds = run_seed_block(
        task,
        condition,
        episodes,
        seed,
        lambda env, s: run_oracle_episode(env, s, random_prefix=random_prefix),
        on_episode,
    )
    return OracleSummary(task, condition, episodes, successes, tuple(lengths), random_prefix, seconds)
