"""Exact expert-action budget accounting for one round (docs/design.md §4).

B is the number of *retained* expert actions per round (the paper's matched budget). Decisions, in arrival
order, for an episode that spent ``n >= 1`` expert actions:

1. an episode id already decided -> ``duplicate``: a no-op, nothing counted twice;
2. a failed episode -> ``rejected_failed``: all ``n`` wasted (reason ``failed``), whatever the budget;
3. the budget is already full -> ``rejected_budget_full``: all ``n`` wasted (reason ``budget_full``);
4. ``n <= remaining`` -> ``committed``: all ``n`` retained;
5. ``n > remaining > 0`` (the suffix that crosses B):

   - policy ``truncate`` (default) -> ``truncated``: the first ``remaining`` expert actions are retained, so
     B is filled exactly, the tail ``n - remaining`` is wasted (reason ``truncated_tail``);
   - policy ``drop`` -> ``rejected_budget_full``: all ``n`` wasted (reason ``dropped``); the budget stays
     open, and a later suffix that fits whole is still committed (so B may be filled exactly later, or never).

Retained actions split by how their suffix was kept: ``retained_truncated`` is the sum of ``retain_steps`` of
``truncated`` decisions (suffixes cut at the budget edge, whose retained rows never reach the episode's success;
with policy ``truncate`` at most one per round, with ``drop`` none), ``retained_complete`` the sum over
``committed`` ones (suffixes kept whole).

Invariants: ``spent == retained + wasted``, ``retained == retained_complete + retained_truncated`` and
``retained <= budget``. A ledger is rebuilt from stored decisions with :meth:`BudgetLedger.from_decisions`, which
re-checks every decision's arithmetic and recomputes every total.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class BudgetPolicy(StrEnum):
    """What to do with the suffix that crosses the budget."""

    TRUNCATE = "truncate"
    DROP = "drop"


class DecisionStatus(StrEnum):
    """Outcome of one budget decision."""

    COMMITTED = "committed"
    TRUNCATED = "truncated"
    REJECTED_BUDGET_FULL = "rejected_budget_full"
    REJECTED_FAILED = "rejected_failed"
    DUPLICATE = "duplicate"


class WasteReason(StrEnum):
    """Why spent expert actions were not retained."""

    FAILED = "failed"
    BUDGET_FULL = "budget_full"
    TRUNCATED_TAIL = "truncated_tail"
    DROPPED = "dropped"


def _count(name: str, value: object, *, minimum: int) -> int:
    """Return ``value`` if it is an int (not bool) >= ``minimum``, else raise ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}={value!r} must be an integer >= {minimum}")
    return value


