import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tdagger_dist.core import BridgePCA
from tdagger_dist.core.bridge_pca import DEFAULT_ALPHA


def line_data():
    # Points on the x-axis line through (0, 1): rank-1 subspace is the x-axis, mean (0, 1).
    return np.array([[-2.0, 1.0], [-1.0, 1.0], [1.0, 1.0], [2.0, 1.0]])


def test_rank1_fit_hand_computed():
    gate = BridgePCA(rank=1).fit(line_data())
    np.testing.assert_allclose(gate.mean_, [0.0, 1.0])
    np.testing.assert_allclose(np.abs(gate.components_[:, 0]), [1.0, 0.0], atol=1e-12)
    # (3, 4): centred (3, 3), projection onto x removes 3, residual |3|.
    assert gate.score([3.0, 4.0]) == pytest.approx(3.0)
    assert gate.score([-7.0, 1.0]) == pytest.approx(0.0, abs=1e-12)


def test_in_subspace_points_have_zero_residual():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(8, 3)))[0]  # (8, 3)
    mean = rng.normal(size=8)
    z = mean + rng.normal(size=(50, 3)) @ basis.T
    gate = BridgePCA(rank=3).fit(z)
    fresh = mean + rng.normal(size=(10, 3)) @ basis.T
    np.testing.assert_allclose(gate.score_batch(fresh), 0.0, atol=1e-9)


def test_calibration_quantile_uses_higher():
    gate = BridgePCA(rank=1).fit(line_data())
    # per-rollout maxima are the y-offsets 1, 2, 3, 4 (x is in-subspace).
    rollouts = [np.array([[0.0, 1.0 + k], [5.0, 1.0 + k / 2]]) for k in (1, 2, 3, 4)]
    # 1 - alpha = 0.5 over [1, 2, 3, 4]: linear would give 2.5, "higher" gives 3.
    assert gate.calibrate(rollouts, alpha=0.5) == pytest.approx(3.0)
    assert gate.threshold_ == pytest.approx(3.0)
    assert gate.calibrate(rollouts, alpha=0.05) == pytest.approx(4.0)


def test_requests_help_is_strict():
    gate = BridgePCA(rank=1).fit(line_data())
    assert gate.requests_help([0.0, 3.0], threshold=2.0) is False  # score == threshold
    assert gate.requests_help([0.0, 3.0 + 1e-9], threshold=2.0) is True
    gate.calibrate([np.array([[0.0, 3.0]])], alpha=0.5)
    assert gate.requests_help([0.0, 3.0]) is False


def test_state_dict_round_trip():
    rng = np.random.default_rng(1)
    gate = BridgePCA(rank=4).fit(rng.normal(size=(40, 10)))
    gate.calibrate([rng.normal(size=(5, 10)) for _ in range(6)], alpha=0.2)
    back = BridgePCA.from_state_dict(gate.state_dict())
    z = rng.normal(size=(7, 10))
    np.testing.assert_array_equal(back.score_batch(z), gate.score_batch(z))
    assert back.threshold_ == gate.threshold_
    uncalibrated = BridgePCA.from_state_dict(BridgePCA(rank=4).fit(rng.normal(size=(40, 10))).state_dict())
    assert uncalibrated.threshold_ is None


@settings(max_examples=40, deadline=None)
@given(
    z=arrays(np.float64, (12, 5), elements=st.floats(-10, 10)),
    shift=arrays(np.float64, (5,), elements=st.floats(-100, 100)),
    seed=st.integers(0, 2**31 - 1),
)
def test_score_invariant_to_translation_and_rotation(z, shift, seed):
    # The rank-2 subspace is only unique when singular values 2 and 3 differ; ties make any answer valid.
    sv = np.linalg.svd(z - z.mean(axis=0), compute_uv=False)
    assume(sv[1] - sv[2] > 1e-3 * (1 + sv[0]))
    rng = np.random.default_rng(seed)
    rot = np.linalg.qr(rng.normal(size=(5, 5)))[0]
    query = rng.normal(size=(4, 5)) * 5
    base = BridgePCA(rank=2).fit(z).score_batch(query)
    moved = BridgePCA(rank=2).fit(z @ rot.T + shift).score_batch(query @ rot.T + shift)
    np.testing.assert_allclose(moved, base, atol=1e-6 * (1 + np.abs(base).max() + np.abs(shift).max()))


@settings(max_examples=40, deadline=None)
@given(
    z=arrays(np.float64, (10, 4), elements=st.floats(-1e3, 1e3)),
    q=arrays(np.float64, (3, 4), elements=st.floats(-1e3, 1e3)),
)
def test_batch_and_single_scores_agree(z, q):
    gate = BridgePCA(rank=1).fit(z)
    batch = gate.score_batch(q)
    np.testing.assert_allclose(batch, [gate.score(row) for row in q], rtol=1e-12, atol=1e-9)
    assert np.all(batch >= 0)


