"""Acquisition rules: who decides, at each policy query, that the oracle expert takes over (DESIGN §1, §6).

A rule is ``rule(query) -> (take_over, score)``; ``score`` is stored per query step (NaN when the rule scores
nothing). Rules are registered by name with :func:`register_acquisition` and built per episode by
:func:`make_rule` from a :class:`RuleContext` (the round's fitted gate, the threshold gamma the episode read at its
start, and the rule's own parameters). The campaign picks one by name (``acquisition.rule``); the baselines differ
from TimelyDAgger only here.

Built in:

* ``timely``: the Bridge-PCA gate, take over when ``score(z) > gamma`` (strict); FTA on or off is the campaign's
  ``fta.enabled`` (TimelyDAgger and "TimelyDAgger without FTA");
* ``fixed_step``: take over at the first query at or after ``takeover_step`` (the timing study); the gate's
  score is still recorded when a gate is installed;
* ``never``: never take over (autonomous rollouts; it cannot fill a collection budget).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tdagger_dist.core import BridgePCA


@dataclass(frozen=True)
class Query:
    """What a rule sees before a policy block: the env step, the raw observation and the bridge feature."""

    step: int
    obs: np.ndarray  # (obs_dim,) raw observation
    bridge: np.ndarray  # (d,) the policy's bridge feature at this observation


#: ``rule(query) -> (take_over, score)``.
AcquisitionRule = Callable[[Query], tuple[bool, float]]


@dataclass(frozen=True)
class RuleContext:
    """What a rule factory may use: the round's gate, the episode's threshold gamma, the rule's parameters."""

    gate: BridgePCA | None = None
    gamma: float | None = None
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RuleSpec:
    """A registered rule: its factory and whether it needs a fitted gate and the threshold gamma."""

    name: str
    factory: Callable[[RuleContext], AcquisitionRule]
    needs_gate: bool
    needs_gamma: bool
    can_take_over: bool = True


ACQUISITION_RULES: dict[str, RuleSpec] = {}


def register_acquisition(
    name: str, *, needs_gate: bool, needs_gamma: bool, can_take_over: bool = True
) -> Callable[[Callable[[RuleContext], AcquisitionRule]], Callable[[RuleContext], AcquisitionRule]]:
    """Decorator: record a rule factory ``factory(context) -> rule`` under ``name``."""

    def wrap(factory: Callable[[RuleContext], AcquisitionRule]) -> Callable[[RuleContext], AcquisitionRule]:
        if name in ACQUISITION_RULES:
            raise ValueError(f"acquisition rule {name!r} is already registered")
        ACQUISITION_RULES[name] = RuleSpec(name, factory, needs_gate, needs_gamma, can_take_over)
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
    """Build rule ``name`` for one episode; raises when the context lacks the gate or gamma it needs."""
    spec = get_acquisition(name)
    if spec.needs_gate and context.gate is None:
        raise ValueError(f"acquisition rule {name!r} needs a fitted gate: install the round's gate first")
    if spec.needs_gamma and context.gamma is None:
        raise ValueError(f"acquisition rule {name!r} needs the threshold gamma")
    return spec.factory(context)


def bridge_pca_rule(gate: BridgePCA, gamma: float) -> AcquisitionRule:
    """Take over when ``score(z) > gamma`` (strict), the Bridge-PCA gate."""

    def rule(query: Query) -> tuple[bool, float]:
        score = gate.score(query.bridge)
        return score > gamma, score

    return rule


def fixed_step_rule(takeover_step: int, gate: BridgePCA | None = None) -> AcquisitionRule:
    """Take over at the first query at or after ``takeover_step``; the gate's score is recorded if given."""
    if isinstance(takeover_step, bool) or not isinstance(takeover_step, int) or takeover_step < 0:
        raise ValueError(f"takeover_step={takeover_step!r} must be an integer >= 0")

    def rule(query: Query) -> tuple[bool, float]:
        score = float("nan") if gate is None else gate.score(query.bridge)
        return query.step >= takeover_step, score

    return rule


def never_rule() -> AcquisitionRule:
    """Never take over (autonomous rollouts)."""
    return lambda query: (False, float("nan"))


@register_acquisition("timely", needs_gate=True, needs_gamma=True)
def _timely(context: RuleContext) -> AcquisitionRule:
    assert context.gate is not None and context.gamma is not None  # checked by make_rule
    return bridge_pca_rule(context.gate, context.gamma)


@register_acquisition("fixed_step", needs_gate=False, needs_gamma=False)
def _fixed_step(context: RuleContext) -> AcquisitionRule:
    return fixed_step_rule(context.params.get("takeover_step", 0), context.gate)


@register_acquisition("never", needs_gate=False, needs_gamma=False, can_take_over=False)
def _never(context: RuleContext) -> AcquisitionRule:
    return never_rule()
