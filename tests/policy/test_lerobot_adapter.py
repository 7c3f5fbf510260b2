import importlib.util
import subprocess
import sys

import pytest
import torch
from torch import nn

from tdagger_dist.policy import BridgeTap, MethodTap, lerobot_adapter
from tdagger_dist.policy.lerobot_adapter import INSTALL_HINT, lerobot_bridge_tap

HAS_LEROBOT = importlib.util.find_spec("lerobot") is not None


def test_absent_lerobot_raises_with_install_hint(hide_lerobot):
    with pytest.raises(ImportError, match=r"make setup EXTRAS=dev,lerobot"):
        lerobot_bridge_tap(object())
    assert "EXTRAS=dev,lerobot" in INSTALL_HINT


class FakeACTEncoder(nn.Module):  # sequence-first like lerobot's ACTEncoder: (S, B, d) -> (S, B, d)
    def forward(self, x):
        return x * 2


class FakeACT(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = FakeACTEncoder()

    def forward(self, tokens):
        return self.encoder(tokens)


class FakeACTPolicy(nn.Module):
    name = "act"

    def __init__(self):
        super().__init__()
        self.model = FakeACT()


class FakeDiffusionModel(nn.Module):
    def _prepare_global_conditioning(self, batch):
        return batch["observation.state"].flatten(1)


class FakeDiffusionPolicy(nn.Module):
    name = "diffusion"

    def __init__(self):
        super().__init__()
        self.diffusion = FakeDiffusionModel()


def test_selection_logic_with_stand_ins(monkeypatch):
    monkeypatch.setattr(lerobot_adapter, "require_lerobot", lambda: None)
    act = FakeACTPolicy()
    tap = lerobot_bridge_tap(act)
    assert isinstance(tap, BridgeTap)
    tokens = torch.randn(6, 2, 8)  # (S, B, d)
    act.model(tokens)
    assert torch.equal(tap.last, (2 * tokens).mean(dim=0))  # (B, d)
    diffusion = FakeDiffusionPolicy()
    tap = lerobot_bridge_tap(diffusion)
    assert isinstance(tap, MethodTap)
    state = torch.randn(2, 2, 3)  # (B, n_obs_steps, state_dim)
    out = diffusion.diffusion._prepare_global_conditioning({"observation.state": state})
    assert torch.equal(tap.last, out) and out.shape == (2, 6)
    with pytest.raises(ValueError, match=r"no documented bridge for lerobot policy 'pi0'.*\['act', 'diffusion'\]"):
        lerobot_bridge_tap(type("P", (), {"name": "pi0"})())


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
def test_act_tap_on_real_lerobot():
    from tdagger_dist.extras.lerobot import import_lerobot

    import_lerobot("lerobot.policies.act.modeling_act")  # torchvision's operators first
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    config = ACTConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(6,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(10,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
        chunk_size=10,
        n_action_steps=5,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,  # no hub download
    )
    policy = ACTPolicy(config).eval()
    batch = {"observation.state": torch.randn(3, 6), "observation.environment_state": torch.randn(3, 10)}
    with lerobot_bridge_tap(policy) as tap, torch.no_grad():
        policy.model(batch)
    assert tap.last.shape == (3, 32)


def test_policy_package_does_not_import_ray():
    code = "import sys, tdagger_dist.policy, tdagger_dist.policy.lerobot_adapter; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
def test_the_lerobot_act_campaign_policy_keeps_the_policy_protocol():
    from tdagger_dist.policy import PolicyConfig, make_policy

    policy = make_policy("lerobot_act", PolicyConfig(obs_dim=12, d_model=32, n_heads=2, n_layers=1))
    obs, instr = torch.randn(5, 12), torch.randn(1, 64)
    chunk, z = policy.predict_chunk(obs, instr)
    assert chunk.shape == (5, 10, 7) and z.shape == (5, 32)
    assert torch.equal(policy.bridge_features(obs, instr), z)  # the tap's feature of the same forward
    mask = torch.ones(5, 10, dtype=torch.bool)
    mask[0, 3:] = False
    target = chunk.detach().clone()
    target[0, 3:] = float("nan")  # padding: never read
    loss = policy.flow_loss(obs, instr, target, mask)
    assert loss.shape == (5,) and torch.allclose(loss, torch.zeros(5), atol=1e-6)  # its own chunk: no error
    with pytest.raises(ValueError, match=r"chunk must have shape \(B=5, H=10, A=7\)"):
        policy.flow_loss(obs, instr, chunk[:, :4], mask)
    with pytest.raises(ValueError, match=r"obs_n must have shape \(B, obs_dim=12\)"):
        policy.predict_chunk(torch.randn(5, 11), instr)


def test_the_lerobot_act_policy_without_the_route_names_it(hide_lerobot):
    from tdagger_dist.policy import PolicyConfig, make_policy

    with pytest.raises(ImportError, match="make setup EXTRAS=dev,lerobot"):
        make_policy("lerobot_act", PolicyConfig(obs_dim=12))


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
def test_the_lerobot_diffusion_campaign_policy_keeps_the_policy_protocol():
    from tdagger_dist.policy import PolicyConfig, make_policy

    policy = make_policy("lerobot_diffusion", PolicyConfig(obs_dim=12, d_model=32, n_heads=2, flow_steps=4))
    assert policy.horizon == 12  # chunk 10 rounded up to the U-Net's factor 4
    obs, instr = torch.randn(3, 12), torch.randn(1, 64)
    chunk, z = policy.predict_chunk(obs, instr)
    assert chunk.shape == (3, 10, 7) and z.shape == (3, 24)  # the global conditioning: both state inputs
    assert torch.equal(policy.predict_chunk(obs, instr)[0], chunk)  # deterministic: DDIM from zero noise
    assert torch.equal(policy.bridge_features(obs, instr), z)
    mask = torch.ones(3, 10, dtype=torch.bool)
    mask[1, 6:] = False
    target = torch.randn(3, 10, 7)
    other = target.clone()
    other[1, 6:] = 1e3  # only where masked
    seeded = [torch.Generator().manual_seed(0) for _ in range(2)]
    losses = [policy.flow_loss(obs, instr, t, mask, generator=g) for t, g in zip((target, other), seeded, strict=True)]
    assert losses[0].shape == (3,) and torch.equal(losses[0], losses[1])  # padded values never matter
    with pytest.raises(ValueError, match=r"mask must be bool of shape \(B=3, H=10\)"):
        policy.flow_loss(obs, instr, target, mask[:, :5])


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
@pytest.mark.parametrize("name", ["lerobot_act", "lerobot_diffusion"])
def test_the_lerobot_policies_refuse_camera_frames(name):
    from tdagger_dist.policy import PolicyConfig, make_policy

    config = PolicyConfig(obs_dim=12, d_model=32, n_heads=2, n_layers=1, flow_steps=2)
    policy = make_policy(name, config)
    obs, instr = torch.randn(2, 12), torch.randn(1, 64)
    image = torch.zeros(2, 16, 16, 3, dtype=torch.uint8)
    chunk, mask = torch.zeros(2, 10, 7), torch.ones(2, 10, dtype=torch.bool)
    refused = r"only supported by vla_flow so far: .*image_size=0 and an image of shape \(2, 16, 16, 3\)"
    for call in (
        lambda: policy.bridge_features(obs, instr, image=image),
        lambda: policy.predict_chunk(obs, instr, image=image),
        lambda: policy(obs, instr, image),
        lambda: policy.flow_loss(obs, instr, chunk, mask, image=image),
    ):
        with pytest.raises(ValueError, match=refused):
            call()
    assert policy.predict_chunk(obs, instr, image=None)[0].shape == (2, 10, 7)  # image=None: a state policy
    camera = make_policy(name, config.model_copy(update={"image_size": 16}))
    with pytest.raises(ValueError, match=r"only supported by vla_flow so far: .*image_size=16 and no image"):
        camera.predict_chunk(obs, instr)
