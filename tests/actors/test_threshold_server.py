import math

import pytest

from tdagger_dist.actors.threshold_server import LOG_NAME, ThresholdServer, read_log, replay
from tdagger_dist.core import FeedbackGuidedThresholdAdaptation, TimingFeedback

ADV = TimingFeedback(1, True, False)
POST = TimingFeedback(-1, False, True)
KEEP = TimingFeedback(0, False, False)


def test_sequential_updates_equal_fta(tmp_path):
    server = ThresholdServer(tmp_path, beta=0.1)
    fta = FeedbackGuidedThresholdAdaptation(2.0, 5, beta=0.1)
    assert server.reset("T", 2.0, round=0) == (2.0, 0, True)
    for i, fb in enumerate([ADV, POST, POST, KEEP, ADV, ADV]):
        reading = server.report("T", round=0, actor_id=i % 2, episode_id=f"c/r0/a{i % 2}/i0/e{i}", feedback=fb)
        assert reading.gamma == pytest.approx(fta.update(fb), rel=1e-15) and reading.version == i + 1
    assert server.get("T").gamma == pytest.approx(2.0 * math.exp(-0.1 * 1))  # cues sum to +1


def test_duplicate_feedback_is_ignored(tmp_path):
    server = ThresholdServer(tmp_path)
    server.reset("T", 1.0, round=0)
    first = server.report("T", round=0, actor_id=0, episode_id="c/r0/a0/i0/e0", feedback=ADV)
    again = server.report("T", round=0, actor_id=0, episode_id="c/r0/a0/i0/e0", feedback=ADV)
    assert again == (first.gamma, first.version, False)
    assert len(server.log()) == 2


def test_restart_restores_gamma_and_seen_ids_and_replay_reproduces(tmp_path):
    server = ThresholdServer(tmp_path, beta=0.05)
    server.reset("A", 3.0, round=0)
    server.reset("B", 5.0, round=0)
    for i, fb in enumerate([ADV, POST, ADV]):
        server.report("A", round=0, actor_id=0, episode_id=f"e{i}", feedback=fb)
    server.report("B", round=0, actor_id=1, episode_id="b0", feedback=POST)
    restarted = ThresholdServer(tmp_path, beta=0.05)
    assert restarted.get("A") == server.get("A") and restarted.get("B") == server.get("B")
    assert not restarted.report("A", round=0, actor_id=0, episode_id="e1", feedback=ADV).applied
    gammas = replay(read_log(tmp_path / LOG_NAME), beta=0.05)
    assert gammas == {"A": server.get("A").gamma, "B": server.get("B").gamma}


def test_torn_last_line_is_ignored_but_corruption_raises(tmp_path):
    server = ThresholdServer(tmp_path)
    server.reset("T", 1.0, round=0)
    server.report("T", round=0, actor_id=0, episode_id="e0", feedback=ADV)
    log = tmp_path / LOG_NAME
    with log.open("a") as f:
        f.write('{"seq": 2, "kind": "feedb')  # killed mid-write
    assert ThresholdServer(tmp_path).get("T") == server.get("T")
    log.write_text("not json\n" + log.read_text())
    with pytest.raises(ValueError, match="line 1 is not valid JSON"):
        ThresholdServer(tmp_path)


def test_bad_input_errors(tmp_path):
    server = ThresholdServer(tmp_path)
    with pytest.raises(ValueError, match=r"no threshold for task 'T'"):
        server.get("T")
    with pytest.raises(ValueError, match=r"gamma=nan must be finite and > 0"):
        server.reset("T", float("nan"), round=0)
    with pytest.raises(ValueError, match=r"beta=0 must be finite and > 0"):
        ThresholdServer(tmp_path, beta=0)
    assert server.log() == []  # nothing was written by the failed calls


def test_a_closed_round_reads_as_closed_at_episode_start_and_the_next_round_is_open(tmp_path):
    """close_round marks only that (task, round); gamma and its version are still reported."""
    server = ThresholdServer(tmp_path)
    server.reset("T", 1.5, round=0)
    assert server.start_episode("T", 0) == (1.5, 0, True)
    server.close_round("T", 0)
    assert server.start_episode("T", 0) == (1.5, 0, False)
    assert server.start_episode("T", 1)[2] is True  # another round of the same task
    server.reset("T", 2.0, round=1)
    assert server.start_episode("T", 1) == (2.0, 1, True)
    assert server.start_episode("T", 0)[2] is False


