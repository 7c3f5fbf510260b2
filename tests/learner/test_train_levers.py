"""Training levers for camera policies: random-shift augmentation of the frames and EMA weights."""

import numpy as np
import pytest
import torch
from learner_helpers import ACT_DIM, OBS_DIM, SHAPE

from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.learner.train import random_shift
from tdagger_dist.policy import PolicyConfig
from tdagger_dist.storage import EpisodeStore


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


S = 16  # frame side of the synthetic camera store below


def _camera_demo(k: int) -> "object":
    """An episode whose frames show a white 3 x 3 square at the (x, y) that env_state columns 0, 1 hold."""
    from tdagger_dist.core.episode import Episode, EpisodeId

    rng = np.random.default_rng(k)
    n = 20
    xy = rng.integers(2, S - 2, size=(n, 2))
    image = np.zeros((n, S, S, 3), dtype=np.uint8)
    for t, (x, y) in enumerate(xy):
        image[t, y - 1 : y + 2, x - 1 : x + 2] = 255
    env_state = np.zeros((n, 3), dtype=np.float32)
    env_state[:, :2] = xy
    return Episode.from_arrays(
        episode_id=EpisodeId("demos", 0, 0, 0, k), source="id_demo", task="StackCube-Green", condition="id", seed=k,
        obs=rng.standard_normal((n, OBS_DIM)), action=rng.uniform(-0.5, 0.5, (n, ACT_DIM)),
        expert=np.ones(n, dtype=bool), gate_score=np.full(n, np.nan), phase=np.zeros(n), env_state=env_state,
        takeover_step=0, policy_version=0, success=True, instruction="stack", image=image,
        image_mask=np.ones(n, dtype=bool),
    )  # fmt: skip


@pytest.fixture
def camera_store(tmp_path):
    path = tmp_path / "camera"
    with EpisodeStore.create(path, obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=3, image_size=(S, S)) as s:
        s.commit_many([_camera_demo(k) for k in range(6)])
    with EpisodeStore.open(path) as s:
        yield s


def test_the_sampler_returns_the_asked_env_state_columns(camera_store):
    from tdagger_dist.storage.sampler import MixedChunkSampler

    sampler = MixedChunkSampler(camera_store, 16, chunk=4, ratio=(1, 0), images=True, state_columns=[1, 0])
    batch = sampler.sample()
    state = camera_store.load_data(("env_state",))["env_state"]
    assert batch["state"].shape == (16, 2) and batch["state"].dtype == np.float32
    for b in range(16):  # the sample's own row: the square drawn in its frame is at (x, y) = (state[1], state[0])
        x, y = int(batch["state"][b, 1]), int(batch["state"][b, 0])
        assert batch["image"][b, y, x].min() == 255
    assert set(map(tuple, batch["state"].tolist())) <= set(map(tuple, state[:, [1, 0]].tolist()))
    with pytest.raises(ValueError, match=r"state_columns=\[3\] must be non-empty column indices of env_state"):
        MixedChunkSampler(camera_store, 4, chunk=4, ratio=(1, 0), state_columns=[3])


def test_the_auxiliary_loss_teaches_the_keypoints_where_the_square_is(camera_store):
    shape = {**SHAPE, "image_size": S, "image_encoder": "keypoints", "image_keypoints": 4, "aux_dim": 2}
    policy_config = PolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, **shape)
    cfg = TrainConfig(steps=300, batch_size=32, lr=3e-3, warmup_steps=10, aux_weight=1.0)
    policy = train_policy(camera_store, policy_config, cfg, ratio=(1, 0), aux_columns=[0, 1]).policy
    state = camera_store.load_data(("env_state",))["env_state"][:, :2]
    frames = torch.from_numpy(camera_store.load_data(("image",))["image"])
    mean, std = state.mean(axis=0), state.std(axis=0) + 1e-6
    with torch.no_grad():
        policy.image_stem(frames)
        predicted = policy.aux_prediction().numpy() * std + mean
    # the square's position from the frame alone, to within a pixel or so (predicting the mean: ~3.7 px)
    assert np.sqrt(np.mean((predicted - state) ** 2)) < 1.5
    with pytest.raises(ValueError, match=r"aux_weight=1.0 needs aux_columns with policy_config.aux_dim=2"):
        train_policy(camera_store, policy_config, cfg, ratio=(1, 0))


def test_an_auxiliary_head_needs_a_keypoint_camera_policy():
    with pytest.raises(ValueError, match=r"aux_dim=3 needs a camera policy with image_encoder='keypoints'"):
        PolicyConfig(obs_dim=3, image_size=16, aux_dim=3)
    assert PolicyConfig(obs_dim=3, image_size=16, image_encoder="keypoints", aux_dim=3).aux_dim == 3


def test_the_learner_gives_a_keypoint_base_its_auxiliary_head(camera_store, tmp_path, monkeypatch):
    import shutil

    import tdagger_dist.actors.learner as learner_module
    from tdagger_dist.actors.learner import Learner

    run = tmp_path / "run"
    run.mkdir()
    shutil.copytree(camera_store.path, run / "store")
    monkeypatch.setattr(learner_module, "object_position_columns", lambda task: [0, 1])  # the square's x, y
    shape = {**SHAPE, "image_encoder": "keypoints", "image_keypoints": 4}
    learner = Learner(run, "StackCube-Green", policy={"name": "vla_flow", **shape}, threads=1)
    train = {"steps": 3, "batch_size": 8, "lr": 1e-3, "ratio": [1, 0], "aux_weight": 0.5}
    learner.train(0, train, seed=0)
    assert learner.config.aux_dim == 2 and learner.policy.aux_head is not None
    learner.train(1, {**train, "aux_weight": 0.0}, seed=0)  # a fine-tune keeps the head, without the loss
    assert learner.config.aux_dim == 2
    head = {k: v.clone() for k, v in learner.policy.aux_head.state_dict().items()}
    learner.train(2, train, seed=0)  # or with it: the head goes on learning
    assert any(not v.equal(head[k]) for k, v in learner.policy.aux_head.state_dict().items())
    plain = Learner(tmp_path / "run", "StackCube-Green", policy={"name": "vla_flow", **shape}, threads=1)
    plain.train(0, {**train, "aux_weight": 0.0}, seed=0)
    with pytest.raises(ValueError, match=r"finetune.aux_weight=0.5 needs a policy with an auxiliary head"):
        plain.train(1, train, seed=0)


def test_a_campaigns_auxiliary_loss_needs_the_keypoint_encoder():
    from pathlib import Path

    from tdagger_dist.campaign.config import load_config

    tiny = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
    with pytest.raises(ValueError, match=r"base.aux_weight=1.0 needs obs_mode='rgb' and policy.image_encoder="):
        load_config(tiny, ["obs_mode=rgb", "base.aux_weight=1.0"])
    with pytest.raises(ValueError, match=r"finetune.aux_weight=0.5 needs obs_mode='rgb'"):
        load_config(tiny, ["finetune.aux_weight=0.5", "policy.image_encoder=keypoints"])  # state observations
    ok = load_config(tiny, ["obs_mode=rgb", "camera_size=32", "policy.image_encoder=keypoints", "base.aux_weight=1"])
    assert ok.base.aux_weight == 1.0
    with pytest.raises(ValueError, match="aux_dim"):
        load_config(tiny, ["policy.aux_dim=3"])  # from the task, not a key
