"""Acquisition rules: who decides, at each policy query, that the oracle expert takes over (docs/design.md §1, §6).

A rule is ``rule(query) -> (take_over, score)``; ``score`` is stored per query step (NaN when the rule scores
nothing). Rules are registered by name with :func:`register_acquisition` and built per episode by
:func:`make_rule` from a :class:`RuleContext` (the round's fitted gate, the threshold gamma the episode read at its
start, the policy, the task's milestone, the threshold the rule calibrated in the gate phase, and the rule's own
parameters). A rule may keep state across the queries of its episode (a fresh one is built for every episode).
The campaign picks one by name (``acquisition.rule``); the baselines differ from TimelyDAgger only here.

Built in:

* ``timely``: the Bridge-PCA gate, take over when ``score(z) > gamma`` (strict); FTA on or off is the campaign's
  ``fta.enabled`` (TimelyDAgger and "TimelyDAgger without FTA"). The only rule that uses FTA;
* ``timely_t`` (beyond the paper): the Bridge-PCA gate with a threshold per query index, take over at query k
  when ``score(z) > gamma * profile[k]`` (strict; ``core.time_threshold``: the profile from the ID demos' scores,
  gamma_B calibrated by a max-statistic so the episode's false-alarm rate is alpha as under the global gamma). FTA
  scales gamma, hence every index's threshold, as for ``timely``;
* ``fixed_step``: take over at the first query at or after ``takeover_step`` (the timing study); the gate's
  score is still recorded when a gate is installed;
* ``never``: never take over (autonomous rollouts; it cannot fill a collection budget);
* ``offline_bc`` (the paper's Offline BC baseline): the expert takes over at step 0 of every episode, so every
  collected episode is a full OOD oracle demonstration (stored as a ``correction`` with ``takeover_step == 0``,
  so it fills the same budget B). No gate, no gamma, no FTA;
* ``milestone`` (HG-DAgger, approximated as in the paper by a predefined failure-triggered rule): the task's
  milestone says which stage must be reached by which step; take over at the first query with
  ``step >= by_step`` while ``stage`` is not in the query's (latched) task progress. Never before ``by_step``,
  never once the stage was reached. ``milestone_stage`` / ``milestone_step`` in the params override the task's;
* ``diff_dagger`` (Diff-DAgger): the score is the policy's own flow-matching (denoising) loss of the chunk it
  just predicted, at the query's observation (noise seeded with :data:`DIFF_DAGGER_NOISE_SEED`); take over when
  the score exceeds the calibrated ``threshold`` (strict) on ``patience`` consecutive queries (default 2; a query
  at or below the threshold resets the count). The threshold is the ``quantile`` (default 0.95,
  ``method="higher"``) of the per-query scores of the successful ID calibration rollouts (the campaign's gate
  phase, :attr:`RuleSpec.calibrates`). The chunk scored is the one the policy returns, i.e. clipped to the
  action bounds.

Rule parameters (``RuleContext.params``; the campaign config's ``acquisition`` section validates them, user input
enters there): ``takeover_step`` (int >= 0), ``patience`` (int >= 1), ``quantile`` (float in (0, 1)),
``milestone_stage`` (str or None) and ``milestone_step`` (int >= 0 or None).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tdagger_dist.core import BridgePCA
from tdagger_dist.core.time_threshold import TimeIndexedThreshold
from tdagger_dist.policy import image_kwargs

#: The seed of the flow-matching noise of the Diff-DAgger score: the same for every query, so a score depends on
#: (observation, chunk) alone and calibration and collection score alike (a project choice).
DIFF_DAGGER_NOISE_SEED = 0


@dataclass(frozen=True)
class Query:
    """What a rule sees before a policy block: the env step, the observation, the policy's outputs, the progress."""

    step: int
    obs: np.ndarray  # (obs_dim,) raw observation
    bridge: np.ndarray  # (d,) the policy's bridge feature at this observation
    chunk: np.ndarray  # (H, A) the policy's raw predicted action chunk at this observation
    progress: frozenset[str] = frozenset()  # task stages reached so far in the episode (latched)
    image: np.ndarray | None = None  # (H, W, 3) uint8: the camera frame a camera policy saw, None for a state one


