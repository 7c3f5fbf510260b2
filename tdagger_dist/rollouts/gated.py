"""One robot-gated episode (TimelyDAgger, Algorithm 1, inner loop), without Ray.

The policy runs in blocks of Δ actions; before each block the *acquisition rule* sees the step, the observation, the
policy's chunk and bridge feature and the task's progress, and decides whether the expert takes over. After a
takeover the expert controls the rest of the episode (by default a fresh scripted oracle, at once; with an expert
pool, the one the pool grants, perhaps a person: ``experts.takeover``), while the frozen policy also predicts
actions at the expert's first Δ observations (never executed) for FTA's agreement signal. The acquisition rule
(``rollouts.acquisition``) is the only thing the baselines change.

Non-finite values fail safe (``GatedEpisode.nonfinite`` says which): a policy query whose bridge feature or chunk
is not finite hands over to the expert at once (the rule is not asked; the score is NaN, FTA gets no feedback); an
observation that is not finite, or an expert action that is not finite, ends the episode as failed there, and
the row holding it is not recorded. So nothing non-finite reaches the store or the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tdagger_dist.core import TimingFeedback, TimingFeedbackRule
from tdagger_dist.core.episode import Episode, EpisodeId, expert_segments
from tdagger_dist.experts.takeover import ScriptedTakeover, Takeover
from tdagger_dist.rollouts.acquisition import AcquisitionRule, Query
from tdagger_dist.rollouts.autonomous import ChunkPolicy, image_size_of, query
from tdagger_dist.sim.factory import TaskEnv, frame_arrays


@dataclass
class GatedEpisode:
    """Per-step arrays (T, ...) of one gated episode, the takeover and the FTA signals."""

    seed: int
    obs: np.ndarray  # (T, obs_dim) float32
    action: np.ndarray  # (T, A) executed actions
    expert: np.ndarray  # (T,) bool, True from the takeover on
    gate_score: np.ndarray  # (T,) float32, the rule's score at query steps, NaN elsewhere
    phase: np.ndarray  # (T,) int8 oracle phase id on expert steps, -1 on policy steps
    env_state: np.ndarray  # (T, state_dim) float32
    takeover_step: int | None
    success: bool
    # FTA inputs (metres, world frame) and the frozen policy's predictions at the first expert observations
    previous_robot_motion: np.ndarray | None = None  # (3,) TCP displacement over the last policy block
    initial_expert_motion: np.ndarray | None = None  # (3,) TCP displacement over the first expert block
    policy_actions: np.ndarray | None = None  # (k, A), k <= Δ
    expert_actions: np.ndarray | None = None  # (k, A)
    nonfinite: str | None = None  # "policy", "observation" or "expert": what was not finite (None: nothing)
    image: np.ndarray | None = None  # (T, H, W, 3) uint8: the frames a camera policy saw, zeros elsewhere
    image_mask: np.ndarray | None = None  # (T,) bool: rows with a frame
    experts: tuple[tuple[int, str, str], ...] = ()  # who drove the suffix (Episode.experts); () the scripted oracle
    gave_up: bool = False  # the rule fired but no expert came (experts.wait): no expert step, not a success
    wait_s: float = 0.0  # seconds the robot held still waiting for an expert

    @property
    def length(self) -> int:
        """Executed actions."""
        return int(self.action.shape[0])

    def timing_feedback(self, fta: TimingFeedbackRule, scale: np.ndarray | None = None) -> TimingFeedback:
        """FTA's ``(cue, c, u)``.

        Agreement is measured in normalised action units: by default ManiSkill's own normalised action space
        ([-1, 1] per dimension, i.e. 0.1 m / 0.1 rad per unit); ``scale`` (A,) divides both action sets first to
        use another normalisation (e.g. the policy's action std).
        """
        if self.takeover_step is None or self.initial_expert_motion is None:
            raise ValueError(f"episode seed={self.seed} had no takeover: it carries no timing feedback")
        pol, exp = self.policy_actions, self.expert_actions
        if scale is not None:
            pol, exp = pol / scale, exp / scale
        return fta.timing_feedback(self.previous_robot_motion, self.initial_expert_motion, pol, exp)


def to_episode(
    ep: GatedEpisode,
    *,
    episode_id: EpisodeId,
    task: str,
    condition: str,
    instruction: str,
    policy_version: int,
    threshold: float | None = None,
    threshold_version: int | None = None,
) -> Episode:
    """The store's :class:`Episode` for a gated episode: ``correction`` if the expert took over, else ``rollout``."""
    return Episode.from_arrays(
        episode_id=episode_id,
        source="rollout" if ep.takeover_step is None else "correction",
        task=task,
        condition=condition,
        seed=ep.seed,
        obs=ep.obs,
        action=ep.action,
        expert=ep.expert,
        gate_score=ep.gate_score,
        phase=ep.phase,
        env_state=ep.env_state,
        takeover_step=ep.takeover_step,
        policy_version=policy_version,
        success=ep.success,
        threshold=threshold,
        threshold_version=threshold_version,
        instruction=instruction,
        image=ep.image,
        image_mask=ep.image_mask,
        experts=ep.experts,
    )


_ROW_DTYPES = {
    "obs": np.float32,
    "action": np.float32,
    "expert": bool,
    "gate_score": np.float32,
    "phase": np.int8,
    "env_state": np.float32,
}


def env_progress(env: Any) -> frozenset[str]:
    """The task stages ``env`` reached so far in its episode (``TaskEnv.progress``); empty for envs without it."""
    return frozenset(getattr(env, "progress", frozenset)())


def run_gated_episode(
    env: TaskEnv,
    policy: ChunkPolicy,
    rule: AcquisitionRule,
    seed: int,
    *,
    execute: int,
    image_stride: int | None = None,
    takeover_by: Takeover | None = None,
    status: dict[str, Any] | None = None,
) -> GatedEpisode:
    """Reset with ``seed``, run the policy in blocks of ``execute`` until the rule fires, then the expert finishes.

    ``takeover_by`` says who the expert is (``experts.takeover``; default the scripted oracle, at once);
    ``status`` what a person is shown of the episode (``task``, ``instruction``, ``gamma``), to which the gate's
    scores so far and the step are added. A camera policy's expert suffix keeps a frame every ``image_stride`` steps
    (default ``execute``) past the first block, the rows it trains on.
    """
    if execute < 1:
        raise ValueError(f"execute={execute} must be >= 1")
    stride = execute if image_stride is None else image_stride
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"image_stride={image_stride!r} must be an integer >= 1")
    obs = env.reset(seed)
    rows: dict[str, list] = {k: [] for k in _ROW_DTYPES}
    frames: dict[int, np.ndarray] = {}  # row -> the frame a camera policy saw there
    success, takeover, prev_motion, score, gave_up = False, None, None, float("nan"), False
    nonfinite: str | None = None if _finite(obs) else "observation"
    while nonfinite is None and not success and env.steps < env.horizon:
        chunk, z, frame = query(env, policy, obs)
        if frame is not None:
            frames[env.steps] = frame
        if not (_finite(z) and _finite(chunk)):  # fail safe: the expert takes over, the rule is not asked
            takeover, score, nonfinite = env.steps, float("nan"), "policy"
            break
        fire, score = rule(
            Query(env.steps, np.asarray(obs), np.asarray(z), np.asarray(chunk), env_progress(env), image=frame)
        )
        if fire:
            takeover = env.steps
            break
        block_start_tcp = env.tcp_position()
        for i, a in enumerate(np.asarray(chunk)[:execute]):
            _record(rows, env, obs, a, expert=False, score=score if i == 0 else np.nan, phase=-1)
            obs, success = env.step(a)
            if not _finite(obs):
                success, nonfinite = False, "observation"
                break
            if success or env.steps >= env.horizon:
                break
        prev_motion = env.tcp_position() - block_start_tcp
    fta_inputs: dict[str, Any] = {}
    who = takeover_by if takeover_by is not None else ScriptedTakeover()
    if takeover is not None:
        shown = _status(status, rows, score, env)
        if who.start(env, margin=score - float(shown.get("gamma") or 0.0), status=shown):
            try:
                success, fta_inputs = _expert_suffix(env, policy, obs, rows, execute, score, frames, stride, who, shown)
            finally:
                who.finish()
            fta_inputs["previous_robot_motion"] = None if takeover == 0 else prev_motion
            nonfinite = nonfinite or fta_inputs.pop("nonfinite")
            fta_inputs.pop("nonfinite", None)
        else:  # no expert came: the episode ends here, with the policy's rows only
            takeover, gave_up = None, True
        if not any(rows["expert"]):  # the expert never acted (it gave up, or ended at once)
            takeover, fta_inputs = None, {}
    arrays = {k: np.asarray(v, dtype=_ROW_DTYPES[k]) for k, v in rows.items()}
    size = image_size_of(policy)
    if size:
        arrays |= frame_arrays(frames, len(rows["obs"]), size)
    segments = expert_segments(who.segments, len(rows["obs"])) if takeover is not None else ()
    return GatedEpisode(seed=seed, **arrays, takeover_step=takeover, success=success, nonfinite=nonfinite,
                        experts=segments, gave_up=gave_up, wait_s=who.wait_s, **fta_inputs)  # fmt: skip


