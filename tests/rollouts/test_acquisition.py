"""The acquisition-rule registry and the built-in rules (no simulator)."""

import math

import numpy as np
import pytest

from tdagger_dist.core import BridgePCA
from tdagger_dist.rollouts.acquisition import (
    ACQUISITION_RULES,
    Query,
    RuleContext,
    acquisition_names,
    bridge_pca_rule,
    fixed_step_rule,
    get_acquisition,
    make_rule,
    never_rule,
    register_acquisition,
)


@pytest.fixture
def gate():
    return BridgePCA(rank=2).fit(np.random.default_rng(0).normal(size=(30, 6)))


def query(step, bridge):
    return Query(step, np.zeros(9, dtype=np.float32), np.asarray(bridge, dtype=np.float64))


def test_builtin_names_in_registration_order():
    names = acquisition_names()
    assert [n for n in names if n in ("timely", "fixed_step", "never")] == ["timely", "fixed_step", "never"]
    assert names[:3] == ["timely", "fixed_step", "never"]


def test_builtin_specs():
    timely, fixed, never = (get_acquisition(n) for n in ("timely", "fixed_step", "never"))
    assert (timely.needs_gate, timely.needs_gamma, timely.can_take_over) == (True, True, True)
    assert (fixed.needs_gate, fixed.needs_gamma, fixed.can_take_over) == (False, False, True)
    assert (never.needs_gate, never.needs_gamma) == (False, False)
    assert never.can_take_over is False


def test_unknown_rule_lists_the_choices():
    with pytest.raises(ValueError, match=r"unknown acquisition rule 'nope'; choose one of \[.*'timely'.*\]") as err:
        make_rule("nope", RuleContext())
    for name in ("timely", "fixed_step", "never"):
        assert repr(name) in str(err.value)


def test_timely_needs_a_gate_and_a_threshold(gate):
    with pytest.raises(ValueError, match=r"'timely' needs a fitted gate"):
        make_rule("timely", RuleContext())
    with pytest.raises(ValueError, match=r"'timely' needs a fitted gate"):
        make_rule("timely", RuleContext(gamma=1.0))
    with pytest.raises(ValueError, match=r"'timely' needs the threshold gamma"):
        make_rule("timely", RuleContext(gate=gate))


def test_timely_fires_strictly_above_the_threshold(gate):
    z = np.array([1.0, -2.0, 0.5, 3.0, 0.0, -1.0])
    score = gate.score(z)
    assert score > 0
    at = make_rule("timely", RuleContext(gate=gate, gamma=score))
    assert at(query(0, z)) == (False, score)  # score == threshold does not fire
    below = make_rule("timely", RuleContext(gate=gate, gamma=np.nextafter(score, 0.0)))
    assert below(query(0, z)) == (True, score)
    above = make_rule("timely", RuleContext(gate=gate, gamma=score * 1.5))
    assert above(query(50, z)) == (False, score)  # the step does not matter
    assert bridge_pca_rule(gate, score)(query(3, z)) == (False, score)


def test_fixed_step_fires_at_or_after_the_takeover_step(gate):
    rule = make_rule("fixed_step", RuleContext(params={"takeover_step": 10}))
    z = np.zeros(6)
    fired = [rule(query(s, z))[0] for s in (0, 5, 9, 10, 11, 15)]
    assert fired == [False, False, False, True, True, True]
    assert all(math.isnan(rule(query(s, z))[1]) for s in (0, 10))
    default = make_rule("fixed_step", RuleContext())  # takeover_step defaults to 0
    assert default(query(0, z))[0] is True


def test_fixed_step_records_the_gate_score(gate):
    z = np.array([0.3, 1.0, -2.0, 0.0, 4.0, 1.0])
    rule = make_rule("fixed_step", RuleContext(gate=gate, params={"takeover_step": 5}))
    assert rule(query(0, z)) == (False, gate.score(z))
    assert rule(query(5, z)) == (True, gate.score(z))
    fire, score = fixed_step_rule(5)(query(5, z))
    assert fire is True and math.isnan(score)


@pytest.mark.parametrize("bad", [-1, True, False, 2.0, "3", None])
def test_fixed_step_rejects_bad_steps(bad):
    with pytest.raises(ValueError, match=r"takeover_step=.* must be an integer >= 0"):
        fixed_step_rule(bad)


def test_never_never_fires():
    rule = make_rule("never", RuleContext())
    for s in (0, 10, 10**6):
        fire, score = rule(query(s, np.zeros(6)))
        assert fire is False and math.isnan(score)
    assert never_rule()(query(0, np.zeros(6)))[0] is False


def test_registering_a_duplicate_name_raises():
    before = dict(ACQUISITION_RULES)
    with pytest.raises(ValueError, match=r"acquisition rule 'timely' is already registered"):
        register_acquisition("timely", needs_gate=False, needs_gamma=False)(lambda context: never_rule())
    assert before == ACQUISITION_RULES  # the original spec is kept


def test_register_a_new_rule_then_remove_it():
    name = "_test_every_other"
    try:

        @register_acquisition(name, needs_gate=False, needs_gamma=True)
        def _factory(context):
            return lambda q: (q.step % 2 == 1, float(context.gamma))

        assert acquisition_names()[-1] == name
        with pytest.raises(ValueError, match="needs the threshold"):
            make_rule(name, RuleContext())
        rule = make_rule(name, RuleContext(gamma=2.5))
        assert rule(query(1, np.zeros(6))) == (True, 2.5) and rule(query(2, np.zeros(6))) == (False, 2.5)
    finally:
        ACQUISITION_RULES.pop(name, None)
    assert name not in acquisition_names()
