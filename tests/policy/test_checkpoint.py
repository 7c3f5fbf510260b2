import json
import os

import numpy as np
import pytest
import torch

from tdagger_dist.policy import (
    Normalizer,
    PolicyConfig,
    PolicyRunner,
    VLAFlowPolicy,
    load_checkpoint,
    load_runner,
    load_weights_bytes,
    load_weights_numpy,
    save_checkpoint,
    weights_to_bytes,
    weights_to_numpy,
)

INSTR = "stack the red cube on the green cube"


@pytest.fixture
def saved(tmp_path, small_policy, small_config, fitted_normalizer):
    path = save_checkpoint(
        tmp_path / "ckpt", small_policy, small_config, fitted_normalizer, version=3, extra={"round": 1}
    )
    return path


def obs_batch(config):
    return np.random.default_rng(5).normal(size=(6, config.obs_dim)).astype(np.float32)


def test_round_trip_gives_identical_actions(saved, small_policy, small_config, fitted_normalizer):
    assert sorted(os.listdir(saved)) == ["meta.json", "weights.safetensors"]  # no pickle anywhere
    policy, config, normalizer, meta = load_checkpoint(saved, obs_dim=small_config.obs_dim, act_dim=7)
    assert config == small_config and not policy.training
    assert meta["version"] == 3 and meta["extra"] == {"round": 1} and meta["policy"] == "vla_flow"
    assert normalizer.state_dict() == fitted_normalizer.state_dict()
    before = PolicyRunner(small_policy, fitted_normalizer, INSTR)
    after, _ = load_runner(saved, INSTR)
    obs = obs_batch(small_config)
    for kwargs in ({}, {"deterministic": False, "rng_seed": 11}):
        a0, z0 = before.act_chunk(obs, **kwargs)
        a1, z1 = after.act_chunk(obs, **kwargs)
        assert np.array_equal(a0, a1) and np.array_equal(z0, z1)


def test_a_camera_policy_round_trips(tmp_path, small_config, fitted_normalizer):
    config = small_config.model_copy(update={"image_size": 16, "image_patch": 8})
    torch.manual_seed(0)
    policy = VLAFlowPolicy(config).eval()
    path = save_checkpoint(tmp_path / "camera", policy, config, fitted_normalizer, version=0)
    loaded, loaded_config, _, meta = load_checkpoint(path)
    assert loaded_config == config and (meta["config"]["image_size"], meta["config"]["image_patch"]) == (16, 8)
    assert "image_stem.patchify.weight" in loaded.state_dict()
    obs = obs_batch(config)
    image = np.random.default_rng(6).integers(0, 256, size=(len(obs), 16, 16, 3), dtype=np.uint8)
    before = PolicyRunner(policy, fitted_normalizer, INSTR)
    after, _ = load_runner(path, INSTR)
    for kwargs in ({}, {"deterministic": False, "rng_seed": 11}):
        a0, z0 = before.act_chunk(obs, image=image, **kwargs)
        a1, z1 = after.act_chunk(obs, image=image, **kwargs)
        assert np.array_equal(a0, a1) and np.array_equal(z0, z1)


def test_a_checkpoint_from_before_camera_frames_loads_as_a_state_policy(saved, small_config):
    meta_path = saved / "meta.json"
    meta = json.loads(meta_path.read_text())
    assert (meta["config"].pop("image_size"), meta["config"].pop("image_patch")) == (0, 16)
    meta_path.write_text(json.dumps(meta))  # the meta as written before the image fields existed
    policy, config, _, _ = load_checkpoint(saved)
    assert config == small_config and config.image_size == 0 and policy.image_stem is None


def test_refuses_mismatched_dimensions(saved):
    with pytest.raises(ValueError, match=r"has obs_dim=40, but the caller expects obs_dim=41"):
        load_checkpoint(saved, obs_dim=41)
    with pytest.raises(ValueError, match=r"has act_dim=7, but the caller expects act_dim=8"):
        load_checkpoint(saved, act_dim=8)


def test_refuses_weights_that_do_not_fit_the_config(saved, fitted_normalizer):
    meta_path = saved / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["config"]["obs_dim"] = 41  # config (and normaliser) edited, weights still for obs_dim=40
    state = fitted_normalizer.state_dict()
    meta["normalizer"] = {**state, "obs_mean": state["obs_mean"] + [0.0], "obs_std": state["obs_std"] + [1.0]}
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"obs_encoder.weight: \(128, 40\) in .* vs \(128, 41\) expected"):
        load_checkpoint(saved)


def test_refuses_a_torn_pair_and_missing_files(saved, tmp_path):
    weights = saved / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(ValueError, match="does not match the SHA-256"):
        load_checkpoint(saved)
    with pytest.raises(FileNotFoundError, match="no checkpoint in"):
        load_checkpoint(tmp_path / "nowhere")


def test_save_validates(tmp_path, small_policy, small_config, fitted_normalizer):
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        save_checkpoint(tmp_path, small_policy, small_config, fitted_normalizer, version=0, extra={"x": object()})
    with pytest.raises(ValueError, match="version=-1"):
        save_checkpoint(tmp_path, small_policy, small_config, fitted_normalizer, version=-1)
    with pytest.raises(ValueError, match="is not the policy's config"):
        save_checkpoint(tmp_path, small_policy, PolicyConfig(obs_dim=3), fitted_normalizer, version=0)
    other = Normalizer().fit(np.arange(10.0).reshape(5, 2), np.zeros((5, 7)))
    with pytest.raises(ValueError, match=r"normaliser \(obs_dim=2"):
        save_checkpoint(tmp_path, small_policy, small_config, other, version=0)


def test_numpy_and_bytes_weight_transport(small_policy, small_config):
    torch.manual_seed(1)
    fresh = VLAFlowPolicy(small_config).eval()
    obs = torch.randn(2, small_config.obs_dim)
    instr = torch.randn(2, small_config.instruction_dim)
    weights = weights_to_numpy(small_policy)
    assert all(isinstance(v, np.ndarray) for v in weights.values())
    load_weights_numpy(fresh, weights)
    with torch.no_grad():
        assert torch.equal(fresh(obs, instr), small_policy(obs, instr))
    torch.manual_seed(2)
    other = VLAFlowPolicy(small_config).eval()
    load_weights_bytes(other, weights_to_bytes(small_policy))
    with torch.no_grad():
        assert torch.equal(other(obs, instr), small_policy(obs, instr))


def test_numpy_weights_are_checked(small_policy):
    weights = weights_to_numpy(small_policy)
    bad = dict(weights, **{"obs_encoder.weight": weights["obs_encoder.weight"][:, :-1]})
    with pytest.raises(ValueError, match=r"obs_encoder.weight: \(128, 39\) in weights vs \(128, 40\) expected"):
        load_weights_numpy(small_policy, bad)
    with pytest.raises(ValueError, match=r"missing \['bridge.norm.bias'\]"):
        load_weights_numpy(small_policy, {k: v for k, v in weights.items() if k != "bridge.norm.bias"})
    nan = dict(weights, **{"bridge.norm.bias": np.full_like(weights["bridge.norm.bias"], np.nan)})
    with pytest.raises(ValueError, match="'bridge.norm.bias' has non-finite values"):
        load_weights_numpy(small_policy, nan)
