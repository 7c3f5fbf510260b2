"""Training levers for camera policies: random-shift augmentation of the frames and EMA weights."""

import numpy as np
import pytest
import torch

from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.learner.train import random_shift
from tdagger_dist.policy import PolicyConfig
from tdagger_dist.storage import EpisodeStore
from tests.learner.test_train_progress import ACT_DIM, OBS_DIM, SHAPE, _demo


def test_a_shifted_frame_is_a_crop_of_the_edge_padded_frame():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (6, 8, 8, 3), dtype=np.uint8)
    out = random_shift(image, 2, torch.Generator().manual_seed(3))
    assert out.shape == image.shape and out.dtype == np.uint8
    padded = np.pad(image, ((0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
    offsets = []
    for b in range(6):
        hits = [
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if np.array_equal(out[b], padded[b, dy : dy + 8, dx : dx + 8])
        ]
        assert hits, f"frame {b} is not a crop of its padded frame"
        offsets.append(hits[0])
    assert len(set(offsets)) > 1  # the offsets are drawn per frame
    again = random_shift(image, 2, torch.Generator().manual_seed(3))
    assert np.array_equal(out, again)  # the generator decides
    assert np.array_equal(random_shift(image, 0, torch.Generator()), image)


def test_config_refuses_a_negative_shift_and_an_ema_decay_of_one():
    with pytest.raises(ValueError, match="image_shift"):
        TrainConfig(image_shift=-1)
    with pytest.raises(ValueError, match="ema"):
        TrainConfig(ema=1.0)


@pytest.fixture
def store(tmp_path):
    with EpisodeStore.create(tmp_path / "store", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=3) as s:
        s.commit_many([_demo(k) for k in range(4)])
    with EpisodeStore.open(tmp_path / "store") as s:
        yield s


def test_ema_weights_are_the_running_average_not_the_last_step(store):
    policy_config = PolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, **SHAPE)

    def weights(**kw):
        cfg = TrainConfig(batch_size=8, warmup_steps=1, **kw)
        return train_policy(store, policy_config, cfg, ratio=(1, 0)).policy.state_dict()

    first = weights(steps=1)
    last = weights(steps=6)
    # A decay next to 1 keeps the average where its first update put it: the weights after the first step.
    held = weights(steps=6, ema=1 - 1e-9)
    assert all(torch.allclose(held[k], first[k], atol=1e-6) for k in first)
    assert any(not torch.allclose(last[k], first[k], atol=1e-6) for k in first)
    # A moderate decay lies between: not the last step's weights, not the first's.
    mid = weights(steps=6, ema=0.5)
    assert any(not torch.allclose(mid[k], last[k], atol=1e-6) for k in first)
    assert any(not torch.allclose(mid[k], first[k], atol=1e-6) for k in first)
