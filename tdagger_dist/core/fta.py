"""Feedback-guided Threshold Adaptation (FTA): adapt the takeover threshold from completed interventions.

Over the first ``block_length`` (Delta) expert actions after a takeover, the frozen policy also predicts actions at
the expert's observations (only the expert's are executed). Two signals (TimelyDAgger, Method, "FTA"):

* corrective reversal ``c``: the robot (TCP) displacement over the policy block just before takeover versus the
  expert's displacement over its first block; ``c = 1`` when both displacements are longer than ``min_motion``
  and ``cos(before, after) <= reversal_cosine_threshold``. A takeover at the first query has no block before it:
  pass ``previous_robot_motion=None`` and ``c = 0``.
* agreement ``u``: ``u = 1`` when every paired (policy, expert) action differs by at most
  ``agreement_tolerance`` in L2 (normalised action units).

The cue is ``y = +1`` if ``c`` (advance; correction has priority), ``-1`` if ``not c and u`` (postpone), else
``0``; the update is ``gamma <- gamma * exp(-beta * y)``, applied one completed intervention at a time.

Defaults (``beta``, ``block_length``, ``agreement_tolerance``, ``reversal_cosine_threshold``) follow the public
reference implementation, which states they are not the paper's tuned values; ``min_motion`` (what counts as a
"non-negligible" displacement) is this project's choice. All are configurable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tdagger_dist.core._validate import finite_array, non_negative, positive, positive_int

DEFAULT_BETA = 0.05
DEFAULT_BLOCK_LENGTH = 5
DEFAULT_AGREEMENT_TOLERANCE = 0.05
DEFAULT_REVERSAL_COSINE_THRESHOLD = -0.5
#: The campaign's default for a calibrated agreement tolerance: this quantile of the frozen policy's max paired
#: distance to the oracle over Δ-blocks of the ID demos (``rollouts.gate``). A project choice, not the paper's.
DEFAULT_TOLERANCE_QUANTILE = 0.9
#: Displacements shorter than this (metres over one block) are "negligible"; a project choice, not the paper's.
DEFAULT_MIN_MOTION = 1e-3


@dataclass(frozen=True)
class TimingFeedback:
    """One completed intervention's timing signals: cue ``y`` in {-1, 0, +1}, reversal ``c``, agreement ``u``."""

    cue: int
    corrective_reversal: bool
    policy_expert_agreement: bool

    def __post_init__(self) -> None:
        if self.cue not in (-1, 0, 1):
            raise ValueError(f"cue={self.cue!r} must be -1, 0 or +1")
        expected = 1 if self.corrective_reversal else (-1 if self.policy_expert_agreement else 0)
        if self.cue != expected:
            raise ValueError(
                f"cue={self.cue} is inconsistent with corrective_reversal={self.corrective_reversal}, "
                f"policy_expert_agreement={self.policy_expert_agreement} (expected {expected})"
            )


def timing_cue(corrective_reversal: bool, policy_expert_agreement: bool) -> int:
    """``+1`` if reversal (priority), ``-1`` if agreement without reversal, else ``0``."""
    if corrective_reversal:
        return 1
    return -1 if policy_expert_agreement else 0