def test_a_repeated_reset_of_a_round_is_a_no_op_across_restarts(tmp_path):
    """A call Ray retries after a restart must not log twice: a round's reset happens once."""
    from tdagger_dist.actors.threshold_server import ThresholdServer, read_log

    server = ThresholdServer(tmp_path)
    first = server.reset("T", 2.0, round=0)
    again = server.reset("T", 3.0, round=0)
    assert (again.gamma, again.version, again.applied) == (2.0, first.version, False)
    restarted = ThresholdServer(tmp_path)  # restores the reset from the log
    assert restarted.reset("T", 2.0, round=0).applied is False
    assert restarted.reset("T", 4.0, round=1).applied is True
    assert [e["round"] for e in read_log(tmp_path / "threshold_log.jsonl")] == [0, 1]


def test_a_group_of_reports_equals_the_same_reports_one_at_a_time(tmp_path):
    """report_many (one sync for the group): the same readings, the same log, duplicates ignored in and across."""
    feedbacks = [ADV, POST, POST, KEEP, ADV, ADV, POST]
    ids = [f"c/r0/a{i % 3}/i0/e{i}" for i in range(len(feedbacks))]
    ids[4] = ids[1]  # a duplicate inside the group
    one, many = ThresholdServer(tmp_path / "one", beta=0.1), ThresholdServer(tmp_path / "many", beta=0.1)
    for server in (one, many):
        server.reset("T", 2.0, round=0)
        server.report("T", round=0, actor_id=0, episode_id=ids[0], feedback=ADV)  # already applied before the group
    singles = [
        one.report("T", round=0, actor_id=i % 3, episode_id=e, feedback=fb)
        for i, (e, fb) in enumerate(zip(ids, feedbacks, strict=True))
    ]
    reports = [
        {"round": 0, "actor_id": i % 3, "episode_id": e, "feedback": fb}
        for i, (e, fb) in enumerate(zip(ids, feedbacks, strict=True))
    ]
    grouped = many.report_many("T", reports)
    assert grouped == singles and [r.applied for r in grouped] == [False, True, True, True, False, True, True]
    assert many.log() == one.log() and many.get("T") == one.get("T")
    again = ThresholdServer(tmp_path / "many", beta=0.1)  # a restart restores the group from the log
    assert again.get("T") == one.get("T") and replay(again.log(), beta=0.1)["T"] == pytest.approx(one.get("T").gamma)


def test_replay_of_the_log_equals_the_live_gamma_across_a_reset_and_goes_through_fta(tmp_path, monkeypatch):
    """Round 0's feedback, a reset for round 1, more feedback (some grouped): replay == live gamma, to the bit."""
    server = ThresholdServer(tmp_path, beta=0.07)
    server.reset("T", 2.0, round=0)
    for i, fb in enumerate([ADV, POST, POST, KEEP]):
        server.report("T", round=0, actor_id=0, episode_id=f"r0/e{i}", feedback=fb)
    server.reset("T", 3.5, round=1)
    server.report_many("T", [{"round": 1, "actor_id": 1, "episode_id": f"r1/e{i}", "feedback": fb}
                             for i, fb in enumerate([POST, ADV, ADV])])  # fmt: skip
    live = server.get("T").gamma
    assert live == 3.5 * math.exp(-0.07 * -1) * math.exp(-0.07 * 1) * math.exp(-0.07 * 1)  # the same float order
    updates = []
    update = FeedbackGuidedThresholdAdaptation.update
    monkeypatch.setattr(
        FeedbackGuidedThresholdAdaptation, "update", lambda self, fb: updates.append(fb) or update(self, fb)
    )
    assert replay(server.log(), beta=0.07) == {"T": live}
    assert updates == [1, -1, -1, 0, -1, 1, 1]  # every feedback entry went through FTA's update, none of the resets
    assert ThresholdServer(tmp_path, beta=0.07).get("T") == server.get("T")  # a restart: the same path


def test_a_log_its_beta_does_not_explain_is_refused_on_restart(tmp_path):
    server = ThresholdServer(tmp_path, beta=0.05)
    server.reset("T", 2.0, round=0)
    server.report("T", round=0, actor_id=0, episode_id="e0", feedback=ADV)
    with pytest.raises(ValueError, match=r"seq=1 has gamma_after=.* but FTA with beta=0.1 gives"):
        ThresholdServer(tmp_path, beta=0.1)
