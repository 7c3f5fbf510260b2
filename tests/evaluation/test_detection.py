"""Detection metrics on hand-made scores: windows, reference rows, delays, the traps they close."""

import numpy as np
import pytest

from tdagger_dist.evaluation.detection import (
    IS_OOD,
    LENGTH_ONLY,
    RANDOM,
    auprc_against_window,
    default_window,
    detection_delay,
    detection_metrics,
    false_alarm_rate,
    reference_scores,
    window_scores,
)


def test_window_score_is_the_max_of_the_first_w_queries_and_needs_them_all():
    assert window_scores([np.array([1.0, 3.0, 2.0, 9.0]), np.array([0.5, 0.1, 0.2, 0.0])], 3).tolist() == [3.0, 0.5]
    with pytest.raises(ValueError, match="fewer than window=3"):
        window_scores([np.array([1.0, 2.0])], 3)
    with pytest.raises(ValueError, match="window=0"):
        window_scores([np.array([1.0])], 0)


def test_default_window_ends_before_the_earliest_calibration_success():
    steps = [np.arange(0, 100, 5), np.arange(0, 100, 5)]
    # earliest success at step 28: queries at 0, 5, ..., 25 precede it (6 of them); the other succeeds at 60
    assert default_window(steps, [60, 28]) == 6
    assert default_window(steps, [25, 60]) == 5  # the query at step 25 sees the state after 25 actions: too late
    with pytest.raises(ValueError, match="successful rollouts"):
        default_window(steps, [28, -1])
    with pytest.raises(ValueError, match="precedes every query"):
        default_window(steps, [0, 60])


def test_a_perfect_separator_scores_one_and_a_reversed_one_scores_the_floor():
    failed = np.array([True, True, False, False, False])
    conditions = ["ood", "ood", "ood", "id", "id"]
    d = detection_metrics(failed, np.array([0.9, 0.8, 0.2, 0.1, 0.3]), conditions)
    assert (d.auprc, d.auroc, d.n_id, d.n_ood, d.failures) == (1.0, 1.0, 2, 3, 2)
    assert d.chance == pytest.approx(0.4)
    worst = detection_metrics(failed, np.array([0.1, 0.2, 0.8, 0.9, 0.7]), conditions)
    assert worst.auroc == 0.0 and worst.auprc < 0.5
    with pytest.raises(ValueError, match="both outcomes"):
        detection_metrics(np.array([True, True]), np.array([0.1, 0.2]), ["id", "ood"])


def test_length_alone_separates_failures_when_episodes_stop_on_success():
    # the trap: successes stop early (length = first success step), failures run to the horizon of 100
    failed = np.array([False, False, False, True, True, False])
    conditions = ["id", "id", "ood", "ood", "ood", "ood"]
    stop_lengths = np.where(failed, 100, np.array([40, 55, 70, 0, 0, 62]))
    refs = reference_scores(stop_lengths, conditions)
    assert set(refs) == {LENGTH_ONLY, IS_OOD, RANDOM}
    assert detection_metrics(failed, refs[LENGTH_ONLY], conditions).auprc == 1.0  # computed, and it is perfect
    ood = detection_metrics(failed, refs[IS_OOD], conditions)
    assert ood.auprc == pytest.approx(0.5)  # both failures are OOD, but so are two successes: precision 2/4
    assert refs[RANDOM].tolist() == reference_scores(stop_lengths, conditions)[RANDOM].tolist()  # seeded
    with pytest.raises(ValueError, match="'id' or 'ood'"):
        reference_scores(stop_lengths, ["id"] * 5 + ["test"])


def test_post_success_states_spoil_detection_as_the_window_grows():
    # successes get high scores only after they succeed (queries 3+); failures are moderately high throughout
    success_trace, failure_trace = np.array([0.1, 0.1, 0.1, 5.0, 5.0]), np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    per_query = [success_trace, success_trace, failure_trace, failure_trace]
    failed = np.array([False, False, True, True])
    curve = auprc_against_window(per_query, failed, ["id", "ood", "ood", "ood"], [3, 5])
    assert curve[0] == (3, 1.0)
    assert curve[1][1] == pytest.approx(0.5)  # the window past success ranks the successes first


def test_detection_delay_counts_from_onset_and_false_alarms_before_it():
    scores, steps = np.array([0.1, 2.0, 0.1, 0.1, 3.0, 4.0]), np.arange(0, 30, 5)
    assert detection_delay(scores, steps, onset_step=12, threshold=1.0) == (8, 1)  # alarm at step 20; one at 5
    assert detection_delay(scores, steps, onset_step=12, threshold=4.0) == (None, 0)  # strict >: never
    with pytest.raises(ValueError, match="threshold"):
        detection_delay(scores, steps, 12, float("nan"))


def test_false_alarm_rate_is_the_share_of_id_rollouts_above_gamma():
    assert false_alarm_rate(np.array([0.1, 0.5, 0.9, 1.0]), 0.5) == 0.5
    with pytest.raises(ValueError, match="non-empty"):
        false_alarm_rate(np.array([]), 0.5)


def test_anchored_window_scores_start_at_the_anchor_and_keep_post_success_queries():
    from tdagger_dist.evaluation.detection import anchored_window_scores

    scores = [np.array([9.0, 1.0, 2.0, 3.0, 4.0]), np.array([1.0, 5.0]), np.array([7.0, 8.0])]
    steps = [np.arange(5) * 5, np.array([0, 5]), np.array([0, 5])]
    out = anchored_window_scores(scores, steps, [5, 6, -1], window=2)
    assert out[0] == 2.0  # queries at steps 5 and 10 (the 9 at step 0 is before the anchor)
    assert np.isnan(out[1]) and np.isnan(out[2])  # no query at or after step 6; no anchor
    assert anchored_window_scores(scores[:1], steps[:1], [0], window=10)[0] == 9.0  # fewer queries than W: all
    with pytest.raises(ValueError, match="window=0 must be >= 1"):
        anchored_window_scores(scores, steps, [0, 0, 0], window=0)
