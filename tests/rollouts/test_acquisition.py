"""The acquisition-rule registry and the built-in rules (no simulator)."""

import math

import numpy as np
import pytest

from tdagger_dist.core import BridgePCA
from tdagger_dist.rollouts.acquisition import (
    ACQUISITION_RULES,
    DIFF_DAGGER_NOISE_SEED,
    Milestone,
    Query,
    RuleContext,
    acquisition_names,
    bridge_pca_rule,
    diff_dagger_rule,
    fixed_step_rule,
    get_acquisition,
    make_rule,
    make_scorer,
    milestone_rule,
    never_rule,
    offline_bc_rule,
    register_acquisition,
    resolve_milestone,
)


@pytest.fixture
def gate():
    return BridgePCA(rank=2).fit(np.random.default_rng(0).normal(size=(30, 6)))


def query(step, bridge=(0.0,) * 6, progress=frozenset(), obs=None):
    obs = np.zeros(9, dtype=np.float32) if obs is None else np.asarray(obs, dtype=np.float32)
    chunk = np.zeros((10, 7), dtype=np.float32)
    return Query(step, obs, np.asarray(bridge, dtype=np.float64), chunk, frozenset(progress))


def test_builtin_names_in_registration_order():
    names = acquisition_names()
    assert [n for n in names if n in ("timely", "fixed_step", "never")] == ["timely", "fixed_step", "never"]
    assert names[:4] == ["timely", "timely_t", "fixed_step", "never"]


def test_builtin_specs():
    timely, fixed, never = (get_acquisition(n) for n in ("timely", "fixed_step", "never"))
    assert (timely.needs_gate, timely.needs_gamma, timely.can_take_over) == (True, True, True)
    assert (fixed.needs_gate, fixed.needs_gamma, fixed.can_take_over) == (False, False, True)
    assert (never.needs_gate, never.needs_gamma) == (False, False)
    assert never.can_take_over is False
    assert (timely.uses_fta, fixed.uses_fta, never.uses_fta) == (True, False, False)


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


# -- registry flags ------------------------------------------------------------------------------------------
BASELINES = ("offline_bc", "milestone", "diff_dagger")


def test_baselines_are_registered_after_the_builtins():
    assert acquisition_names()[:7] == ["timely", "timely_t", "fixed_step", "never", *BASELINES]


def test_only_the_timely_rules_use_fta_and_only_diff_dagger_calibrates():
    assert [n for n in acquisition_names() if get_acquisition(n).uses_fta] == ["timely", "timely_t"]
    assert [n for n in acquisition_names() if get_acquisition(n).needs_profile] == ["timely_t"]
    assert [n for n in acquisition_names() if get_acquisition(n).calibrates] == ["diff_dagger"]
    diff = get_acquisition("diff_dagger")
    assert diff.scorer is not None and diff.needs_policy and not diff.needs_gate and not diff.needs_gamma
    assert get_acquisition("milestone").needs_milestone and not get_acquisition("offline_bc").needs_milestone
    for name in BASELINES:
        spec = get_acquisition(name)
        assert spec.can_take_over and not spec.needs_gate and not spec.needs_gamma
        assert spec.calibrates == (spec.scorer is not None)


# -- offline_bc ----------------------------------------------------------------------------------------------
def test_offline_bc_takes_over_at_step_0(gate):
    rule = make_rule("offline_bc", RuleContext())
    fire, score = rule(query(0))
    assert fire is True and math.isnan(score)
    z = np.array([0.3, 1.0, -2.0, 0.0, 4.0, 1.0])
    assert offline_bc_rule(gate)(query(0, z)) == (True, gate.score(z))  # the gate's score when one is installed


# -- milestone -----------------------------------------------------------------------------------------------
def test_milestone_fires_at_its_step_not_before():
    rule = make_rule("milestone", RuleContext(milestone=Milestone("grasp", 30)))
    fired = [rule(query(s))[0] for s in (0, 25, 29, 30, 35)]
    assert fired == [False, False, False, True, True]
    assert math.isnan(rule(query(30))[1])


