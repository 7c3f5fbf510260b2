"""Gate construction helpers without a simulator: the agreement tolerance, its per-block distances, the seeds."""

import re

import numpy as np
import pytest

from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.rollouts.gate import (
    CALIBRATION_SEED_BASE,
    agreement_distances,
    calibrate_agreement_tolerance,
    calibration_seeds,
    demo_rows,
)
from tdagger_dist.storage import EpisodeStore

OBS_DIM, ACT_DIM, STATE_DIM = 5, 3, 4


def test_calibration_seeds():
    assert CALIBRATION_SEED_BASE == 500_000
    assert calibration_seeds(2, 3) == [502000, 502001, 502002]
    assert calibration_seeds(0, 2) == [500000, 500001]
    assert calibration_seeds(1, 0) == []


def test_tolerance_quantile_is_higher_hand_computed():
    d = [0.1, 0.3, 0.2, 0.5]
    # numpy's "higher": sorted [0.1, 0.2, 0.3, 0.5], virtual index q * (n - 1), take sorted[ceil(index)].
    # q = 0.9: 0.9 * 3 = 2.7 -> 3 -> 0.5 (linear would give 0.44). q = 0.5: 1.5 -> 2 -> 0.3 (linear 0.25).
    assert calibrate_agreement_tolerance(np.array(d), 0.9) == 0.5
    assert calibrate_agreement_tolerance(np.array(d), 0.5) == 0.3
    assert calibrate_agreement_tolerance(np.array(d)) == 0.5  # the default quantile is 0.9
    # q = 0.3: 0.9 -> 1 -> 0.2; an exact index takes that element: q = 1/3 -> index 1 -> 0.2
    assert calibrate_agreement_tolerance(np.array(d), 0.3) == 0.2
    assert calibrate_agreement_tolerance(np.array([0.7]), 0.5) == 0.7
    assert isinstance(calibrate_agreement_tolerance(np.array(d), 0.9), float)


@pytest.mark.parametrize(
    ("distances", "quantile", "match"),
    [
        ([], 0.9, r"non-empty finite 1-D array, got shape \(0,\)"),
        ([0.1, np.nan], 0.9, r"non-empty finite 1-D array"),
        ([0.1, np.inf], 0.9, r"non-empty finite 1-D array"),
        ([[0.1, 0.2]], 0.9, r"got shape \(1, 2\)"),
        ([0.1, 0.2], 0.0, r"quantile=0.0 must lie in \(0, 1\)"),
        ([0.1, 0.2], 1.0, r"quantile=1.0 must lie in \(0, 1\)"),
        ([0.1, 0.2], -0.5, r"quantile=-0.5"),
    ],
)
def test_tolerance_errors(distances, quantile, match):
    with pytest.raises(ValueError, match=match):
        calibrate_agreement_tolerance(np.array(distances, dtype=np.float64), quantile)


# per-step L2 distances between the stub policy's next action and the oracle's, per demo
DEMO_DISTANCES = (
    [0.1, 0.4, 0.2, 0.3, 0.3, 0.05, 0.7],  # length 7, block 3: [0:3] 0.4, [3:6] 0.3, [6:7] 0.7
    [0.2, 0.6, 0.1, 0.0, 0.25],  # length 5, block 3: [0:3] 0.6, [3:5] 0.25
)
DIRECTIONS = np.array([[0.6, 0.8, 0.0], [0.0, -0.6, 0.8], [0.48, 0.6, -0.64]])  # unit vectors


def _episode(seq, source, dist, rng, **frames):
    """An episode whose obs[:, :3] is the stub policy's next action, at L2 ``dist[t]`` from the oracle's."""
    n = len(dist)
    action = rng.uniform(-0.5, 0.5, size=(n, ACT_DIM))
    predicted = action + np.asarray(dist)[:, None] * DIRECTIONS[np.arange(n) % 3]
    obs = np.concatenate([predicted, rng.normal(size=(n, OBS_DIM - ACT_DIM))], axis=1)
    takeover = {"id_demo": 0, "rollout": None}[source]
    return Episode.from_arrays(
        episode_id=EpisodeId("gate", 0, 0, 0, seq),
        source=source,
        task="StackCube-Green",
        condition="id",
        seed=seq,
        obs=obs,
        action=action,
        expert=np.full(n, source == "id_demo"),
        gate_score=np.full(n, np.nan),
        phase=np.zeros(n) if source == "id_demo" else np.full(n, -1),
        env_state=np.zeros((n, STATE_DIM)),
        takeover_step=takeover,
        policy_version=0,
        success=True,
        **frames,
    )


class StubRunner:
    """``act_chunk`` over a batch: chunk[:, 0] = obs[:, :3]; later chunk steps are far off (must be ignored)."""

    def __init__(self):
        self.batches = []

    def act_chunk(self, obs):
        obs = np.asarray(obs)
        self.batches.append(obs.shape)
        chunks = np.full((obs.shape[0], 4, ACT_DIM), 100.0, dtype=np.float32)
        chunks[:, 0, :] = obs[:, :ACT_DIM]
        return chunks, obs[:, :2]


