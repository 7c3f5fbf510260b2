import math

import numpy as np
import pytest

from tdagger_dist.core import FeedbackGuidedThresholdAdaptation, TimingFeedback, TimingFeedbackRule, timing_cue
from tdagger_dist.core.fta import (
    DEFAULT_AGREEMENT_TOLERANCE,
    DEFAULT_BETA,
    DEFAULT_BLOCK_LENGTH,
    DEFAULT_MIN_MOTION,
    DEFAULT_REVERSAL_COSINE_THRESHOLD,
    DEFAULT_TOLERANCE_QUANTILE,
)


def make(**kw):
    return FeedbackGuidedThresholdAdaptation(2.0, 5, **kw)


FWD, BACK, SIDE = np.array([0.05, 0, 0]), np.array([-0.04, 0, 0]), np.array([0, 0.05, 0])
ACTS = np.zeros((5, 7))


def test_cue_priority_when_reversal_and_agreement_both_hold():
    fb = make().timing_feedback(FWD, BACK, ACTS, ACTS + 0.01)
    assert fb == TimingFeedback(cue=1, corrective_reversal=True, policy_expert_agreement=True)


def test_agreement_without_reversal_postpones():
    fb = make().timing_feedback(FWD, SIDE, ACTS, ACTS)
    assert (fb.cue, fb.corrective_reversal, fb.policy_expert_agreement) == (-1, False, True)


def test_neither_keeps():
    fb = make().timing_feedback(FWD, SIDE, ACTS, ACTS + 1.0)
    assert (fb.cue, fb.corrective_reversal, fb.policy_expert_agreement) == (0, False, False)


def test_first_query_takeover_has_no_reversal():
    assert make().timing_feedback(None, BACK, ACTS, ACTS + 1).cue == 0


def test_reversal_cosine_boundary_is_inclusive():
    fta = make(reversal_cosine_threshold=-0.6)
    before = np.array([5.0, 0.0, 0.0])
    assert fta.corrective_reversal(before, np.array([-3.0, 4.0, 0.0])) is True  # cos = -15/25 = -0.6 exactly
    assert fta.corrective_reversal(before, np.array([-2.9, 4.0, 0.0])) is False
    assert fta.corrective_reversal(before, np.array([-3.1, 4.0, 0.0])) is True


def test_negligible_motion_is_not_a_reversal():
    fta = make(min_motion=1e-3)
    assert fta.corrective_reversal(FWD, np.array([-5e-4, 0, 0])) is False
    assert fta.corrective_reversal(np.array([5e-4, 0, 0]), BACK) is False


def test_agreement_tolerance_boundary_is_inclusive():
    fta = make(agreement_tolerance=0.05)
    expert = np.zeros((5, 2))
    policy = expert.copy()
    policy[:, 0] = 0.05
    assert fta.agreement(policy, expert) is True
    policy[3, 0] = 0.0501
    assert fta.agreement(policy, expert) is False


def test_zero_cue_leaves_threshold_unchanged():
    fta = make()
    assert fta.update(0) == 2.0
    assert fta.update(TimingFeedback(0, False, False)) == 2.0
    assert fta.history == [2.0, 2.0, 2.0]


def test_update_is_multiplicative_exponential():
    fta = make(beta=0.1)
    assert fta.update(1) == pytest.approx(2.0 * math.exp(-0.1))
    assert fta.update(-1) == pytest.approx(2.0)
    fta.update(-1)
    fta.update(-1)
    assert fta.threshold == pytest.approx(2.0 * math.exp(0.2))
    assert len(fta.history) == 5


def test_timing_cue_table():
    assert [timing_cue(c, u) for c, u in [(True, True), (True, False), (False, True), (False, False)]] == [
        1,
        1,
        -1,
        0,
    ]


def test_inconsistent_feedback_rejected():
    with pytest.raises(ValueError, match="inconsistent"):
        TimingFeedback(cue=-1, corrective_reversal=True, policy_expert_agreement=True)
    with pytest.raises(ValueError, match="cue=2"):
        TimingFeedback(cue=2, corrective_reversal=False, policy_expert_agreement=False)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"initial_threshold": 0.0}, r"initial_threshold=0.0 must be finite and > 0"),
        ({"initial_threshold": float("nan")}, r"initial_threshold=nan"),
        ({"block_length": 0}, r"block_length=0 must be an integer >= 1"),
        ({"beta": 0.0}, r"beta=0.0 must be finite and > 0"),
        ({"beta": -0.1}, r"beta=-0.1"),
        ({"agreement_tolerance": -1}, r"agreement_tolerance=-1 must be finite and >= 0"),
        ({"reversal_cosine_threshold": -1.5}, r"reversal_cosine_threshold=-1.5 must lie in \[-1, 1\]"),
    ],
)
def test_constructor_errors(kwargs, match):
    args = {"initial_threshold": 1.0, "block_length": 5, **kwargs}
    with pytest.raises(ValueError, match=match):
        FeedbackGuidedThresholdAdaptation(args.pop("initial_threshold"), args.pop("block_length"), **args)