def test_milestone_does_not_fire_once_the_stage_was_reached():
    rule = milestone_rule(Milestone("grasp", 30))
    fire, score = rule(query(30, progress={"grasp"}))
    assert fire is False and math.isnan(score)
    assert rule(query(60, progress={"reach", "grasp"}))[0] is False
    assert rule(query(30, progress={"reach"}))[0] is True  # another stage does not count
    assert rule(query(0, progress=set()))[0] is False


def test_milestone_params_override_the_tasks():
    task = Milestone("grasp", 30)
    step_only = make_rule("milestone", RuleContext(milestone=task, params={"milestone_step": 10}))
    assert [step_only(query(s))[0] for s in (9, 10)] == [False, True]
    assert step_only(query(10, progress={"grasp"}))[0] is False
    stage_only = make_rule("milestone", RuleContext(milestone=task, params={"milestone_stage": "lift"}))
    assert stage_only(query(30, progress={"grasp"}))[0] is True  # "lift" was not reached
    assert stage_only(query(29))[0] is False
    both = {"milestone_stage": "lift", "milestone_step": 5}
    assert resolve_milestone("milestone", both, None) == Milestone("lift", 5)  # the task needs none then
    nones = {"milestone_stage": None, "milestone_step": None}  # what the config passes by default
    assert resolve_milestone("milestone", nones, task) == task


def test_milestone_needs_one():
    with pytest.raises(ValueError, match=r"acquisition rule 'milestone' needs a milestone: the task defines none"):
        make_rule("milestone", RuleContext())
    with pytest.raises(ValueError, match=r"'milestone' needs a milestone.*milestone_step=None"):
        make_rule("milestone", RuleContext(params={"milestone_stage": "grasp"}))


def test_milestone_reads_a_duck_typed_task_milestone():
    class TaskMilestone:  # the shape of TaskSpec.milestone
        stage, by_step = "grasp", 12

    rule = make_rule("milestone", RuleContext(milestone=TaskMilestone()))
    assert [rule(query(s))[0] for s in (11, 12)] == [False, True]


# -- diff_dagger ---------------------------------------------------------------------------------------------
class ScriptedPolicy:
    """A stand-in runner whose denoising loss is ``obs[0]`` (so each query scripts its score)."""

    def __init__(self):
        self.calls = []

    def denoising_loss(self, obs, actions, *, rng_seed=0):
        self.calls.append((np.asarray(obs).shape, np.asarray(actions).shape, rng_seed))
        return np.float32(obs[0])


def scored(step, loss):
    return query(step, obs=[loss] + [0.0] * 8)


def test_diff_dagger_fires_on_the_second_consecutive_exceedance():
    policy = ScriptedPolicy()
    rule = make_rule("diff_dagger", RuleContext(policy=policy, threshold=1.0))  # patience defaults to 2
    assert rule(scored(0, 0.5)) == (False, 0.5)
    assert rule(scored(5, 1.5)) == (False, 1.5)
    assert rule(scored(10, 2.0)) == (True, 2.0)
    assert policy.calls[0] == ((9,), (10, 7), DIFF_DAGGER_NOISE_SEED)  # the query's obs and chunk, a fixed seed


def test_diff_dagger_is_strict_and_a_low_score_resets_the_count():
    rule = make_rule("diff_dagger", RuleContext(policy=ScriptedPolicy(), threshold=1.0))
    fired = [rule(scored(5 * i, s))[0] for i, s in enumerate([1.0, 1.0, 1.5, 1.0, 1.5, 3.0, 0.2])]
    # 1.0 == threshold never counts; 1.5 then 1.0 resets; 1.5, 3.0 fire; a low score resets again
    assert fired == [False, False, False, False, False, True, False]