@pytest.fixture
def store(tmp_path):
    s = EpisodeStore.create(tmp_path / "store", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    rng = np.random.default_rng(0)
    s.add_episode(_episode(0, "id_demo", DEMO_DISTANCES[0], rng))
    s.add_episode(_episode(1, "rollout", [9.0, 9.0], rng))  # not a demo: must be skipped
    s.add_episode(_episode(2, "id_demo", DEMO_DISTANCES[1], rng))
    yield s
    s.close()


def test_agreement_distances_per_block_maxima(store):
    runner = StubRunner()
    d = agreement_distances(runner, store, 3)
    assert d.dtype == np.float64 and d.shape == (5,)
    np.testing.assert_allclose(d, [0.4, 0.3, 0.7, 0.6, 0.25], rtol=1e-6, atol=1e-7)
    assert runner.batches == [(7, OBS_DIM), (5, OBS_DIM)]  # one batch per demo, every observation
    # block 1: every step is its own block; block >= length: one block per demo (its max)
    np.testing.assert_allclose(agreement_distances(runner, store, 1), sum(DEMO_DISTANCES, []), atol=1e-7)
    np.testing.assert_allclose(agreement_distances(runner, store, 7), [0.7, 0.6], rtol=1e-6)
    np.testing.assert_allclose(agreement_distances(runner, store, 50), [0.7, 0.6], rtol=1e-6)
    # block 3 at quantile 0.9: sorted [0.25, 0.3, 0.4, 0.6, 0.7], index 0.9 * 4 = 3.6 -> 4 -> 0.7
    assert calibrate_agreement_tolerance(d, 0.9) == pytest.approx(0.7, rel=1e-6)


@pytest.mark.parametrize("block", [0, -1, True, 2.0])
def test_agreement_distances_rejects_bad_blocks(store, block):
    with pytest.raises(ValueError, match=r"block=.* must be an integer >= 1"):
        agreement_distances(StubRunner(), store, block)


def test_agreement_distances_needs_id_demos(tmp_path):
    with EpisodeStore.create(tmp_path / "no_demos", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM) as s:
        with pytest.raises(ValueError, match=re.escape(f"the store at {s.path} has no id_demo episodes")):
            agreement_distances(StubRunner(), s, 3)
        s.add_episode(_episode(0, "rollout", [0.1, 0.2, 0.3], np.random.default_rng(1)))
        runner = StubRunner()
        with pytest.raises(ValueError, match=re.escape(str(s.path))):
            agreement_distances(runner, s, 3)
        assert runner.batches == []


FRAME = (2, 2, 3)  # (H, W, 3) of the camera stub's frames


class CameraStubRunner(StubRunner):
    """The stub as a camera policy: takes ``image=`` and records which frames it was shown."""

    class config:  # noqa: N801 (what ``image_size_of`` reads)
        image_size = 2

    def act_chunk(self, obs, *, image):
        self.frames = np.asarray(image)
        assert self.frames.shape == (len(obs), *FRAME)
        return super().act_chunk(obs)


def test_a_camera_policy_is_measured_only_at_rendered_rows(tmp_path):
    """One distance per rendered row (frames exist nowhere else), never a block maximum over unseen rows."""
    masks = [np.arange(7) % 3 == 0, np.arange(5) % 3 == 0]  # rows 0, 3, 6 and 0, 3
    with EpisodeStore.create(
        tmp_path / "cam", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM, image_size=FRAME[:2]
    ) as s:
        rng = np.random.default_rng(2)
        for seq, (dist, mask) in enumerate(zip(DEMO_DISTANCES, masks, strict=True)):
            image = np.zeros((len(dist), *FRAME), dtype=np.uint8)
            image[mask] = 10 * seq + np.arange(1, mask.sum() + 1)[:, None, None, None]  # a frame tells its row
            s.add_episode(_episode(seq, "id_demo", dist, rng, image=image, image_mask=mask))
        runner = CameraStubRunner()
        d = agreement_distances(runner, s, 3)
        np.testing.assert_allclose(d, [0.1, 0.3, 0.7, 0.2, 0.0], atol=1e-7)
        assert runner.batches == [(3, OBS_DIM), (2, OBS_DIM)]
        np.testing.assert_array_equal(runner.frames[:, 0, 0, 0], [11, 12])  # the last demo's rendered frames
        obs, frames = demo_rows(runner, s)
        assert obs.shape == (5, OBS_DIM) and obs.dtype == np.float32
        np.testing.assert_array_equal(frames[:, 0, 0, 0], [1, 2, 3, 11, 12])
        obs, frames = demo_rows(StubRunner(), s)  # a state policy sees every row and no frame
        assert obs.shape == (12, OBS_DIM) and frames is None


def test_a_camera_policy_refuses_a_store_without_frames(store):
    with pytest.raises(ValueError, match=re.escape(f"the store at {store.path} holds no camera frames")):
        agreement_distances(CameraStubRunner(), store, 3)
    with pytest.raises(ValueError, match="holds no camera frames"):
        demo_rows(CameraStubRunner(), store)
