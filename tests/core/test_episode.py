import dataclasses
import json

import numpy as np
import pytest

from tdagger_dist.core.episode import DATA_KEYS, Episode, EpisodeId


def _episode(**overrides):
    T = overrides.pop("T", 6)
    ts = overrides.pop("takeover_step", 2)
    expert = np.zeros(T, bool)
    if ts is not None:
        expert[ts:] = True
    kwargs = dict(
        episode_id=EpisodeId("camp", 0, 1, 0, 7),
        source="correction",
        task="PickCube-Goal",
        condition="ood",
        seed=11,
        obs=np.zeros((T, 3), np.float32),
        action=np.ones((T, 2), np.float32),
        expert=expert,
        gate_score=np.full(T, np.nan, np.float32),
        phase=np.full(T, -1, np.int8),
        env_state=np.zeros((T, 4), np.float32),
        takeover_step=ts,
        policy_version=0,
        success=True,
    )
    kwargs.update(overrides)
    return Episode(**kwargs)


def test_episode_id_key_round_trip():
    eid = EpisodeId("camp-1.x", 3, 12, 2, 40)
    assert eid.key == "camp-1.x/r3/a12/i2/e40"
    assert EpisodeId.parse(eid.key) == eid
    assert str(eid) == eid.key


@pytest.mark.parametrize("key", ["camp/r0/a1/i0", "camp/r-1/a1/i0/e1", "ca/mp/r0/a1/i0/e1", "", "camp/r0/a1/i0/e1x"])
def test_episode_id_parse_rejects(key):
    with pytest.raises(ValueError, match="episode key"):
        EpisodeId.parse(key)


def test_episode_id_validates():
    with pytest.raises(ValueError, match="campaign_id='a/b'"):
        EpisodeId("a/b", 0, 0, 0, 0)
    with pytest.raises(ValueError, match="round=-1"):
        EpisodeId("c", -1, 0, 0, 0)
    with pytest.raises(ValueError, match="episode_seq=True"):
        EpisodeId("c", 0, 0, 0, True)


def test_valid_episode_and_views():
    ep = _episode()
    assert ep.length == len(ep) == 6
    assert ep.n_expert_actions == 4
    assert ep.dims == {"obs_dim": 3, "act_dim": 2, "state_dim": 4}
    meta = ep.metadata()
    assert meta["key"] == "camp/r0/a1/i0/e7" and meta["takeover_step"] == 2
    json.dumps(meta)  # JSON-ready
    assert set(ep.arrays()) == set(DATA_KEYS)


def test_truncated_keeps_prefix_and_first_expert_steps():
    ep = _episode(T=8, takeover_step=3)
    ep.action[:, 0] = np.arange(8)
    cut = ep.truncated(5)  # prefix of 3 policy steps + first 2 expert steps
    assert cut.length == 5 and cut.n_expert_actions == 2 and cut.takeover_step == 3
    np.testing.assert_array_equal(cut.action[:, 0], np.arange(5))
    assert cut.success and cut.episode_id == ep.episode_id
    cut.action[0, 0] = 99.0  # a copy, not a view
    assert ep.action[0, 0] == 0.0
    with pytest.raises(ValueError, match="n_steps=9"):
        ep.truncated(9)
    with pytest.raises(ValueError, match="n_steps=0"):
        ep.truncated(0)
    with pytest.raises(ValueError, match="'correction' episode must have an expert suffix"):
        ep.truncated(3)  # nothing of the suffix left


def test_from_arrays_converts():
    ep = _episode()
    fields = {f.name: getattr(ep, f.name) for f in dataclasses.fields(ep)}
    fields["obs"] = fields["obs"].astype(np.float64).tolist()
    fields["phase"] = [0] * 6
    conv = Episode.from_arrays(**fields)
    assert conv.obs.dtype == np.float32 and conv.phase.dtype == np.int8


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"obs": np.zeros((6, 3), np.float64)}, "obs must have dtype float32, got float64"),
        ({"expert": np.zeros(6, np.int64)}, "expert must have dtype bool, got int64"),
        ({"action": np.ones(6, np.float32)}, r"action must have 2 dimension\(s\).*shape \(6,\)"),
        ({"gate_score": np.zeros(5, np.float32)}, "same length T.*'gate_score': 5"),
        (
            {"env_state": np.zeros((6, 0), np.float32)},
            r"env_state must have a width >= 1, got shape \(6, 0\)",
        ),
        ({"obs": [[0.0] * 3] * 6}, "obs must be a numpy array, got list"),
        ({"source": "dagger"}, "source='dagger' must be one of"),
        ({"condition": "mid"}, "condition='mid' must be one of"),
        ({"task": ""}, "task='' must be a non-empty string"),
        ({"seed": 1.5}, "seed=1.5 must be an integer"),
        ({"success": 1}, "success=1 must be a bool"),
        ({"policy_version": -1}, "policy_version=-1"),
        ({"threshold": 0.0}, "threshold=0.0 must be None or finite and > 0"),
        ({"threshold": float("nan")}, "threshold=nan"),
        ({"threshold_version": -2}, "threshold_version=-2"),
        ({"takeover_step": 6}, "takeover_step=6 must be an integer|takeover_step=6 must be < T=6"),
        ({"phase": np.full(6, -2, np.int8)}, "phase must be >= -1"),
        ({"gate_score": np.full(6, np.inf, np.float32)}, "gate_score must be finite or NaN"),
    ],
)
def test_validation_errors_name_the_value(overrides, message):
    with pytest.raises(ValueError, match=message):
        _episode(**overrides)


def test_zero_length_episode_rejected():
    with pytest.raises(ValueError, match="T >= 1 steps, got T=0"):
        _episode(T=0, takeover_step=None, source="rollout")


def test_nan_action_rejected_with_index():
    action = np.ones((6, 2), np.float32)
    action[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"action must be finite, found nan at index \[4, 1\]"):
        _episode(action=action)


def test_expert_consistency():
    expert = np.zeros(6, bool)
    expert[2:] = True
    with pytest.raises(ValueError, match="takeover_step=3 must be the index of the first expert action, which is 2"):
        _episode(expert=expert, takeover_step=3)
    hole = expert.copy()
    hole[4] = False
    with pytest.raises(ValueError, match=r"expert control must be a suffix: expert\[4\] is False"):
        _episode(expert=hole, takeover_step=2)
    with pytest.raises(ValueError, match="'correction' episode must have an expert suffix"):
        _episode(takeover_step=None)
    with pytest.raises(ValueError, match="'rollout' episode must have no expert action"):
        _episode(source="rollout")
    with pytest.raises(ValueError, match="'id_demo' episode must be all expert"):
        _episode(source="id_demo", condition="id")
    assert _episode(source="id_demo", takeover_step=0).n_expert_actions == 6
    assert _episode(source="rollout", takeover_step=None).n_expert_actions == 0


def test_equals():
    a, b = _episode(), _episode()
    assert a.equals(b)  # NaN gate scores compare equal
    c = _episode(seed=12)
    assert not a.equals(c)