class TimingFeedbackRule:
    """FTA's feedback rule alone: the ``(cue, c, u)`` of one completed intervention; it holds no threshold.

    What a collector needs (gamma lives in the threshold server); :class:`FeedbackGuidedThresholdAdaptation` is this
    rule plus the threshold it adapts.
    """

    def __init__(
        self,
        block_length: int = DEFAULT_BLOCK_LENGTH,
        *,
        agreement_tolerance: float = DEFAULT_AGREEMENT_TOLERANCE,
        reversal_cosine_threshold: float = DEFAULT_REVERSAL_COSINE_THRESHOLD,
        min_motion: float = DEFAULT_MIN_MOTION,
    ) -> None:
        self.block_length = positive_int("block_length", block_length)
        self.agreement_tolerance = non_negative("agreement_tolerance", agreement_tolerance)
        cos = float(reversal_cosine_threshold)
        if not -1.0 <= cos <= 1.0:
            raise ValueError(f"reversal_cosine_threshold={reversal_cosine_threshold!r} must lie in [-1, 1]")
        self.reversal_cosine_threshold = cos
        self.min_motion = non_negative("min_motion", min_motion)

    def corrective_reversal(self, previous_robot_motion: ArrayLike | None, initial_expert_motion: ArrayLike) -> bool:
        """``c``: both displacements non-negligible and ``cos(before, after) <= reversal_cosine_threshold``."""
        after = finite_array("initial_expert_motion", initial_expert_motion, ndim=1)
        if previous_robot_motion is None:
            return False
        before = finite_array("previous_robot_motion", previous_robot_motion, ndim=1, width=after.shape[0])
        nb, na = float(np.linalg.norm(before)), float(np.linalg.norm(after))
        if nb <= self.min_motion or na <= self.min_motion:
            return False
        return float(before @ after) / (nb * na) <= self.reversal_cosine_threshold

    def agreement(self, policy_actions: ArrayLike, expert_actions: ArrayLike) -> bool:
        """``u``: every paired action (rows of (T, A), 1 <= T <= block_length) within ``agreement_tolerance``."""
        expert = finite_array("expert_actions", expert_actions, ndim=2)
        policy = finite_array("policy_actions", policy_actions, ndim=2)
        if policy.shape != expert.shape:
            raise ValueError(f"policy_actions shape {policy.shape} != expert_actions shape {expert.shape}")
        if not 1 <= expert.shape[0] <= self.block_length:
            raise ValueError(
                f"got {expert.shape[0]} paired actions; the initial expert block holds 1..block_length="
                f"{self.block_length}"
            )
        return bool(np.all(np.linalg.norm(policy - expert, axis=1) <= self.agreement_tolerance))

    def timing_feedback(
        self,
        previous_robot_motion: ArrayLike | None,
        initial_expert_motion: ArrayLike,
        policy_actions: ArrayLike,
        expert_actions: ArrayLike,
    ) -> TimingFeedback:
        """Compute ``(cue, c, u)`` for one completed intervention (no threshold changes)."""
        c = self.corrective_reversal(previous_robot_motion, initial_expert_motion)
        u = self.agreement(policy_actions, expert_actions)
        return TimingFeedback(cue=timing_cue(c, u), corrective_reversal=c, policy_expert_agreement=u)


class FeedbackGuidedThresholdAdaptation(TimingFeedbackRule):
    """Sequential multiplicative threshold update ``gamma <- gamma * exp(-beta * y)``, with FTA's feedback rule.

    ``threshold`` is the current gamma; ``history`` lists every gamma, starting with the initial one. The only place
    the update is written: the threshold server holds one of these per task and replays its log through it.
    """

    def __init__(
        self,
        initial_threshold: float,
        block_length: int = DEFAULT_BLOCK_LENGTH,
        *,
        beta: float = DEFAULT_BETA,
        agreement_tolerance: float = DEFAULT_AGREEMENT_TOLERANCE,
        reversal_cosine_threshold: float = DEFAULT_REVERSAL_COSINE_THRESHOLD,
        min_motion: float = DEFAULT_MIN_MOTION,
    ) -> None:
        self.threshold = positive("initial_threshold", initial_threshold)
        super().__init__(
            block_length,
            agreement_tolerance=agreement_tolerance,
            reversal_cosine_threshold=reversal_cosine_threshold,
            min_motion=min_motion,
        )
        self.beta = positive("beta", beta)
        self.history: list[float] = [self.threshold]

    def update(self, feedback: TimingFeedback | int) -> float:
        """Apply ``gamma <- gamma * exp(-beta * y)`` and return the new gamma. Accepts a feedback or a cue."""
        cue = feedback.cue if isinstance(feedback, TimingFeedback) else int(feedback)
        if cue not in (-1, 0, 1):
            raise ValueError(f"cue={feedback!r} must be -1, 0 or +1")
        self.threshold = self.threshold * math.exp(-self.beta * cue)
        self.history.append(self.threshold)
        return self.threshold
