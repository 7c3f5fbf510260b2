"""The keypoint image stem: spatial-softmax coordinates, its config rules, and a camera policy built on it."""

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from torch import nn

from tdagger_dist.policy import PolicyConfig, PolicyRunner, VLAFlowPolicy
from tdagger_dist.policy.checkpoint import load_runner, save_checkpoint
from tdagger_dist.policy.model import ImageStem, KeypointStem

S = 16


@pytest.fixture
def kp_config(small_config) -> PolicyConfig:
    return small_config.model_copy(
        update={"image_size": S, "image_encoder": "keypoints", "image_keypoints": 6, "image_tokens": 3}
    )


class _FixedMaps(nn.Module):
    """Stands in for the convolutions: returns the given (B, K, h, w) maps, whatever the frame."""

    def __init__(self, maps: torch.Tensor) -> None:
        super().__init__()
        self.maps = maps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.maps


def test_a_sharp_peak_gives_the_coordinates_of_its_cell():
    stem = KeypointStem(d_model=8, keypoints=2, tokens=1)
    maps = torch.zeros(1, 2, 5, 9)
    maps[0, 0, 0, 0] = 100.0  # top-left corner
    maps[0, 1, 4, 6] = 100.0  # bottom row, column 6 of 9: x = -1 + 6 * 2/8 = 0.5
    stem.convs = _FixedMaps(maps)
    points = stem.keypoints_of(torch.zeros(1, S, S, 3))
    assert points.shape == (1, 2, 2)
    assert points[0].flatten().tolist() == pytest.approx([-1.0, -1.0, 0.5, 1.0], abs=1e-4)


def test_flat_maps_give_the_centre_and_every_keypoint_stays_in_the_frame():
    stem = KeypointStem(d_model=8, keypoints=3, tokens=2)
    stem.convs = _FixedMaps(torch.zeros(2, 3, 4, 4))
    assert stem.keypoints_of(torch.zeros(2, S, S, 3)).abs().max() < 1e-6
    torch.manual_seed(0)
    real = KeypointStem(d_model=8, keypoints=3, tokens=2)
    frames = torch.randint(0, 256, (4, S, S, 3), dtype=torch.uint8)
    points = real.keypoints_of(frames)
    assert points.shape == (4, 3, 2) and points.abs().max() <= 1.0
    assert real(frames).shape == (4, 2, 8)  # (B, tokens, d)


def test_config_rules_for_the_keypoint_encoder(kp_config):
    assert (kp_config.n_image_tokens, kp_config.n_tokens) == (3, kp_config.n_obs_tokens + 1 + 3)
    assert kp_config.image_token_slice == slice(kp_config.n_obs_tokens + 1, kp_config.n_tokens)
    # the patch size does not constrain a keypoint policy; the two stride-2 convolutions want a multiple of 4
    assert PolicyConfig(obs_dim=3, image_size=20, image_patch=16, image_encoder="keypoints").n_image_tokens == 4
    with pytest.raises(ValidationError, match=r"image_size=18 must be a multiple of 4 for image_encoder='keypoints'"):
        PolicyConfig(obs_dim=3, image_size=18, image_encoder="keypoints")
    with pytest.raises(ValidationError, match="image_encoder"):
        PolicyConfig(obs_dim=3, image_size=16, image_encoder="resnet")
    assert PolicyConfig(obs_dim=3, image_encoder="keypoints").n_image_tokens == 0  # no camera: no image tokens


def test_a_keypoint_policy_trains_reads_its_frame_and_survives_a_checkpoint(kp_config, fitted_normalizer, tmp_path):
    torch.manual_seed(0)
    policy = VLAFlowPolicy(kp_config)
    assert isinstance(policy.image_stem, KeypointStem) and not isinstance(policy.image_stem, ImageStem)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(5, kp_config.obs_dim, generator=g)
    instr = torch.randn(5, kp_config.instruction_dim, generator=g)
    image = torch.randint(0, 256, (5, S, S, 3), generator=g, dtype=torch.uint8)
    chunk = torch.randn(5, kp_config.chunk, kp_config.act_dim, generator=g)
    loss = policy.flow_loss(obs, instr, chunk, torch.ones(5, kp_config.chunk, dtype=torch.bool), image=image)
    loss.mean().backward()
    assert policy.image_stem.convs[0].weight.grad.abs().sum() > 0  # the frame reaches the loss
    policy.eval()
    z = policy.bridge_features(obs, instr, image=image)
    z_other = policy.bridge_features(obs, instr, image=torch.flip(image, dims=[1]))
    assert z.shape == (5, kp_config.d_model) and not torch.allclose(z, z_other)
    save_checkpoint(tmp_path / "kp", policy, kp_config, fitted_normalizer, version=0)
    loaded, meta = load_runner(tmp_path / "kp", "pick")
    assert meta["config"]["image_encoder"] == "keypoints" and loaded.config == kp_config
    before = PolicyRunner(policy, fitted_normalizer, "pick")
    frames = image.numpy()
    a0, z0 = before.act_chunk(obs.numpy() * 0.1, image=frames)
    a1, z1 = loaded.act_chunk(obs.numpy() * 0.1, image=frames)
    assert np.array_equal(a0, a1) and np.array_equal(z0, z1)


def test_a_keypoint_policys_scalar_temperature_survives_the_collectors_plain_array_message(kp_config):
    from tdagger_dist.policy.checkpoint import load_weights_numpy, weights_to_numpy

    torch.manual_seed(0)
    sender, receiver = VLAFlowPolicy(kp_config), VLAFlowPolicy(kp_config)
    with torch.no_grad():
        sender.image_stem.log_temperature.fill_(0.25)
    arrays = weights_to_numpy(sender)
    assert arrays["image_stem.log_temperature"].shape == ()  # a 0-d parameter
    load_weights_numpy(receiver, arrays)  # as a collector installs the policy it is sent
    assert float(receiver.image_stem.log_temperature) == 0.25