def _status(status: dict[str, Any] | None, rows: dict[str, list], score: float, env: TaskEnv) -> dict[str, Any]:
    """What a person is shown at the takeover: ``status`` plus the gate's scores so far, the step and horizon."""
    scores = [float(v) for v in rows["gate_score"] if np.isfinite(v)]
    if np.isfinite(score):
        scores.append(float(score))
    return {**(status or {}), "scores": scores, "step": int(env.steps), "horizon": int(env.horizon),
            "takeover_step": int(env.steps)}  # fmt: skip


def _finite(x: Any) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, dtype=np.float64))))


def _record(
    rows: dict[str, list], env: TaskEnv, obs: np.ndarray, a: np.ndarray, *, expert: bool, score: float, phase: int
) -> None:
    rows["obs"].append(obs)
    rows["action"].append(a)
    rows["expert"].append(expert)
    rows["gate_score"].append(score)
    rows["phase"].append(phase)
    rows["env_state"].append(env.flat_state())


def _expert_suffix(
    env: TaskEnv,
    policy: ChunkPolicy,
    obs: np.ndarray,
    rows: dict[str, list],
    execute: int,
    score: float,
    frames: dict[int, np.ndarray],
    stride: int,
    expert: Takeover,
    status: dict[str, Any],
) -> tuple[bool, dict[str, np.ndarray | None]]:
    """The expert finishes the episode; the frozen policy predicts at its first ``execute`` observations.

    ``expert`` gives one action per control tick (None: hold, no step; done: it ended the takeover).

    Returns (success, FTA inputs): the expert's TCP displacement over its first block (or until the episode
    ended, if sooner) and the paired (policy, expert) actions of that block. The takeover step's score is stamped
    on the first expert row. For a camera policy, ``frames`` gets the frames of its predictions and, after the
    first block, one every ``stride`` steps (the rows a camera policy trains on).
    """
    camera = image_size_of(policy) > 0
    start_tcp, policy_preds, expert_acts, success = env.tcp_position(), [], [], False
    initial_motion = None
    nonfinite: str | None = None
    while not success and env.steps < env.horizon:
        a, phase, done = expert.next_action(env, obs, {**status, "step": int(env.steps)})
        if done:
            break
        if a is None:  # hold: no step, nothing spent
            continue
        if not _finite(a):  # the expert failed: the episode ends here, failed, without this row
            success, nonfinite = False, "expert"
            break
        first = len(expert_acts) == 0
        if len(expert_acts) < execute:
            # At the takeover step the rule's query already rendered this state: its frame is reused.
            chunk, _, frame = query(env, policy, obs, frame=frames.get(env.steps))
            policy_preds.append(np.asarray(chunk)[0])  # the policy's next action at this obs
            expert_acts.append(a)
            if frame is not None:
                frames[env.steps] = frame
        elif camera and env.steps % stride == 0:
            frames[env.steps] = env.image()
        _record(rows, env, obs, a, expert=True, score=score if first else np.nan, phase=phase)
        obs, success = env.step(a)
        if not _finite(obs):
            success, nonfinite = False, "observation"
            break
        if len(expert_acts) == execute and initial_motion is None:
            initial_motion = env.tcp_position() - start_tcp
    if expert_acts and initial_motion is None:  # the episode ended within the first block
        initial_motion = env.tcp_position() - start_tcp
    return success, {
        "nonfinite": nonfinite,
        "initial_expert_motion": initial_motion,
        "policy_actions": np.asarray(policy_preds, dtype=np.float32).reshape(-1, env.act_dim),
        "expert_actions": np.asarray(expert_acts, dtype=np.float32).reshape(-1, env.act_dim),
    }
