import numpy as np
import pytest

from tdagger_dist.core.budget import (
    BudgetDecision,
    BudgetLedger,
    BudgetPolicy,
    DecisionStatus,
    WasteReason,
)

S = DecisionStatus
W = WasteReason


def test_truncate_fills_budget_exactly():
    led = BudgetLedger(10)  # default policy: truncate
    assert led.policy is BudgetPolicy.TRUNCATE
    d1 = led.decide("e1", 4, True)
    d2 = led.decide("e2", 3, True)
    d3 = led.decide("e3", 5, True)  # crosses B: 3 kept, 2 tail wasted
    d4 = led.decide("e4", 2, True)  # full
    d5 = led.decide("e5", 6, False)  # failed
    assert (d1.status, d1.retain_steps) == (S.COMMITTED, 4)
    assert (d2.status, d2.retain_steps) == (S.COMMITTED, 3)
    assert (d3.status, d3.retain_steps, d3.wasted, d3.waste_reason) == (S.TRUNCATED, 3, 2, W.TRUNCATED_TAIL)
    assert (d4.status, d4.wasted, d4.waste_reason) == (S.REJECTED_BUDGET_FULL, 2, W.BUDGET_FULL)
    assert (d5.status, d5.wasted, d5.waste_reason) == (S.REJECTED_FAILED, 6, W.FAILED)
    assert led.retained == 10 and led.is_full and led.remaining == 0
    assert led.spent == 20 and led.wasted == 10
    assert led.wasted_by_reason == {W.FAILED: 6, W.BUDGET_FULL: 2, W.TRUNCATED_TAIL: 2, W.DROPPED: 0}
    assert led.spent == led.retained + led.wasted
    assert (led.retained_complete, led.retained_truncated) == (4 + 3, 3)  # e3's cut suffix


def test_retained_splits_into_complete_and_truncated():
    led = BudgetLedger(10)
    assert (led.retained_complete, led.retained_truncated) == (0, 0)
    led.decide("a", 6, True)  # committed 6
    led.decide("f", 9, False)  # failed: nothing retained
    assert (led.retained, led.retained_complete, led.retained_truncated) == (6, 6, 0)
    led.decide("b", 7, True)  # 4 fit: truncated
    led.decide("c", 1, True)  # full
    assert (led.retained, led.retained_complete, led.retained_truncated) == (10, 6, 4)
    summary = led.summary()
    assert (summary["retained"], summary["retained_complete"], summary["retained_truncated"]) == (10, 6, 4)
    assert set(summary) == {
        "budget",
        "policy",
        "retained",
        "retained_complete",
        "retained_truncated",
        "spent",
        "wasted",
        "remaining",
        "is_full",
        "wasted_by_reason",
        "n_by_status",
    }
    copy = led.copy()
    assert (copy.retained_complete, copy.retained_truncated) == (6, 4)
    # drop never truncates: everything retained is complete
    drop = BudgetLedger(10, "drop")
    for key, n in [("a", 6), ("b", 7), ("c", 4)]:
        drop.decide(key, n, True)
    assert (drop.retained, drop.retained_complete, drop.retained_truncated) == (10, 10, 0)


def test_from_decisions_recomputes_the_retained_split():
    led = BudgetLedger(12)
    sizes = [(5, True), (3, False), (4, True), (6, True), (2, True)]  # 5 + 4 committed, 3 of 6 truncated, full
    decisions = [led.decide(f"e{i}", n, ok) for i, (n, ok) in enumerate(sizes)]
    rebuilt = BudgetLedger.from_decisions(12, "truncate", [BudgetDecision.from_dict(d.to_dict()) for d in decisions])
    assert (rebuilt.retained, rebuilt.retained_complete, rebuilt.retained_truncated) == (12, 9, 3)
    assert rebuilt == led


@pytest.mark.parametrize("policy", ["truncate", "drop"])
def test_retained_split_invariants_over_random_streams(policy):
    rng = np.random.default_rng(0)
    for trial in range(200):
        led = BudgetLedger(int(rng.integers(0, 40)), policy)
        for i in range(int(rng.integers(0, 15))):
            led.decide(f"t{trial}e{i}", int(rng.integers(1, 12)), bool(rng.random() < 0.8))
            assert led.retained == led.retained_complete + led.retained_truncated
            assert led.spent == led.retained + led.wasted and led.retained <= led.budget
            if led.retained_truncated:  # a truncated suffix always leaves a wasted tail
                assert led.wasted_by_reason[W.TRUNCATED_TAIL] > 0
            assert led.n_by_status[S.TRUNCATED] <= 1  # the budget is full right after a truncation
            assert (led.retained_truncated > 0) == (led.n_by_status[S.TRUNCATED] == 1)
        if policy == "drop":
            assert led.retained_truncated == 0


