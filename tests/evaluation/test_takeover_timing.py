"""Takeover timing over seeds (evaluation.takeover_timing): per-seed means, the share at step 0, benches compared."""

import math

import pytest

from tdagger_dist.evaluation.takeover_timing import compare_timing, takeover_steps, takeover_timing, timing_table


def _row(seed, steps, rule="timely", budget=100, takeovers=None, episodes=10, task="PickCube-Yaw", part="sweep"):
    steps = list(steps)
    return {"task": task, "seed": seed, "rule": rule, "budget": budget, "part": part, "episodes": episodes,
            "takeovers": len(steps) if takeovers is None else takeovers,
            "takeover_steps": " ".join(map(str, steps))}  # fmt: skip


STATE = [_row(s, [0, 0, 0]) for s in range(5)]
CAMERA = [_row(0, [10, 20]), _row(1, [0, 30], takeovers=3), _row(2, [12]), _row(3, []), _row(4, [8, 8, 14])]


def test_per_seed_means_the_share_at_step_0_and_seeds_without_a_correction():
    (t,) = takeover_timing(CAMERA + [_row(0, [5], task="StackCube-Green-Late")], "PickCube-Yaw")
    assert t.per_seed == {0: 15.0, 1: 15.0, 2: 12.0, 4: 10.0}  # seed 3 retained nothing: no takeover step
    assert (t.seeds, t.episodes, t.takeovers, t.corrections) == (4, 50, 9, 8)
    assert t.at_first_query == pytest.approx(1 / 8)
    assert t.step.mean == pytest.approx(13.0) and t.step.low <= 13.0 <= t.step.high and t.step.n == 4
    # a cell listed in two parts (sweep and table) is one result
    (again,) = takeover_timing(CAMERA + [_row(0, [10, 20], part="table")], "PickCube-Yaw")
    assert again.per_seed == t.per_seed


def test_a_camera_gate_that_lets_the_policy_act_differs_from_one_that_fires_at_once():
    (state,), (camera,) = takeover_timing(STATE, "PickCube-Yaw"), takeover_timing(CAMERA, "PickCube-Yaw")
    assert state.at_first_query == 1.0 and state.step.mean == state.step.low == state.step.high == 0.0
    p = compare_timing(camera, state)
    assert p == pytest.approx(2 / 126)  # 4 seeds all above 5 all at 0: the most extreme of C(9, 4) splits, twice
    assert compare_timing(state, state) == 1.0  # nothing to rank
    empty = takeover_timing([_row(0, [])], "PickCube-Yaw")[0]
    assert math.isnan(compare_timing(empty, state))
    one = takeover_timing([_row(0, [10, 20])], "PickCube-Yaw")[0]
    assert math.isnan(compare_timing(one, state))  # one seed: no test
    assert "(+15.0; 1 and 5 seeds), no test (a side has one seed)" in timing_table(
        {"state": STATE, "camera": [_row(0, [10, 20])]}, "PickCube-Yaw", rules=["timely"]
    )
    text = timing_table({"state": STATE, "camera": CAMERA}, "PickCube-Yaw", rules=["timely"])
    assert "| camera | timely | 100 | 4 | 9 / 50 | 8 | 12 % | 13.0 [" in text
    assert "- timely, B = 100: camera 13.0 against 0.0 steps (+13.0; 4 and 5 seeds), p = 0.0159" in text
    other = timing_table({"state": STATE, "camera": [_row(0, [4], budget=200)]}, "PickCube-Yaw")
    assert "no (rule, budget) with takeovers in both `state` and another bench" in other


def test_a_malformed_takeover_steps_cell_is_refused_with_the_value():
    assert takeover_steps({"takeover_steps": ""}) == [] and takeover_steps({"takeover_steps": "3 4"}) == [3, 4]
    with pytest.raises(ValueError, match=r"takeover_steps='3;4' must be space-separated integers"):
        takeover_steps({"takeover_steps": "3;4"})