@pytest.mark.parametrize(
    ("rank", "shape", "match"),
    [
        (0, (5, 3), r"rank=0 must be an integer >= 1"),
        (3, (5, 3), r"rank=3 must be < min\(N=5, d=3\)"),
        (4, (4, 10), r"rank=4 must be < min\(N=4, d=10\)"),
        (1.5, (5, 3), r"rank=1.5"),
    ],
)
def test_rank_errors(rank, shape, match):
    with pytest.raises(ValueError, match=match):
        BridgePCA(rank=rank).fit(np.zeros(shape))


def test_input_errors():
    with pytest.raises(ValueError, match=r"features must be finite, found nan at index \[1, 2\]"):
        z = np.zeros((5, 4))
        z[1, 2] = np.nan
        BridgePCA(rank=1).fit(z)
    with pytest.raises(ValueError, match=r"features must have 2 dimension"):
        BridgePCA(rank=1).fit(np.zeros(5))
    gate = BridgePCA(rank=1).fit(np.random.default_rng(0).normal(size=(6, 3)))
    with pytest.raises(ValueError, match=r"feature must have last dimension 3, got shape \(4,\)"):
        gate.score(np.zeros(4))
    with pytest.raises(ValueError, match=r"feature must be finite, found inf"):
        gate.score([0.0, np.inf, 0.0])
    with pytest.raises(ValueError, match=r"alpha=1.0 must lie in the open interval \(0, 1\)"):
        gate.calibrate([np.zeros((2, 3))], alpha=1.0)
    with pytest.raises(ValueError, match=r"alpha=0 must lie"):
        gate.calibrate([np.zeros((2, 3))], alpha=0)
    with pytest.raises(ValueError, match=r"at least one calibration rollout"):
        gate.calibrate([], alpha=0.1)
    with pytest.raises(ValueError, match=r"rollouts\[1\] has no features"):
        gate.calibrate([np.zeros((2, 3)), np.zeros((0, 3))], alpha=0.1)
    with pytest.raises(ValueError, match=r"threshold=nan must be finite"):
        gate.requests_help(np.zeros(3), threshold=float("nan"))
    with pytest.raises(RuntimeError, match="no threshold"):
        gate.requests_help(np.zeros(3))
    with pytest.raises(RuntimeError, match="not fitted"):
        BridgePCA(rank=1).score(np.zeros(3))


def test_state_dict_errors():
    state = BridgePCA(rank=2).fit(np.random.default_rng(0).normal(size=(6, 4))).state_dict()
    with pytest.raises(ValueError, match=r"missing keys \['threshold'\]"):
        BridgePCA.from_state_dict({k: v for k, v in state.items() if k != "threshold"})
    with pytest.raises(ValueError, match=r"components'\] has shape \(4, 2\), expected \(4, 3\)"):
        BridgePCA.from_state_dict({**state, "rank": 3})
    with pytest.raises(ValueError, match="not orthonormal"):
        BridgePCA.from_state_dict({**state, "components": state["components"] * 2})
    with pytest.raises(ValueError, match=r"threshold'\]=inf must be finite or NaN"):
        BridgePCA.from_state_dict({**state, "threshold": np.inf})


def test_reference_quantile_case_separates_higher_from_nearest():
    # The line gate (mean (0, 1), subspace = x-axis) scores a point by |y - 1|, so each rollout's max is chosen.
    gate = BridgePCA(rank=1).fit(line_data())
    maxima = [0.2, 0.4, 0.6, 1.0]
    rollouts = [np.array([[0.0, 1.0 + m], [3.0, 1.0 + m / 2], [-1.0, 1.0 - m / 4]]) for m in maxima]
    np.testing.assert_allclose([gate.score_batch(r).max() for r in rollouts], maxima, rtol=1e-12)
    # 1 - alpha = 0.75 over 4 sorted maxima: virtual index 0.75 * 3 = 2.25; "higher" -> ceil = 3 -> 1.0,
    # "nearest" -> round = 2 -> 0.6 (and "linear" 0.7). The reference uses "higher".
    assert gate.calibrate(rollouts, alpha=0.25) == pytest.approx(1.0)
    assert gate.threshold_ == pytest.approx(1.0)
    assert np.quantile(maxima, 0.75, method="nearest") == pytest.approx(0.6)
    assert np.quantile(maxima, 0.75, method="linear") == pytest.approx(0.7)


def test_reference_default_alpha():
    assert DEFAULT_ALPHA == 0.05
    gate = BridgePCA(rank=1).fit(line_data())
    # 20 rollouts with maxima 1..20: 0.95 * 19 = 18.05 -> "higher" index 19 -> 20. alpha=0.1 would give
    # 0.9 * 19 = 17.1 -> index 18 -> 19, so this pins that calibrate's default is DEFAULT_ALPHA.
    rollouts = [np.array([[0.0, 1.0 + m], [2.0, 1.0]]) for m in range(1, 21)]
    assert gate.calibrate(rollouts) == pytest.approx(20.0)
    assert gate.calibrate(rollouts, alpha=0.1) == pytest.approx(19.0)