def test_drop_keeps_accepting_suffixes_that_fit():
    led = BudgetLedger(10, "drop")
    assert led.decide("a", 4, True).status is S.COMMITTED
    d = led.decide("b", 8, True)  # does not fit the remaining 6: dropped whole
    assert (d.status, d.retain_steps, d.wasted, d.waste_reason) == (S.REJECTED_BUDGET_FULL, 0, 8, W.DROPPED)
    assert not led.is_full and led.remaining == 6
    assert led.decide("c", 6, True).status is S.COMMITTED  # fits exactly
    assert led.is_full
    assert led.decide("d", 1, True).waste_reason is W.BUDGET_FULL
    assert (led.retained, led.spent, led.wasted) == (10, 19, 9)
    assert led.wasted_by_reason[W.DROPPED] == 8 and led.wasted_by_reason[W.BUDGET_FULL] == 1


def test_exact_fit_is_committed_not_truncated():
    led = BudgetLedger(5)
    assert led.decide("a", 5, True).status is S.COMMITTED
    assert led.is_full


def test_failed_counts_as_failed_even_when_full():
    led = BudgetLedger(1)
    led.decide("a", 1, True)
    assert led.decide("b", 3, False).waste_reason is W.FAILED


def test_duplicate_is_a_no_op():
    led = BudgetLedger(10)
    led.decide("a", 4, True)
    before = led.summary()
    d = led.decide("a", 4, True)
    assert (d.status, d.retain_steps, d.wasted) == (S.DUPLICATE, 0, 0)
    assert led.summary() == before
    # a failed episode's id is also spent: re-sending it is a duplicate, not a second waste
    led.decide("f", 2, False)
    assert led.decide("f", 2, True).status is S.DUPLICATE
    assert led.spent == 6


def test_zero_budget_rejects_everything():
    led = BudgetLedger(0)
    assert led.is_full
    assert led.decide("a", 3, True).status is S.REJECTED_BUDGET_FULL


def test_propose_does_not_record():
    led = BudgetLedger(10)
    d = led.propose("a", 4, True)
    assert led.spent == 0 and "a" not in led
    led.apply(d)
    assert led.retained == 4 and "a" in led


def test_rebuild_from_decisions_equals_original():
    led = BudgetLedger(9, "truncate")
    decisions = [led.decide(f"e{i}", n, ok) for i, (n, ok) in enumerate([(4, True), (2, False), (7, True), (1, True)])]
    rebuilt = BudgetLedger.from_decisions(9, "truncate", [BudgetDecision.from_dict(d.to_dict()) for d in decisions])
    assert rebuilt == led
    assert rebuilt.summary() == led.summary()
    copy = led.copy()
    copy.decide("x", 1, False)
    assert copy != led


def test_apply_rejects_inconsistent_history():
    led = BudgetLedger(5)
    led.apply(BudgetDecision("a", S.COMMITTED, 4, 4, 0, None))
    with pytest.raises(ValueError, match="retain_steps=3 of 'b' exceeds the remaining budget 1"):
        led.apply(BudgetDecision("b", S.COMMITTED, 3, 3, 0, None))
    with pytest.raises(ValueError, match="episode_key='a' was already decided"):
        led.apply(BudgetDecision("a", S.REJECTED_FAILED, 4, 0, 4, W.FAILED))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("a", S.COMMITTED, 4, 3, 0, None), "retain_steps=3 \\+ wasted=0 must equal n_expert_actions=4"),
        (("a", S.TRUNCATED, 4, 3, 1, W.FAILED), "cannot have waste_reason='failed'"),
        (("a", S.COMMITTED, 4, 0, 4, W.BUDGET_FULL), "cannot have waste_reason"),
        (("a", S.REJECTED_FAILED, 4, 4, 0, None), "cannot have waste_reason=None|inconsistent"),
        (("a", S.DUPLICATE, 4, 1, 0, None), "a duplicate counts nothing"),
        (("a", S.COMMITTED, -1, 0, 0, None), "n_expert_actions=-1"),
    ],
)
def test_decision_invariants(args, message):
    with pytest.raises(ValueError, match=message):
        BudgetDecision(*args)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"budget": -1}, "budget=-1 must be an integer >= 0"),
        ({"budget": 2.5}, "budget=2.5"),
        ({"budget": 3, "policy": "keep"}, "policy='keep' must be one of \\['truncate', 'drop'\\]"),
    ],
)
def test_ledger_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        BudgetLedger(**kwargs)


def test_decide_validation():
    led = BudgetLedger(3)
    with pytest.raises(ValueError, match="n_expert_actions=0 must be an integer >= 1"):
        led.decide("a", 0, True)
    with pytest.raises(ValueError, match="episode_key=''"):
        led.decide("", 1, True)