#: ``rule(query) -> (take_over, score)``.
AcquisitionRule = Callable[[Query], tuple[bool, float]]
#: ``scorer(query) -> score``: a rule's score alone (what calibration records).
QueryScorer = Callable[[Query], float]


class DenoisingPolicy(Protocol):
    """What Diff-DAgger needs of a policy (``PolicyRunner``): the flow loss of a raw chunk at an observation."""

    def denoising_loss(self, obs: Any, actions: Any, *, rng_seed: int = 0) -> Any:
        """Loss () of one chunk (H, A) at one observation (obs_dim,)."""
        ...


class MilestoneLike(Protocol):
    """A task's milestone (``TaskSpec.milestone``): ``stage`` must be reached by env step ``by_step``."""

    stage: str
    by_step: int


@dataclass(frozen=True)
class Milestone:
    """A resolved milestone: the task's, with the rule's ``milestone_stage`` / ``milestone_step`` overrides."""

    stage: str
    by_step: int


@dataclass(frozen=True)
class RuleContext:
    """What a rule factory may use: the round's gate, the episode's gamma, the rule's parameters and the rest.

    ``policy`` is the installed policy (a ``PolicyRunner``), ``milestone`` the task's (None if it has none) and
    ``threshold`` the score threshold the rule calibrated in the gate phase (None when it calibrates nothing) and
    ``profile`` the per-query-index threshold profile of a time-indexed rule (None otherwise).
    """

    gate: BridgePCA | None = None
    gamma: float | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    policy: Any = None
    milestone: MilestoneLike | None = None
    threshold: float | None = None
    profile: TimeIndexedThreshold | None = None


@dataclass(frozen=True)
class RuleSpec:
    """A registered rule: its factory and what it needs (gate, gamma, policy, milestone, a calibrated threshold).

    ``uses_fta``: FTA's feedback adapts gamma for this rule (``timely``, ``timely_t``). ``needs_profile``: the
    rule compares with a threshold per query index (``RuleContext.profile``, the gate phase fits it).
    ``calibrates``: the gate phase calibrates ``RuleContext.threshold`` from ``scorer``'s scores of the successful
    ID calibration rollouts.
    """

    name: str
    factory: Callable[[RuleContext], AcquisitionRule]
    needs_gate: bool
    needs_gamma: bool
    can_take_over: bool = True
    uses_fta: bool = False
    needs_policy: bool = False
    needs_milestone: bool = False
    calibrates: bool = False
    scorer: Callable[[RuleContext], QueryScorer] | None = None
    needs_profile: bool = False


ACQUISITION_RULES: dict[str, RuleSpec] = {}


def register_acquisition(
    name: str,
    *,
    needs_gate: bool,
    needs_gamma: bool,
    can_take_over: bool = True,
    uses_fta: bool = False,
    needs_policy: bool = False,
    needs_milestone: bool = False,
    needs_profile: bool = False,
    scorer: Callable[[RuleContext], QueryScorer] | None = None,
) -> Callable[[Callable[[RuleContext], AcquisitionRule]], Callable[[RuleContext], AcquisitionRule]]:
    """Decorator: record a rule factory ``factory(context) -> rule`` under ``name``.

    A rule with a ``scorer`` calibrates its threshold in the gate phase (``RuleSpec.calibrates``).
    """

    def wrap(factory: Callable[[RuleContext], AcquisitionRule]) -> Callable[[RuleContext], AcquisitionRule]:
        if name in ACQUISITION_RULES:
            raise ValueError(f"acquisition rule {name!r} is already registered")
        ACQUISITION_RULES[name] = RuleSpec(
            name,
            factory,
            needs_gate,
            needs_gamma,
            can_take_over,
            uses_fta=uses_fta,
            needs_policy=needs_policy,
            needs_milestone=needs_milestone,
            calibrates=scorer is not None,
            scorer=scorer,
            needs_profile=needs_profile,
        )
        return factory

    return wrap


