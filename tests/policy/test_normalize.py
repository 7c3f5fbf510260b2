import json

import numpy as np
import pytest

from tdagger_dist.policy.normalize import ACTION_STD_FLOOR, OBS_STD_FLOOR, Normalizer


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    obs = rng.normal(0.5, 2.0, size=(500, 6))
    obs[:, 3] = 0.02  # constant in ID, like a cube half-size
    act = rng.uniform(-1, 1, size=(500, 7))
    act[:, 4] = 0.0  # an action dimension the scripted oracle never uses
    return obs, act


def test_round_trip_and_standardisation(data):
    obs, act = data
    n = Normalizer().fit(obs, act)
    obs_n = n.normalize_obs(obs)
    assert obs_n.dtype == np.float32
    np.testing.assert_allclose(obs_n[:, [0, 1, 2, 4, 5]].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(obs_n[:, [0, 1, 2, 4, 5]].std(0), 1, atol=1e-4)
    np.testing.assert_allclose(n.unnormalize_obs(obs_n), obs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(n.unnormalize_action(n.normalize_action(act)), act, atol=1e-6)


def test_std_floor_for_constant_features(data):
    obs, act = data
    n = Normalizer().fit(obs, act)
    assert n.obs_std_[3] == OBS_STD_FLOOR and n.act_std_[4] == ACTION_STD_FLOOR
    assert np.all(np.isfinite(n.normalize_obs(obs)))
    np.testing.assert_allclose(n.normalize_obs(obs)[:, 3], 0.0, atol=1e-9)
    ood = obs[0].copy()
    ood[3] = 0.04  # a 2 cm larger cube maps 20 normalised units out: intended, the gate should see it
    assert n.normalize_obs(ood)[3] == pytest.approx(20.0, rel=1e-4)


def test_any_leading_shape(data):
    obs, act = data
    n = Normalizer().fit(obs, act)
    chunks = act[:30].reshape(3, 10, 7)
    assert n.normalize_action(chunks).shape == (3, 10, 7)
    assert n.normalize_obs(obs[0]).shape == (6,)


def test_state_dict_round_trip_is_exact(data):
    obs, act = data
    n = Normalizer().fit(obs, act)
    m = Normalizer.from_state_dict(json.loads(json.dumps(n.state_dict())))
    assert np.array_equal(m.normalize_obs(obs), n.normalize_obs(obs))
    assert np.array_equal(m.unnormalize_action(act), n.unnormalize_action(act))


def test_validation_errors(data):
    obs, act = data
    with pytest.raises(RuntimeError, match="not fitted"):
        Normalizer().normalize_obs(obs)
    with pytest.raises(ValueError, match=r"obs must have at least 2 dimension\(s\), got shape \(6,\)"):
        Normalizer().fit(obs[0], act)
    with pytest.raises(ValueError, match="at least 2 rows"):
        Normalizer().fit(obs[:1], act[:1])
    bad = obs.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match=r"obs must be finite, found nan at index \[7, 2\]"):
        Normalizer().fit(bad, act)
    n = Normalizer().fit(obs, act)
    with pytest.raises(ValueError, match=r"last dimension 6, got shape \(2, 5\)"):
        n.normalize_obs(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="finite"):
        n.normalize_action(np.full(7, np.inf))
    with pytest.raises(ValueError, match="obs_std_floor=0"):
        Normalizer(obs_std_floor=0)
    state = n.state_dict()
    with pytest.raises(ValueError, match=r"missing \['act_std'\]"):
        Normalizer.from_state_dict({k: v for k, v in state.items() if k != "act_std"})
    with pytest.raises(ValueError, match="below its floor"):
        Normalizer.from_state_dict({**state, "obs_std": [0.0] * 6})