def test_feedback_input_errors():
    fta = make()
    with pytest.raises(ValueError, match=r"got 6 paired actions; .* 1..block_length=5"):
        fta.agreement(np.zeros((6, 7)), np.zeros((6, 7)))
    with pytest.raises(ValueError, match=r"got 0 paired actions"):
        fta.agreement(np.zeros((0, 7)), np.zeros((0, 7)))
    with pytest.raises(ValueError, match=r"policy_actions shape \(5, 6\) != expert_actions shape \(5, 7\)"):
        fta.agreement(np.zeros((5, 6)), np.zeros((5, 7)))
    with pytest.raises(ValueError, match=r"expert_actions must be finite, found nan"):
        fta.agreement(np.zeros((5, 7)), np.full((5, 7), np.nan))
    with pytest.raises(ValueError, match=r"previous_robot_motion must have last dimension 3"):
        fta.corrective_reversal(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match=r"initial_expert_motion must be finite"):
        fta.corrective_reversal(np.zeros(3), [np.inf, 0, 0])
    with pytest.raises(ValueError, match=r"cue=3 must be -1, 0 or \+1"):
        fta.update(3)


def test_sequential_updates_reproduce_paper_recursion():
    fta = make(beta=0.05)
    cues = [1, -1, -1, 0, 1, 1, -1]
    for y in cues:
        fta.update(y)
    assert fta.threshold == pytest.approx(2.0 * math.exp(-0.05 * sum(cues)))


def test_reference_defaults():
    assert (DEFAULT_BETA, DEFAULT_BLOCK_LENGTH, DEFAULT_AGREEMENT_TOLERANCE, DEFAULT_REVERSAL_COSINE_THRESHOLD) == (
        0.05,
        5,
        0.05,
        -0.5,
    )
    assert DEFAULT_MIN_MOTION == 1e-3 and DEFAULT_TOLERANCE_QUANTILE == 0.9
    fta = FeedbackGuidedThresholdAdaptation(1.0)
    assert fta.threshold == 1.0 and fta.history == [1.0]
    assert fta.beta == 0.05
    assert fta.block_length == 5
    assert fta.agreement_tolerance == 0.05
    assert fta.reversal_cosine_threshold == -0.5
    assert fta.min_motion == 1e-3
    assert fta.update(1) == pytest.approx(math.exp(-0.05))


def test_default_agreement_tolerance_is_inclusive():
    fta = FeedbackGuidedThresholdAdaptation(1.0)
    expert = np.zeros((1, 7))
    at = expert.copy()
    at[0, 2] = 0.05  # L2 distance exactly 0.05 == tolerance
    assert fta.agreement(at, expert) is True
    above = expert.copy()
    above[0, 2] = np.nextafter(0.05, 1.0)  # the next float above the tolerance
    assert fta.agreement(above, expert) is False
    # one pair out of a full block above tolerance breaks agreement
    block = np.zeros((5, 7))
    block[:, 0] = 0.05
    assert fta.agreement(block, np.zeros((5, 7))) is True
    block[4, 0] = np.nextafter(0.05, 1.0)
    assert fta.agreement(block, np.zeros((5, 7))) is False


def test_default_reversal_cosine_is_inclusive():
    fta = FeedbackGuidedThresholdAdaptation(1.0)
    before = np.array([1.0, 1.0, 0.0])
    # cos = -3 / (sqrt(2) * sqrt(18)) = -3 / 6 = -0.5 exactly (also in floating point)
    exact = np.array([-3.0, 0.0, 3.0])
    assert float(before @ exact) / (np.linalg.norm(before) * np.linalg.norm(exact)) == -0.5
    assert fta.corrective_reversal(before, exact) is True
    assert fta.corrective_reversal(before, np.array([-3.0, 0.01, 3.0])) is False  # cos slightly above -0.5
    assert fta.corrective_reversal(before, np.array([-3.0, -0.01, 3.0])) is True  # slightly below
    fb = fta.timing_feedback(before, exact, np.zeros((5, 7)), np.ones((5, 7)))
    assert (fb.cue, fb.corrective_reversal, fb.policy_expert_agreement) == (1, True, False)


def test_the_feedback_rule_needs_no_threshold_and_is_ftas():
    rule = TimingFeedbackRule(5, agreement_tolerance=0.05)
    assert not hasattr(rule, "threshold") and not hasattr(rule, "update")
    for before, after, expert in ((FWD, BACK, ACTS + 0.01), (FWD, SIDE, ACTS), (None, BACK, ACTS + 1)):
        assert rule.timing_feedback(before, after, ACTS, expert) == make().timing_feedback(before, after, ACTS, expert)
    with pytest.raises(ValueError, match=r"block_length=0 must be an integer >= 1"):
        TimingFeedbackRule(0)
