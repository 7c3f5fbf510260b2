"""Episode.experts: who drove each part of the suffix, validated, truncated with the budget, kept by the store."""

import dataclasses

import pytest
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, make_episode

from tdagger_dist.storage import EpisodeStore

SEGMENTS = ((4, "human", "ana"), (9, "oracle", "oracle"))


def test_segments_mark_the_human_steps_and_truncate_with_the_episode():
    ep = dataclasses.replace(make_episode(0, length=12, takeover_step=4), experts=SEGMENTS)
    assert ep.human_mask.tolist() == [False] * 4 + [True] * 5 + [False] * 3
    assert ep.metadata()["experts"] == [[4, "human", "ana"], [9, "oracle", "oracle"]]
    cut = ep.truncated(7)  # the budget kept 3 of the person's actions
    assert cut.experts == ((4, "human", "ana"),) and cut.human_mask.sum() == 3
    assert "experts" not in make_episode(1).metadata()  # no pool: the record is as before


@pytest.mark.parametrize(
    ("segments", "match"),
    [
        (((5, "human", "ana"),), "must begin at takeover_step=4"),
        (((4, "human", "ana"), (4, "oracle", "oracle")), "increase strictly"),
        (((4, "human", "ana"), (12, "oracle", "oracle")), "must be < T=12"),
        (((4, "robot", "r2"),), "kind must be one of"),
        (((4, "human", ""),), "who a non-empty string"),
    ],
)
def test_bad_segments_are_refused(segments, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(make_episode(0, length=12, takeover_step=4), experts=segments)


def test_a_rollout_names_no_segments():
    with pytest.raises(ValueError, match="no expert step"):
        dataclasses.replace(make_episode(0, source="rollout"), experts=((0, "oracle", "oracle"),))


def test_the_store_keeps_the_segments_through_a_budget_truncation(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    store.set_round_budget(0, 6)
    ep = dataclasses.replace(make_episode(0, length=12, takeover_step=4), experts=SEGMENTS)
    store.commit(ep)
    store.close()
    with EpisodeStore.open(tmp_path / "s") as s:
        back = s.episode(0)
    assert back.n_expert_actions == 6  # 8 expert actions, 6 retained
    assert back.experts == SEGMENTS and back.human_mask.sum() == 5  # steps 4-8 the person's, 9 the oracle's


def test_a_record_names_every_segment_as_executed_and_the_stored_rows_those_they_hold(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    store.set_round_budget(0, 3)
    store.commit(dataclasses.replace(make_episode(0, length=12, takeover_step=4), experts=SEGMENTS))
    store.close()
    with EpisodeStore.open(tmp_path / "s") as s:
        assert s.records()[0]["experts"] == [[4, "human", "ana"], [9, "oracle", "oracle"]]
        back = s.episode(0)
    assert back.length == 7 and back.experts == ((4, "human", "ana"),)  # the oracle's part was cut by the budget