@dataclass(frozen=True)
class BudgetDecision:
    """One decision: how many of an episode's expert actions are retained, and why the rest are wasted."""

    episode_key: str
    status: DecisionStatus
    n_expert_actions: int
    retain_steps: int
    wasted: int
    waste_reason: WasteReason | None

    def __post_init__(self) -> None:
        n = _count("n_expert_actions", self.n_expert_actions, minimum=0)
        keep = _count("retain_steps", self.retain_steps, minimum=0)
        waste = _count("wasted", self.wasted, minimum=0)
        status = DecisionStatus(self.status)
        if status is DecisionStatus.DUPLICATE:
            if keep or waste:
                raise ValueError(f"a duplicate counts nothing, got retain_steps={keep}, wasted={waste}")
            return
        if keep + waste != n:
            raise ValueError(f"retain_steps={keep} + wasted={waste} must equal n_expert_actions={n}")
        allowed = _ALLOWED_REASONS[status]
        reason = None if self.waste_reason is None else WasteReason(self.waste_reason)
        if (reason is None) != (waste == 0) or (reason is not None and reason not in allowed):
            raise ValueError(
                f"status={status.value!r} with wasted={waste} cannot have "
                f"waste_reason={None if reason is None else reason.value!r}"
            )
        if (status in (DecisionStatus.COMMITTED, DecisionStatus.TRUNCATED)) != (keep > 0):
            raise ValueError(f"status={status.value!r} is inconsistent with retain_steps={keep}")

    @property
    def retained(self) -> bool:
        """True when some of the episode is kept (``committed`` or ``truncated``)."""
        return self.retain_steps > 0

    def to_dict(self) -> dict[str, Any]:
        """Return the decision as a JSON-ready dict."""
        return {
            "episode_key": self.episode_key,
            "status": self.status.value,
            "n_expert_actions": self.n_expert_actions,
            "retain_steps": self.retain_steps,
            "wasted": self.wasted,
            "waste_reason": None if self.waste_reason is None else self.waste_reason.value,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BudgetDecision:
        """Inverse of :meth:`to_dict`."""
        reason = d.get("waste_reason")
        return cls(
            episode_key=str(d["episode_key"]),
            status=DecisionStatus(d["status"]),
            n_expert_actions=d["n_expert_actions"],
            retain_steps=d["retain_steps"],
            wasted=d["wasted"],
            waste_reason=None if reason is None else WasteReason(reason),
        )


_ALLOWED_REASONS: dict[DecisionStatus, frozenset[WasteReason]] = {
    DecisionStatus.COMMITTED: frozenset(),
    DecisionStatus.TRUNCATED: frozenset({WasteReason.TRUNCATED_TAIL}),
    DecisionStatus.REJECTED_BUDGET_FULL: frozenset({WasteReason.BUDGET_FULL, WasteReason.DROPPED}),
    DecisionStatus.REJECTED_FAILED: frozenset({WasteReason.FAILED}),
    DecisionStatus.DUPLICATE: frozenset(),
}


class BudgetLedger:
    """The retained expert-action budget of one round, decided episode by episode in arrival order.

    ``propose`` computes a decision without recording it; ``apply`` records it (the store applies only after
    the episode is durably written, so the in-memory ledger never runs ahead of the store); ``decide`` does
    both.
    """

    def __init__(self, budget: int, policy: BudgetPolicy | str = BudgetPolicy.TRUNCATE) -> None:
        self.budget = _count("budget", budget, minimum=0)
        try:
            self.policy = BudgetPolicy(policy)
        except ValueError:
            raise ValueError(f"policy={policy!r} must be one of {[p.value for p in BudgetPolicy]}") from None
        self.retained = 0
        self.spent = 0
        self._retained_truncated = 0
        self.wasted_by_reason: dict[WasteReason, int] = dict.fromkeys(WasteReason, 0)
        # Decisions recorded, by status; duplicates are not recorded, so they are not counted here.
        self.n_by_status: dict[DecisionStatus, int] = {
            s: 0 for s in DecisionStatus if s is not DecisionStatus.DUPLICATE
        }
        self._keys: set[str] = set()

    # ---------------------------------------------------------------- totals
    @property
    def wasted(self) -> int:
        """Expert actions spent but not retained, all reasons."""
        return sum(self.wasted_by_reason.values())

    @property
    def retained_truncated(self) -> int:
        """Expert actions retained from ``truncated`` decisions (suffixes cut at the budget edge)."""
        return self._retained_truncated

    @property
    def retained_complete(self) -> int:
        """Expert actions retained from ``committed`` decisions (suffixes stored whole).

        Always ``retained - retained_truncated``.
        """
        return self.retained - self._retained_truncated

    @property
    def remaining(self) -> int:
        """Budget left to fill: ``budget - retained``."""
        return self.budget - self.retained

    @property
    def is_full(self) -> bool:
        """True once ``retained == budget``."""
        return self.remaining == 0

    def __contains__(self, episode_key: object) -> bool:
        return episode_key in self._keys

    # ---------------------------------------------------------------- decisions
    def propose(self, episode_key: str, n_expert_actions: int, success: bool) -> BudgetDecision:
        """Return the decision for an episode without recording it (rules in the module docstring)."""
        if not isinstance(episode_key, str) or not episode_key:
            raise ValueError(f"episode_key={episode_key!r} must be a non-empty string")
        n = _count("n_expert_actions", n_expert_actions, minimum=1)
        if episode_key in self._keys:
            return BudgetDecision(episode_key, DecisionStatus.DUPLICATE, n, 0, 0, None)
        if not success:
            return BudgetDecision(episode_key, DecisionStatus.REJECTED_FAILED, n, 0, n, WasteReason.FAILED)
        left = self.remaining
        if left == 0:
            return BudgetDecision(episode_key, DecisionStatus.REJECTED_BUDGET_FULL, n, 0, n, WasteReason.BUDGET_FULL)
        if n <= left:
            return BudgetDecision(episode_key, DecisionStatus.COMMITTED, n, n, 0, None)
        if self.policy is BudgetPolicy.TRUNCATE:
            return BudgetDecision(episode_key, DecisionStatus.TRUNCATED, n, left, n - left, WasteReason.TRUNCATED_TAIL)
        return BudgetDecision(episode_key, DecisionStatus.REJECTED_BUDGET_FULL, n, 0, n, WasteReason.DROPPED)

    def apply(self, decision: BudgetDecision) -> None:
        """Record a decision; raise ``ValueError`` if it repeats an id or overfills the budget."""
        if decision.status is DecisionStatus.DUPLICATE:
            return
        if decision.episode_key in self._keys:
            raise ValueError(f"episode_key={decision.episode_key!r} was already decided")
        if decision.retain_steps > self.remaining:
            raise ValueError(
                f"retain_steps={decision.retain_steps} of {decision.episode_key!r} exceeds the remaining "
                f"budget {self.remaining} (budget={self.budget}, retained={self.retained})"
            )
        self._keys.add(decision.episode_key)
        self.retained += decision.retain_steps
        if decision.status is DecisionStatus.TRUNCATED:
            self._retained_truncated += decision.retain_steps
        self.spent += decision.n_expert_actions
        if decision.waste_reason is not None:
            self.wasted_by_reason[decision.waste_reason] += decision.wasted
        self.n_by_status[decision.status] += 1

    def decide(self, episode_key: str, n_expert_actions: int, success: bool) -> BudgetDecision:
        """Propose and record the decision for an episode."""
        decision = self.propose(episode_key, n_expert_actions, success)
        self.apply(decision)
        return decision

    def copy(self) -> BudgetLedger:
        """Return an independent copy."""
        out = BudgetLedger(self.budget, self.policy)
        out.retained, out.spent = self.retained, self.spent
        out._retained_truncated = self._retained_truncated
        out.wasted_by_reason = dict(self.wasted_by_reason)
        out.n_by_status = dict(self.n_by_status)
        out._keys = set(self._keys)
        return out

    # ---------------------------------------------------------------- persistence
    @classmethod
    def from_decisions(
        cls, budget: int, policy: BudgetPolicy | str, decisions: Iterable[BudgetDecision]
    ) -> BudgetLedger:
        """Rebuild a ledger from recorded decisions (e.g. the store's records), re-checking each one."""
        ledger = cls(budget, policy)
        for decision in decisions:
            ledger.apply(decision)
        return ledger

    def summary(self) -> dict[str, Any]:
        """Return the totals as a JSON-ready dict (for logs, metrics and round summaries).

        Keys: ``budget``, ``policy``, ``retained`` (= ``retained_complete + retained_truncated``),
        ``retained_complete``, ``retained_truncated``, ``spent``, ``wasted``, ``remaining``, ``is_full``,
        ``wasted_by_reason`` and ``n_by_status``.
        """
        return {
            "budget": self.budget,
            "policy": self.policy.value,
            "retained": self.retained,
            "retained_complete": self.retained_complete,
            "retained_truncated": self.retained_truncated,
            "spent": self.spent,
            "wasted": self.wasted,
            "remaining": self.remaining,
            "is_full": self.is_full,
            "wasted_by_reason": {r.value: v for r, v in self.wasted_by_reason.items()},
            "n_by_status": {s.value: v for s, v in self.n_by_status.items()},
        }

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BudgetLedger):
            return NotImplemented
        return self.summary() == other.summary() and self._keys == other._keys

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return (
            f"BudgetLedger(budget={self.budget}, policy={self.policy.value!r}, retained={self.retained}, "
            f"spent={self.spent}, wasted={self.wasted})"
        )
