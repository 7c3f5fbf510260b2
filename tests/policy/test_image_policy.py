import warnings

import numpy as np
import pytest
import torch

from tdagger_dist.policy import BridgeTap, PolicyConfig, PolicyRunner, VLAFlowPolicy

B, S, PATCH = 4, 16, 8  # a 16 x 16 frame in 8 x 8 patches: 4 image tokens


@pytest.fixture
def camera_config(small_config) -> PolicyConfig:
    return small_config.model_copy(update={"image_size": S, "image_patch": PATCH})


@pytest.fixture
def camera_policy(camera_config) -> VLAFlowPolicy:
    torch.manual_seed(0)
    return VLAFlowPolicy(camera_config).eval()


def inputs(config, b=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, config.obs_dim, generator=g)
    instr = torch.randn(b, config.instruction_dim, generator=g)
    image = torch.randint(0, 256, (b, config.image_size, config.image_size, 3), generator=g, dtype=torch.uint8)
    chunk = torch.randn(b, config.chunk, config.act_dim, generator=g)
    return obs, instr, image, chunk


def test_config_counts_the_image_tokens(camera_config):
    c = camera_config
    assert (c.n_image_tokens, c.n_tokens) == (4, c.n_obs_tokens + 1 + 4) == (4, 9)
    assert c.image_token_slice == slice(5, 9)  # after the 4 obs tokens and the instruction token
    assert PolicyConfig(obs_dim=3, image_size=64).n_tokens == 4 + 1 + 16
    state = PolicyConfig(obs_dim=3)
    assert (state.n_image_tokens, state.n_tokens, state.image_token_slice) == (0, 5, slice(5, 5))


def test_shapes_with_images(camera_policy, camera_config):
    c = camera_config
    obs, instr, image, chunk = inputs(c)
    assert camera_policy.bridge_features(obs, instr, image=image).shape == (B, c.d_model)
    actions, z = camera_policy.predict_chunk(obs, instr, image=image)
    assert actions.shape == (B, c.chunk, c.act_dim) and z.shape == (B, c.d_model)
    mask = torch.ones(B, c.chunk, dtype=torch.bool)
    assert camera_policy.flow_loss(obs, instr, chunk, mask, image=image).shape == (B,)
    assert torch.equal(camera_policy(obs, instr, image), actions)  # forward takes the frame positionally
    # float32 frames already in [0, 1] are the uint8 frames / 255
    torch.testing.assert_close(camera_policy.bridge_features(obs, instr, image=image.float() / 255.0), z)


def test_the_bridge_feature_depends_on_the_image(camera_policy, camera_config):
    obs, instr, image, _ = inputs(camera_config)
    other = inputs(camera_config, seed=1)[2]
    with torch.no_grad():
        z = camera_policy.bridge_features(obs, instr, image=image)
        z_other = camera_policy.bridge_features(obs, instr, image=other)
        z_again = camera_policy.bridge_features(obs, instr, image=image.clone())
    assert torch.equal(z, z_again)
    assert (z - z_other).abs().amax(dim=1).min() > 1e-3  # every row moved, with obs and instruction fixed


def test_the_trunk_tap_returns_the_image_patch_tokens(camera_policy, camera_config):
    c = camera_config
    obs, instr, image, _ = inputs(c)
    flipped = image.flip(2)  # mirror every frame left-right
    with BridgeTap(camera_policy, "trunk") as tap, torch.no_grad():
        camera_policy.predict_chunk(obs, instr, image=image)
        tokens = tap.value()
        camera_policy.predict_chunk(obs, instr, image=flipped)
        tokens_flipped = tap.value()
    assert tokens.shape == (B, c.n_tokens, c.d_model)
    patches, flipped_patches = tokens[:, c.image_token_slice], tokens_flipped[:, c.image_token_slice]
    assert patches.shape == (B, c.n_image_tokens, c.d_model)
    assert not torch.allclose(patches, flipped_patches)
    with BridgeTap(camera_policy, "image_stem") as stem, torch.no_grad():
        camera_policy.bridge_features(obs, instr, image=image)
    assert stem.value().shape == (B, c.n_image_tokens, c.d_model)  # the trunk's input patch tokens, row-major


