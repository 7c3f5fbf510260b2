"""The collector: one simulated robot (env + policy copy + gate + oracle) running whole gated episodes.

A plain class; the backend's ``spawn`` makes it a Ray actor. The collector reads ``(gamma, version)`` from the
threshold server at each episode start and, after a takeover, reports its FTA feedback to the server *before*
returning, so the next episode it runs already sees the updated gamma: with one collector the system is the
paper's sequential loop. The episode is returned to the caller (who hands it to the store writer).
"""

from __future__ import annotations

import logging
import os
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tdagger_dist.actors.backend import ActorOptions, NotInstalled
from tdagger_dist.actors.metrics import gauge
from tdagger_dist.core import BridgePCA, TimingFeedback, TimingFeedbackRule
from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.core.fta import DEFAULT_AGREEMENT_TOLERANCE
from tdagger_dist.core.seeds import episode_seed
from tdagger_dist.core.time_threshold import TimeIndexedThreshold
from tdagger_dist.experts.takeover import PoolClient, PooledTakeover, TakeoverSettings
from tdagger_dist.rollouts.acquisition import (
    Query,
    RuleContext,
    get_acquisition,
    make_rule,
    make_scorer,
)
from tdagger_dist.rollouts.autonomous import run_rollout
from tdagger_dist.rollouts.gated import env_progress, run_gated_episode, to_episode
from tdagger_dist.rollouts.recorded import RecordedRollout, record_rollouts
from tdagger_dist.sim import get_task, register_variants
from tdagger_dist.sim.demos import oracle_to_episode
from tdagger_dist.sim.factory import TaskEnv, camera_kwargs, env_dims, make_env, run_oracle_episode

logger = logging.getLogger(__name__)


class ThresholdClient(Protocol):
    """What a collector needs of the threshold server (in-process: the server itself)."""

    def start_episode(self, task: str, round: int) -> Any:
        """(gamma, version, open) of ``task``; ``open`` is False once the round's budget is full."""
        ...

    def report(self, task: str, *, round: int, actor_id: int, episode_id: str, feedback: TimingFeedback) -> Any:
        """Apply one completed intervention's feedback."""
        ...


@dataclass
class CollectedEpisode:
    """A finished episode, the FTA feedback it reported (None without takeover), its env steps and time.

    ``seconds`` is the collector's own time on it: simulation, policy, oracle and the threshold-server calls.
    """

    # None: not run (the round was closed when it was to start), or given up before its first step (``gave_up``:
    # the gate fired at step 0 and no pool expert came; an episode of no step has nothing to store)
    episode: Episode | None
    feedback: TimingFeedback | None
    env_steps: int
    seconds: float = 0.0
    nonfinite: str | None = None  # what was not finite ("policy", "observation", "expert"), see rollouts.gated
    errors: tuple[str, ...] = ()  # simulator exceptions met on this seed (each attempt after one ran it again)
    skipped_seed: int | None = None  # the seed, when every attempt raised: the episode was given up, not run
    wait_s: float = 0.0  # seconds the robot held still waiting for a pool expert
    gave_up: bool = False  # the gate fired but no pool expert came (experts.wait): stored as a failed rollout


class InjectedFault(RuntimeError):
    """A simulator exception raised on purpose (``faults.sim_error_p``)."""


def inject_sim_faults(env: TaskEnv, p: float, rng: np.random.Generator) -> None:
    """Make ``env.step`` and ``env.reset`` raise :class:`InjectedFault` with probability ``p`` per call."""
    step, reset = env.step, env.reset

    def faulty_step(action: Any) -> Any:
        if rng.random() < p:
            raise InjectedFault(f"injected simulator fault in step at env step {env.steps}")
        return step(action)

    def faulty_reset(seed: int) -> Any:
        if rng.random() < p:
            raise InjectedFault(f"injected simulator fault in reset (seed {seed})")
        return reset(seed)

    env.step, env.reset = faulty_step, faulty_reset  # type: ignore[method-assign]