def acquisition_names() -> list[str]:
    """Every registered rule name, in registration order."""
    return list(ACQUISITION_RULES)


def get_acquisition(name: str) -> RuleSpec:
    """The registered rule ``name``; unknown names raise with the list of choices."""
    try:
        return ACQUISITION_RULES[name]
    except KeyError:
        raise ValueError(f"unknown acquisition rule {name!r}; choose one of {acquisition_names()}") from None


def make_rule(name: str, context: RuleContext) -> AcquisitionRule:
    """Build rule ``name`` for one episode; raises when the context lacks what the rule needs."""
    spec = get_acquisition(name)
    if spec.needs_gate and context.gate is None:
        raise ValueError(f"acquisition rule {name!r} needs a fitted gate: install the round's gate first")
    if spec.needs_gamma and context.gamma is None:
        raise ValueError(f"acquisition rule {name!r} needs the threshold gamma")
    if spec.needs_policy and context.policy is None:
        raise ValueError(f"acquisition rule {name!r} needs the policy: install it first")
    if spec.needs_profile and context.profile is None:
        raise ValueError(
            f"acquisition rule {name!r} needs its per-query threshold profile: install the round's gate with it"
        )
    if spec.calibrates and context.threshold is None:
        raise ValueError(
            f"acquisition rule {name!r} needs its calibrated threshold: run the gate phase (calibration rollouts "
            "with scores) and install the round's gate with its rule_threshold"
        )
    return spec.factory(context)  # a milestone rule raises here when there is no milestone


def make_scorer(name: str, context: RuleContext) -> QueryScorer:
    """The score function of calibrating rule ``name`` (what the gate phase records per query)."""
    spec = get_acquisition(name)
    if spec.scorer is None:
        raise ValueError(f"acquisition rule {name!r} calibrates nothing, so it has no scorer")
    if spec.needs_policy and context.policy is None:
        raise ValueError(f"acquisition rule {name!r} needs the policy to score: install it first")
    return spec.scorer(context)


# -- parameters ------------------------------------------------------------------------------------------
def _check_int(key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{key}={value!r} must be an integer >= {minimum}")
    return int(value)


def resolve_milestone(name: str, params: Mapping[str, Any], task_milestone: MilestoneLike | None) -> Milestone:
    """The milestone rule ``name`` uses: the task's, with ``milestone_stage`` / ``milestone_step`` from params."""
    stage, step = params.get("milestone_stage"), params.get("milestone_step")
    if task_milestone is not None:
        stage = task_milestone.stage if stage is None else stage
        step = task_milestone.by_step if step is None else step
    if stage is None or step is None:
        raise ValueError(
            f"acquisition rule {name!r} needs a milestone: the task defines none and the params give "
            f"milestone_stage={stage!r}, milestone_step={step!r}"
        )
    return Milestone(stage, int(step))


# -- rules -----------------------------------------------------------------------------------------------
def _gate_score(gate: BridgePCA | None, query: Query) -> float:
    return float("nan") if gate is None else gate.score(query.bridge)


def bridge_pca_rule(gate: BridgePCA, gamma: float) -> AcquisitionRule:
    """Take over when ``score(z) > gamma`` (strict), the Bridge-PCA gate."""

    def rule(query: Query) -> tuple[bool, float]:
        score = gate.score(query.bridge)
        return score > gamma, score

    return rule


def time_indexed_rule(gate: BridgePCA, profile: TimeIndexedThreshold, gamma: float) -> AcquisitionRule:
    """Take over at the k-th query of the episode when ``score(z) > gamma * profile[k]`` (strict; stateful)."""
    k = 0  # queries so far in this episode

    def rule(query: Query) -> tuple[bool, float]:
        nonlocal k
        score = gate.score(query.bridge)
        fire = profile.exceeds(score, k, gamma)
        k += 1
        return fire, score

    return rule


def fixed_step_rule(takeover_step: int, gate: BridgePCA | None = None) -> AcquisitionRule:
    """Take over at the first query at or after ``takeover_step``; the gate's score is recorded if given."""
    takeover_step = _check_int("takeover_step", takeover_step, 0)

    def rule(query: Query) -> tuple[bool, float]:
        return query.step >= takeover_step, _gate_score(gate, query)

    return rule


def never_rule() -> AcquisitionRule:
    """Never take over (autonomous rollouts)."""
    return lambda query: (False, float("nan"))


def offline_bc_rule(gate: BridgePCA | None = None) -> AcquisitionRule:
    """Take over at the first query (step 0): the whole episode is the oracle's; the gate's score if given."""
    return lambda query: (True, _gate_score(gate, query))


def milestone_rule(milestone: Milestone, gate: BridgePCA | None = None) -> AcquisitionRule:
    """Take over at the first query with ``step >= by_step`` while ``stage`` has not been reached."""

    def rule(query: Query) -> tuple[bool, float]:
        missed = query.step >= milestone.by_step and milestone.stage not in query.progress
        return missed, _gate_score(gate, query)

    return rule


def denoising_scorer(policy: DenoisingPolicy, rng_seed: int = DIFF_DAGGER_NOISE_SEED) -> QueryScorer:
    """Diff-DAgger's score: the policy's flow loss of its own predicted chunk at the query's observation."""

    def score(query: Query) -> float:
        value = float(policy.denoising_loss(query.obs, query.chunk, rng_seed=rng_seed, **image_kwargs(query.image)))
        if not math.isfinite(value):
            raise ValueError(f"diff_dagger: the denoising loss at step {query.step} is {value}, not finite")
        return value

    return score


def diff_dagger_rule(scorer: QueryScorer, threshold: float, patience: int = 2) -> AcquisitionRule:
    """Take over when ``scorer(query) > threshold`` (strict) on ``patience`` consecutive queries (stateful)."""
    if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real) or not math.isfinite(threshold):
        raise ValueError(f"threshold={threshold!r} must be a finite number")
    patience = _check_int("patience", patience, 1)
    run = 0  # consecutive queries above the threshold so far

    def rule(query: Query) -> tuple[bool, float]:
        nonlocal run
        score = scorer(query)
        run = run + 1 if score > threshold else 0
        return run >= patience, score

    return rule