def test_image_errors_name_the_expected_and_given_shapes(camera_policy, small_policy, camera_config):
    obs, instr, image, chunk = inputs(camera_config)
    mask = torch.ones(B, camera_config.chunk, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"image must have shape \(B=4, 16, 16, 3\) \(image_size=16\), got None"):
        camera_policy.bridge_features(obs, instr)
    with pytest.raises(ValueError, match=r"image must have shape \(B=4, 16, 16, 3\) .*got \(4, 16, 16, 4\)"):
        camera_policy.predict_chunk(obs, instr, image=torch.zeros(B, S, S, 4, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"image must have shape \(B=4, 16, 16, 3\) .*got \(3, 16, 16, 3\)"):
        camera_policy.flow_loss(obs, instr, chunk, mask, image=image[:3])
    with pytest.raises(ValueError, match=r"image must have shape \(B=4, .*got \(4, 3, 16, 16\)"):
        camera_policy.bridge_features(obs, instr, image=image.permute(0, 3, 1, 2))  # channels-first is refused
    with pytest.raises(ValueError, match=r"None for a state policy \(image_size=0\), got shape \(4, 16, 16, 3\)"):
        small_policy.bridge_features(obs, instr, image=image)
    with pytest.raises(ValueError, match=r"float32 image must lie in \[0, 1\] .*got \[0.0, 255.0\]"):
        camera_policy.bridge_features(obs, instr, image=torch.linspace(0.0, 255.0, B * S * S * 3).view(B, S, S, 3))
    with pytest.raises(ValueError, match=r"image must be uint8 \(0..255\) or float32 in \[0, 1\], got torch.float64"):
        camera_policy.bridge_features(obs, instr, image=image.double() / 255.0)


def test_a_state_policy_keeps_its_parameters(small_config):
    # Pinned from the policy before camera frames existed (same small config): 47 tensors, 86,086 parameters.
    torch.manual_seed(0)
    state = VLAFlowPolicy(small_config)
    torch.manual_seed(0)
    explicit = VLAFlowPolicy(small_config.model_copy(update={"image_size": 0, "image_patch": 4}))
    assert state.image_stem is None
    names = list(state.state_dict())
    assert len(names) == 47 and sum(p.numel() for p in state.parameters()) == 86_086
    top = {"obs_encoder", "instruction_proj", "pos_embed", "trunk", "bridge", "action_expert"}
    assert {n.split(".")[0] for n in names} == top
    assert names == list(explicit.state_dict())
    assert all(torch.equal(state.state_dict()[k], v) for k, v in explicit.state_dict().items())


def test_a_camera_policy_adds_only_the_stem_and_longer_positions(small_config, camera_config):
    state, camera = VLAFlowPolicy(small_config), VLAFlowPolicy(camera_config)
    shapes = {k: tuple(v.shape) for k, v in state.state_dict().items()}
    camera_shapes = {k: tuple(v.shape) for k, v in camera.state_dict().items()}
    d = camera_config.d_model
    assert {k: v for k, v in camera_shapes.items() if k not in shapes} == {
        "image_stem.conv.weight": (32, 3, 4, 4),
        "image_stem.conv.bias": (32,),
        "image_stem.patchify.weight": (d, 32, PATCH // 4, PATCH // 4),
        "image_stem.patchify.bias": (d,),
    }
    changed = {k for k in shapes if shapes[k] != camera_shapes[k]}
    assert changed == {"pos_embed"} and camera_shapes["pos_embed"] == (1, 9, d)


def test_tiny_overfit_tells_two_frames_apart():
    # Identical obs and instruction, different frames and opposite target chunks: only the image can separate them.
    torch.manual_seed(0)
    config = PolicyConfig(
        obs_dim=8, d_model=32, n_heads=2, instruction_dim=16, flow_steps=4, image_size=16, image_patch=8
    )
    policy = VLAFlowPolicy(config)
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (2, 16, 16, 3), generator=g, dtype=torch.uint8)
    targets = torch.stack([torch.full((config.chunk, config.act_dim), v) for v in (0.8, -0.8)])  # (2, H, A)
    reps = 8  # each pair 8 times per batch: more noise draws per step
    obs = torch.randn(1, config.obs_dim, generator=g).expand(2 * reps, -1)
    instr = torch.randn(1, config.instruction_dim, generator=g)
    image, chunk = frames.repeat(reps, 1, 1, 1), targets.repeat(reps, 1, 1)
    mask = torch.ones(2 * reps, config.chunk, dtype=torch.bool)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(200):
        loss = policy.flow_loss(obs, instr, chunk, mask, image=image, generator=g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        predicted, _ = policy.eval().predict_chunk(obs[:2], instr, image=frames)  # (2, H, A)
    dist = torch.cdist(predicted.flatten(1), targets.flatten(1))  # (2 predictions, 2 targets)
    assert dist[0, 0] < dist[0, 1] and dist[1, 1] < dist[1, 0], dist
    separation = float(torch.dist(targets[0], targets[1]))  # 1.6 * sqrt(70) = 13.4
    assert float(dist.diagonal().max()) < 0.25 * separation, dist  # near its own target, not merely nearer


# -- numpy runner -----------------------------------------------------------------------------------------
@pytest.fixture
def camera_runner(camera_policy, fitted_normalizer):
    return PolicyRunner(camera_policy, fitted_normalizer, "pick up the red cube")


def frames(b, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(b, S, S, 3), dtype=np.uint8)


def test_runner_single_and_batch_with_images(camera_runner, camera_config):
    c = camera_config
    obs = np.random.default_rng(0).normal(size=(B, c.obs_dim)).astype(np.float32)
    image = frames(B)
    actions, bridge = camera_runner.act_chunk(obs[0], image=image[0])
    assert actions.shape == (c.chunk, c.act_dim) and bridge.shape == (c.d_model,)
    batch_actions, batch_bridge = camera_runner.act_chunk(obs, image=image)
    assert batch_actions.shape == (B, c.chunk, c.act_dim) and batch_bridge.shape == (B, c.d_model)
    np.testing.assert_allclose(batch_bridge[0], bridge, atol=1e-5)
    np.testing.assert_array_equal(camera_runner.bridge(obs[0], image=image[0]), bridge)
    assert not np.allclose(camera_runner.bridge(obs[0], image=image[1]), bridge)
    loss = camera_runner.denoising_loss(obs[0], actions, rng_seed=1, image=image[0])
    assert loss.shape == () and np.isfinite(loss)
    assert camera_runner.denoising_loss(obs, batch_actions, image=image).shape == (B,)


def test_runner_shares_frame_memory_and_accepts_read_only_frames(camera_runner, camera_config):
    obs = np.zeros(camera_config.obs_dim, np.float32)
    image = frames(1)[0]
    assert np.shares_memory(camera_runner._image_tensor(image, 1, True).numpy(), image)  # torch.from_numpy, no copy
    image.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns on non-writable numpy memory; the runner copies instead
        readonly, _ = camera_runner.act_chunk(obs, image=image)
    np.testing.assert_array_equal(readonly, camera_runner.act_chunk(obs, image=image.copy())[0])


def test_runner_image_errors(camera_runner, runner_state, camera_config):
    obs = np.zeros((B, camera_config.obs_dim), np.float32)
    image = frames(B)
    with pytest.raises(ValueError, match=r"shape \(16, 16, 3\) for a single obs .*got \(1, 16, 16, 3\)"):
        camera_runner.act_chunk(obs[0], image=image[:1])
    with pytest.raises(ValueError, match=r"shape \(4, 16, 16, 3\) for a batch of B=4 obs .*got \(16, 16, 3\)"):
        camera_runner.bridge(obs, image=image[0])
    with pytest.raises(ValueError, match=r"image must have shape \(16, 16, 3\) for a single obs .*, got None"):
        camera_runner.act_chunk(obs[0])
    with pytest.raises(ValueError, match=r"must be None for a state policy \(image_size=0\), got shape \(16, 16, 3\)"):
        runner_state.act_chunk(obs[0], image=image[0])


@pytest.fixture
def runner_state(small_policy, fitted_normalizer):
    return PolicyRunner(small_policy, fitted_normalizer, "pick up the red cube")