@dataclass(frozen=True)
class CollectorSpec:
    """What every collector of a campaign is built from (the driver builds it from its config sections).

    ``acquisition`` names the rule (``rollouts.acquisition``) and ``acquisition_params`` its parameters. FTA's block
    Δ is the installed policy's ``execute``; ``fta`` holds the rest of FTA's feedback rule (``reversal_cosine``,
    ``min_motion``, and ``tolerance``, which the round's gate overrides when it was calibrated); feedback is reported
    only when ``use_fta`` and the rule uses FTA (otherwise gamma stays at gamma_B). ``variants`` are the campaign's
    own task variants (registered in this worker too); ``faults`` its injected faults; ``camera_size`` 0 means state
    observations, else frames every ``image_stride`` steps.
    """

    task: str
    condition: str
    campaign_id: str
    campaign_seed: int
    acquisition: str = "timely"
    acquisition_params: dict[str, Any] = field(default_factory=dict)
    use_fta: bool = True
    fta: dict[str, float] = field(default_factory=dict)
    variants: list[dict[str, Any]] = field(default_factory=list)
    sim_retries: int = 2
    faults: dict[str, Any] = field(default_factory=dict)
    camera_size: int = 0
    image_stride: int = 5
    #: sd of the noise on the executed actions of D_ID's demos (``demos.action_noise``; the clean ones are recorded).
    demo_noise: float = 0.0
    #: The robot-side settings of an expert pool (``TakeoverSettings`` fields); None: the scripted oracle at once.
    takeover: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        stride, retries = self.image_stride, self.sim_retries
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"image_stride={stride!r} must be an integer >= 1 (camera_stride)")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"sim_retries={retries!r} must be an integer >= 0")


#: The keys of a collector's state (:meth:`Collector.get_state` / :meth:`Collector.set_state`).
STATE_KEYS = ("incarnation", "policy", "gate", "agreement_tolerance", "rule_threshold", "profile")