@register_acquisition("timely", needs_gate=True, needs_gamma=True, uses_fta=True)
def _timely(context: RuleContext) -> AcquisitionRule:
    assert context.gate is not None and context.gamma is not None  # checked by make_rule
    return bridge_pca_rule(context.gate, context.gamma)


@register_acquisition("timely_t", needs_gate=True, needs_gamma=True, uses_fta=True, needs_profile=True)
def _timely_t(context: RuleContext) -> AcquisitionRule:
    assert context.gate is not None and context.gamma is not None and context.profile is not None  # make_rule
    return time_indexed_rule(context.gate, context.profile, context.gamma)


@register_acquisition("fixed_step", needs_gate=False, needs_gamma=False)
def _fixed_step(context: RuleContext) -> AcquisitionRule:
    return fixed_step_rule(context.params.get("takeover_step", 0), context.gate)


@register_acquisition("never", needs_gate=False, needs_gamma=False, can_take_over=False)
def _never(context: RuleContext) -> AcquisitionRule:
    return never_rule()


@register_acquisition("offline_bc", needs_gate=False, needs_gamma=False)
def _offline_bc(context: RuleContext) -> AcquisitionRule:
    return offline_bc_rule(context.gate)


@register_acquisition("milestone", needs_gate=False, needs_gamma=False, needs_milestone=True)
def _milestone(context: RuleContext) -> AcquisitionRule:
    return milestone_rule(resolve_milestone("milestone", context.params, context.milestone), context.gate)


def _diff_dagger_scorer(context: RuleContext) -> QueryScorer:
    return denoising_scorer(context.policy)


@register_acquisition("diff_dagger", needs_gate=False, needs_gamma=False, needs_policy=True, scorer=_diff_dagger_scorer)
def _diff_dagger(context: RuleContext) -> AcquisitionRule:
    assert context.threshold is not None  # checked by make_rule
    return diff_dagger_rule(_diff_dagger_scorer(context), context.threshold, context.params.get("patience", 2))