def test_diff_dagger_patience_from_params():
    one = make_rule("diff_dagger", RuleContext(policy=ScriptedPolicy(), threshold=1.0, params={"patience": 1}))
    assert one(scored(0, 1.01))[0] is True
    three = diff_dagger_rule(make_scorer("diff_dagger", RuleContext(policy=ScriptedPolicy())), 1.0, patience=3)
    assert [three(scored(s, 2.0))[0] for s in (0, 5, 10)] == [False, False, True]


def test_diff_dagger_scorer_is_the_denoising_loss():
    scorer = make_scorer("diff_dagger", RuleContext(policy=ScriptedPolicy()))
    assert scorer(scored(0, 0.25)) == 0.25
    with pytest.raises(ValueError, match=r"diff_dagger: the denoising loss at step 3 is nan"):
        scorer(scored(3, float("nan")))
    with pytest.raises(ValueError, match=r"'timely' calibrates nothing"):
        make_scorer("timely", RuleContext())
    with pytest.raises(ValueError, match=r"'diff_dagger' needs the policy to score"):
        make_scorer("diff_dagger", RuleContext())


def test_diff_dagger_scores_a_camera_policy_on_the_frame_it_saw():
    from dataclasses import replace

    class CameraPolicy(ScriptedPolicy):
        def denoising_loss(self, obs, actions, *, rng_seed=0, image=None):
            self.calls.append(image)
            return np.float32(obs[0])

    policy = CameraPolicy()
    frame = np.full((8, 8, 3), 7, np.uint8)
    scorer = make_scorer("diff_dagger", RuleContext(policy=policy))
    assert scorer(replace(scored(0, 0.5), image=frame)) == 0.5
    assert policy.calls[0] is frame
    scorer(scored(5, 0.5))  # a state query passes no image at all (a state policy takes none)
    assert policy.calls[1] is None


def test_diff_dagger_needs_a_policy_and_a_threshold():
    with pytest.raises(ValueError, match=r"acquisition rule 'diff_dagger' needs the policy"):
        make_rule("diff_dagger", RuleContext(threshold=1.0))
    with pytest.raises(ValueError, match=r"acquisition rule 'diff_dagger' needs its calibrated threshold"):
        make_rule("diff_dagger", RuleContext(policy=ScriptedPolicy()))
    with pytest.raises(ValueError, match=r"threshold=inf must be a finite number"):
        make_rule("diff_dagger", RuleContext(policy=ScriptedPolicy(), threshold=float("inf")))
    with pytest.raises(ValueError, match=r"patience=0 must be an integer >= 1"):
        make_rule("diff_dagger", RuleContext(policy=ScriptedPolicy(), threshold=1.0, params={"patience": 0}))


# -- timely_t ------------------------------------------------------------------------------------------------
def test_timely_t_compares_the_kth_query_with_gamma_times_the_kth_profile_value(gate):
    from tdagger_dist.core.time_threshold import TimeIndexedThreshold

    z = np.array([1.0, -2.0, 0.5, 3.0, 0.0, -1.0])
    s = gate.score(z)
    profile = TimeIndexedThreshold.of([s / 2, s, 2 * s])  # gamma = 1.5: thresholds 0.75 s, 1.5 s, 3 s, 3 s, ...
    with pytest.raises(ValueError, match=r"'timely_t' needs its per-query threshold profile"):
        make_rule("timely_t", RuleContext(gate=gate, gamma=1.5))
    rule = make_rule("timely_t", RuleContext(gate=gate, gamma=1.5, profile=profile))
    # the index is the query count of the episode, not the env step; the score recorded is the raw one
    assert [rule(query(step, z)) for step in (0, 5, 10, 15)] == [(True, s), (False, s), (False, s), (False, s)]
    at = make_rule("timely_t", RuleContext(gate=gate, gamma=2.0, profile=profile))
    assert at(query(0, z)) == (False, s)  # s == 2.0 * s / 2: strict, not above
    fresh = make_rule("timely_t", RuleContext(gate=gate, gamma=1.5, profile=profile))
    assert fresh(query(0, z)) == (True, s)  # a new episode starts at index 0 again