class Collector:
    """Runs gated episodes of ``spec`` with the policy and gate its state holds (:meth:`set_state`).

    Every episode's rule sees the installed policy, the task's milestone and the threshold the rule calibrated in the
    gate phase.
    """

    #: One CPU; restarted by Ray (up to ``resources.collector_max_restarts``) with the same constructor arguments:
    #: env, oracle and the threshold client come back, the state does not: the driver sets it again, as a new
    #: incarnation. Its calls are not retried (an episode lost with its collector is counted as lost).
    actor_options = ActorOptions(num_cpus=1.0, max_restarts=2, central=False)

    def __init__(
        self,
        spec: CollectorSpec,
        *,
        actor_id: int,
        incarnation: int,
        threshold_client: ThresholdClient,
        pool_client: PoolClient | None = None,
    ) -> None:
        register_variants(spec.variants)  # a user's variants (the campaign config's), in this worker too
        self._camera = camera_kwargs(spec.camera_size)  # {} for state observations
        self.image_stride, self.sim_retries = spec.image_stride, spec.sim_retries
        self.demo_noise = spec.demo_noise
        self.faults = dict(spec.faults)
        self.spec = get_task(spec.task)
        self.acquisition, self.acquisition_params = spec.acquisition, dict(spec.acquisition_params)
        self.rule_spec = get_acquisition(spec.acquisition)  # before the env; the campaign config checks the params
        self.condition = spec.condition
        self.actor_id, self.incarnation = actor_id, incarnation
        self._first_incarnation = incarnation  # what Ray passes again to a restart, before set_state
        seed = [int(self.faults.get("seed", 0)), actor_id, incarnation]
        self._fault_rng = np.random.default_rng(seed)  # one stream of injected faults per collector incarnation
        self.takeover = None if spec.takeover is None else TakeoverSettings(**spec.takeover)
        if self.takeover is not None and pool_client is None:
            raise ValueError(f"collector {actor_id}: an expert pool's settings (takeover) need a pool_client")
        self.pool = pool_client
        self.env = self._make_gated_env()
        self.campaign_id, self.campaign_seed = spec.campaign_id, spec.campaign_seed
        self.server = threshold_client
        self.use_fta = spec.use_fta
        fta = spec.fta
        self._configured_tolerance = float(fta.get("tolerance", DEFAULT_AGREEMENT_TOLERANCE))
        self._fta_kwargs = {
            "agreement_tolerance": self._configured_tolerance,
            **({"reversal_cosine_threshold": float(fta["reversal_cosine"])} if "reversal_cosine" in fta else {}),
            **({"min_motion": float(fta["min_motion"])} if "min_motion" in fta else {}),
        }
        self.runner: Any = None
        self.policy_version = -1
        self._policy_message: dict[str, Any] | None = None
        self.gate: BridgePCA | None = None
        self.rule_threshold: float | None = None
        self.profile: TimeIndexedThreshold | None = None
        # Rollouts (calibration, evaluation) and demos run on their own envs that rebuild the scene at every reset,
        # so their outcome depends on the seed alone, not on which collector ran what before (see TaskEnv).
        self._fresh_envs: dict[str, TaskEnv] = {}
        self._steps_per_s = gauge("tdagger_collector_env_steps_per_s", "env steps/s of a collector", ("actor_id",))

    # -- state ---------------------------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """What :meth:`set_state` installed: ``incarnation``, and ``policy`` and the gate's keys once installed."""
        state: dict[str, Any] = {"incarnation": self.incarnation}
        if self._policy_message is not None:
            state["policy"] = self._policy_message
        if self.gate is not None:
            state["gate"] = self.gate.state_dict()
            state["agreement_tolerance"] = self._fta_kwargs["agreement_tolerance"]
            state["rule_threshold"] = self.rule_threshold
            state["profile"] = None if self.profile is None else self.profile.state_dict()
        return state

    def set_state(self, state: dict[str, Any]) -> int:
        """Install what ``state`` holds; every key is optional and an absent one leaves that part as it is.

        ``incarnation``: a restarted collector is a new incarnation (its episode ids never collide with the old
        one's); ``policy``: the learner's ``policy_message`` (``version``, ``name``, ``weights`` as plain arrays,
        ``config``, ``normalizer``); ``gate``: the round's fitted Bridge-PCA (its ``state_dict``);
        ``agreement_tolerance``: FTA's, as the gate phase calibrated it (None: the configured one);
        ``rule_threshold``: the acquisition rule's score threshold, if the rule calibrates one (None: none);
        ``profile``: a time-indexed rule's per-query threshold profile (its ``state_dict``; None: none).
        Returns the policy version installed (-1: none yet).
        """
        unknown = sorted(set(state) - set(STATE_KEYS))
        if unknown:
            raise ValueError(f"unknown collector state keys {unknown}; the keys are {list(STATE_KEYS)}")
        if "incarnation" in state:
            self.incarnation = int(state["incarnation"])
            self._fault_rng = np.random.default_rng([int(self.faults.get("seed", 0)), self.actor_id, self.incarnation])
        if "policy" in state:
            self._install_policy(state["policy"])
        if "gate" in state:
            self.gate = BridgePCA.from_state_dict(state["gate"])
        if "agreement_tolerance" in state:
            tolerance = state["agreement_tolerance"]
            self._fta_kwargs["agreement_tolerance"] = (
                self._configured_tolerance if tolerance is None else float(tolerance)
            )
        if "rule_threshold" in state:
            self.rule_threshold = None if state["rule_threshold"] is None else float(state["rule_threshold"])
        if "profile" in state:
            p = state["profile"]
            self.profile = None if p is None else TimeIndexedThreshold.from_state_dict(p)
        return self.policy_version

    def _install_policy(self, message: dict[str, Any]) -> None:
        from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner, load_weights_numpy, make_policy

        policy = make_policy(message["name"], PolicyConfig.model_validate(message["config"]))
        load_weights_numpy(policy, message["weights"])
        normalizer = Normalizer.from_state_dict(message["normalizer"])
        self.runner = PolicyRunner(policy.eval(), normalizer, self.spec.instruction)
        self.policy_version = int(message["version"])
        self._policy_message = message

    def dims(self) -> dict[str, int]:
        """``obs_dim``, ``act_dim``, ``state_dim`` of this collector's env (the store's shapes)."""
        return env_dims(self._fresh_env("id"))  # not the collection env: its physics history must not change

    def ready(self) -> tuple[int, int]:
        """(actor_id, policy version installed): a cheap call to see the actor is up and what it holds."""
        return self.actor_id, self.policy_version

    @property
    def milestone(self) -> Any:
        """The task's milestone (``TaskSpec.milestone``: ``stage``, ``by_step``), None when it defines none."""
        return getattr(self.spec, "milestone", None)

    def rule_context(self, gamma: float | None) -> RuleContext:
        """What this collector's rule is built from: gate, gamma, params, policy, milestone, calibrated threshold."""
        return RuleContext(
            self.gate,
            gamma,
            self.acquisition_params,
            policy=self.runner,
            milestone=self.milestone,
            threshold=self.rule_threshold,
            profile=self.profile,
        )

    def feedback_rule(self) -> TimingFeedbackRule:
        """FTA's feedback rule with Δ = the installed policy's ``execute`` (gamma itself lives in the server)."""
        if self.runner is None:
            raise RuntimeError(f"collector {self.actor_id}: set_state with a policy before running episodes")
        return TimingFeedbackRule(self.runner.config.execute, **self._fta_kwargs)

    def run_episode(self, round: int, episode_seq: int) -> CollectedEpisode:
        """One gated episode with seed ``(campaign_seed, round, actor_id, episode_seq)``."""
        if self.runner is None or self.gate is None:  # before anything runs: the request can run again (ActorLost)
            raise NotInstalled(f"collector {self.actor_id}: set_state with a policy and a gate before run_episode")
        gamma, version, is_open = self.server.start_episode(self.spec.name, round)
        if not is_open:
            return CollectedEpisode(None, None, 0)
        self._maybe_kill(episode_seq)
        seed = episode_seed(self.campaign_seed, round, self.actor_id, episode_seq)
        start = time.perf_counter()
        errors: list[str] = []
        while True:  # a simulator exception discards the attempt; the same seed runs again on a fresh env
            rule = make_rule(self.acquisition, self.rule_context(gamma))
            try:
                execute = self.runner.config.execute
                stride = self.image_stride
                ep = run_gated_episode(self.env, self.runner, rule, seed, execute=execute, image_stride=stride,
                                       takeover_by=self._takeover(), status=self._status(gamma, round))  # fmt: skip
                break
            except Exception as err:  # noqa: BLE001 - whatever the simulator raises; our own errors re-raise below
                if isinstance(err, ValueError | TypeError):
                    raise  # a bug or bad input, not a simulator crash
                errors.append(f"{type(err).__name__}: {err}")
                logger.warning("collector %d: seed %d raised %s (attempt %d)", self.actor_id, seed, errors[-1],
                               len(errors))  # fmt: skip
                self._replace_env()
                if len(errors) > self.sim_retries:
                    return CollectedEpisode(None, None, 0, time.perf_counter() - start, errors=tuple(errors),
                                            skipped_seed=seed)  # fmt: skip
        self._steps_per_s.set(ep.length / max(time.perf_counter() - start, 1e-9), {"actor_id": str(self.actor_id)})
        if ep.gave_up and ep.length == 0:
            return CollectedEpisode(None, None, 0, time.perf_counter() - start, errors=tuple(errors),
                                    wait_s=ep.wait_s, gave_up=True)  # fmt: skip
        eid = EpisodeId(self.campaign_id, round, self.actor_id, self.incarnation, episode_seq)
        feedback = None
        # a takeover forced by a non-finite policy output (or an episode cut by one) teaches FTA nothing about timing
        if ep.takeover_step is not None and ep.nonfinite is None and self.use_fta and self.rule_spec.uses_fta:
            feedback = ep.timing_feedback(self.feedback_rule())
            self.server.report(
                self.spec.name, round=round, actor_id=self.actor_id, episode_id=eid.key, feedback=feedback
            )
        episode = to_episode(
            ep,
            episode_id=eid,
            task=self.spec.name,
            condition=self.condition,
            instruction=self.spec.instruction,
            policy_version=self.policy_version,
            threshold=gamma,
            threshold_version=version,
        )
        return CollectedEpisode(
            episode, feedback, ep.length, time.perf_counter() - start, ep.nonfinite, errors=tuple(errors),
            wait_s=ep.wait_s, gave_up=ep.gave_up,
        )  # fmt: skip

    def _takeover(self) -> PooledTakeover | None:
        """A pool takeover for the next episode (None: the scripted oracle at once)."""
        if self.takeover is None or self.pool is None:
            return None
        return PooledTakeover(self.pool, f"collector-{self.actor_id}", self.takeover)

    def _status(self, gamma: float, round: int) -> dict[str, Any]:
        """What a person is shown of this robot's episode."""
        return {"task": self.spec.name, "instruction": self.spec.instruction, "gamma": float(gamma), "round": round,
                "robot": f"collector-{self.actor_id}"}  # fmt: skip

    def _maybe_kill(self, episode_seq: int) -> None:
        """Injected collector death (``faults.collector_kill_p`` / ``collector_kill_at``): SIGKILL this process."""
        at = episode_seq in self.faults.get("collector_kill_at", ()) and self.incarnation == self._first_incarnation
        p = float(self.faults.get("collector_kill_p", 0.0))
        if at or (p > 0 and self._fault_rng.random() < p):
            logger.warning("collector %d: injected kill at episode seq %d", self.actor_id, episode_seq)
            os.kill(os.getpid(), signal.SIGKILL)

    def _make_gated_env(self) -> TaskEnv:
        view = self.takeover.view_size if self.takeover is not None else 0  # a person's frames
        env = make_env(self.spec.name, self.condition, view_size=view, **self._camera)
        p = float(self.faults.get("sim_error_p", 0.0))
        if p > 0:  # injected simulator faults (``faults:`` in the campaign config)
            inject_sim_faults(env, p, self._fault_rng)
        return env

    def _replace_env(self) -> None:
        """A fresh gated env after a simulator exception (the old one may be in any state)."""
        try:
            self.env.close()
        except Exception:  # noqa: BLE001 - a crashed simulator may not close cleanly; it is dropped either way
            logger.warning("collector %d: the crashed env did not close cleanly", self.actor_id)
        self.env = self._make_gated_env()

    # -- autonomous rollouts and demos (calibration, evaluation, D_ID) -------------------------------------
    def _fresh_env(self, condition: str) -> TaskEnv:
        if condition not in self._fresh_envs:
            self._fresh_envs[condition] = make_env(
                self.spec.name, condition, fresh_scene_each_reset=True, **self._camera
            )
        return self._fresh_envs[condition]

    def rollout(
        self, condition: str, seed: int, *, with_bridge: bool = False, with_scores: bool = False
    ) -> dict[str, Any]:
        """One autonomous rollout of the installed policy: success, length and, optionally, per query (Q, ...).

        ``with_bridge``: its bridge features ``bridge`` (Q, d); ``with_scores``: the acquisition rule's scorer
        score at every query, ``scores`` (Q,) float64 (what a calibrating rule's threshold is computed from).
        """
        if self.runner is None:
            raise RuntimeError(f"collector {self.actor_id}: set_state with a policy before rollout")
        env = self._fresh_env(condition)
        scores: list[float] = []
        on_query = None
        if with_scores:
            scorer = make_scorer(self.acquisition, self.rule_context(None))

            def on_query(step: int, obs: np.ndarray, chunk: np.ndarray, bridge: np.ndarray, frame: Any) -> None:
                scores.append(scorer(Query(step, obs, bridge, chunk, env_progress(env), image=frame)))

        r = run_rollout(env, self.runner, seed, execute=self.runner.config.execute, on_query=on_query)
        out: dict[str, Any] = {"seed": seed, "success": r.success, "length": r.length, "version": self.policy_version}
        if with_bridge:
            out["bridge"] = r.bridge
        if with_scores:
            out["scores"] = np.asarray(scores, dtype=np.float64)
        return out

    def record(self, condition: str, episodes: int, *, samples: int = 0) -> list[RecordedRollout]:
        """``episodes`` detection rollouts of the installed policy in ``condition`` (``record_rollouts``, in order)."""
        if self.runner is None:
            raise RuntimeError(f"collector {self.actor_id}: set_policy before record")
        return record_rollouts(
            self.runner, self.spec.name, episodes, conditions=(condition,), seed=self.campaign_seed, samples=samples
        )

    def demo(self, seed: int, episode_id: EpisodeId) -> Episode | None:
        """One ID oracle demonstration with ``seed`` as a store episode (None if the oracle failed)."""
        stride = self.image_stride if self._camera else 0  # a camera store's demos: frames at the query steps
        run = run_oracle_episode(
            self._fresh_env("id"), seed, record_state=True, image_stride=stride, action_noise=self.demo_noise
        )
        if not run.success:
            return None
        return oracle_to_episode(
            run,
            episode_id=episode_id,
            task=self.spec.name,
            condition="id",
            source="id_demo",
            seed=seed,
            instruction=self.spec.instruction,
        )
