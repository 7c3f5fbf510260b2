import numpy as np
import pytest
import torch

from tdagger_dist.policy import BridgeTap, PolicyConfig, PolicyRunner, VLAFlowPolicy

B = 3


def inputs(config, b=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, config.obs_dim, generator=g)
    instr = torch.randn(b, config.instruction_dim, generator=g)
    chunk = torch.randn(b, config.chunk, config.act_dim, generator=g)
    return obs, instr, chunk


def test_shapes(small_policy, small_config):
    c = small_config
    obs, instr, chunk = inputs(c)
    assert small_policy.bridge_features(obs, instr).shape == (B, c.d_model)
    actions, z = small_policy.predict_chunk(obs, instr)
    assert actions.shape == (B, c.chunk, c.act_dim) and z.shape == (B, c.d_model)
    mask = torch.ones(B, c.chunk, dtype=torch.bool)
    assert small_policy.flow_loss(obs, instr, chunk, mask).shape == (B,)
    assert small_policy(obs, instr).shape == (B, c.chunk, c.act_dim)
    # one instruction row broadcasts over the batch
    assert torch.equal(
        small_policy.bridge_features(obs, instr[:1]), small_policy.bridge_features(obs, instr[:1].expand(B, -1))
    )


def test_bad_shapes_raise_with_shapes(small_policy, small_config):
    obs, instr, chunk = inputs(small_config)
    with pytest.raises(ValueError, match=r"obs_n must have shape \(B, obs_dim=40\), got \(3, 39\)"):
        small_policy.bridge_features(obs[:, :-1], instr)
    with pytest.raises(ValueError, match=r"instr must have shape .* got \(2, 16\)"):
        small_policy.bridge_features(obs, instr[:2])
    mask = torch.ones(B, small_config.chunk, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"chunk must have shape \(B=3, H=10, A=7\), got \(3, 9, 7\)"):
        small_policy.flow_loss(obs, instr, chunk[:, :-1], mask)
    with pytest.raises(ValueError, match="mask must be bool"):
        small_policy.flow_loss(obs, instr, chunk, mask.float())


def test_deterministic_and_sampled_chunks(small_policy, small_config):
    obs, instr, _ = inputs(small_config)
    with torch.no_grad():
        a1, _ = small_policy.predict_chunk(obs, instr)
        a2, _ = small_policy.predict_chunk(obs, instr)
        s1, _ = small_policy.predict_chunk(obs, instr, deterministic=False, generator=torch.Generator().manual_seed(1))
        s1b, _ = small_policy.predict_chunk(obs, instr, deterministic=False, generator=torch.Generator().manual_seed(1))
        s2, _ = small_policy.predict_chunk(obs, instr, deterministic=False, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a1, a2)
    assert torch.equal(s1, s1b)
    assert not torch.allclose(s1, s2)
    assert not torch.allclose(s1, a1)


def test_bridge_tap_equals_bridge_features(small_policy, small_config):
    obs, instr, _ = inputs(small_config)
    with BridgeTap(small_policy, "bridge") as tap:
        z = small_policy.bridge_features(obs, instr)
        assert torch.equal(tap.last, z)
        _, z2 = small_policy.predict_chunk(obs[:1], instr[:1])
        assert torch.equal(tap.last, z2) and tap.calls == 2


def test_flow_loss_ignores_masked_steps(small_policy, small_config):
    c = small_config
    obs, instr, chunk = inputs(c)
    mask = torch.ones(B, c.chunk, dtype=torch.bool)
    mask[0, 6:] = False  # padding past an episode's end
    mask[1, :2] = False  # and a leading gap
    mask[2, :] = False  # nothing valid
    changed = chunk.clone()
    changed[~mask] = 100.0 * torch.randn(int((~mask).sum()), c.act_dim)

    def loss(x):
        return small_policy.flow_loss(obs, instr, x, mask, generator=torch.Generator().manual_seed(7))

    base = loss(chunk)
    assert torch.equal(base, loss(changed))
    assert base[2] == 0.0
    valid_changed = chunk.clone()
    valid_changed[0, 0] += 1.0
    assert not torch.equal(base[0], loss(valid_changed)[0])


def test_tiny_overfit_cuts_flow_loss_five_fold():
    torch.manual_seed(0)
    config = PolicyConfig(obs_dim=40)
    policy = VLAFlowPolicy(config)
    g = torch.Generator().manual_seed(0)
    obs, instr, chunk = inputs(config, b=64)
    mask = torch.ones(64, config.chunk, dtype=torch.bool)

    def evaluate():
        with torch.no_grad():
            return policy.flow_loss(obs, instr, chunk, mask, generator=torch.Generator().manual_seed(123)).mean().item()

    before = evaluate()
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    for _ in range(200):
        loss = policy.flow_loss(obs, instr, chunk, mask, generator=g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = evaluate()
    assert before / after > 5.0, (before, after)


# -- numpy runner -----------------------------------------------------------------------------------------
@pytest.fixture
def runner(small_policy, fitted_normalizer):
    return PolicyRunner(small_policy, fitted_normalizer, "pick up the red cube")


def test_runner_single_and_batch(runner, small_config):
    c = small_config
    obs = np.random.default_rng(0).normal(size=(4, c.obs_dim)).astype(np.float32)
    actions, bridge = runner.act_chunk(obs[0])
    assert actions.shape == (c.chunk, c.act_dim) and bridge.shape == (c.d_model,)
    assert actions.dtype == np.float32 and np.all(np.abs(actions) <= 1.0)
    batch_actions, batch_bridge = runner.act_chunk(obs)
    assert batch_actions.shape == (4, c.chunk, c.act_dim) and batch_bridge.shape == (4, c.d_model)
    np.testing.assert_allclose(batch_bridge[0], bridge, atol=1e-5)
    np.testing.assert_array_equal(runner.bridge(obs[0]), bridge)
    with pytest.raises(ValueError, match=r"obs must have shape"):
        runner.act_chunk(obs[None])


def test_runner_clips_to_action_bounds(small_policy, small_config):
    from tdagger_dist.policy import Normalizer

    wide = Normalizer().fit(np.random.default_rng(0).normal(size=(50, small_config.obs_dim)), 50 * np.eye(50, 7))
    actions, _ = PolicyRunner(small_policy, wide, "x").act_chunk(np.zeros(small_config.obs_dim), deterministic=False)
    assert np.all(actions >= -1.0) and np.all(actions <= 1.0)


def test_runner_seeds_and_mode(runner, small_config):
    obs = np.zeros(small_config.obs_dim, np.float32)
    d1, _ = runner.act_chunk(obs)
    assert np.array_equal(d1, runner.act_chunk(obs, rng_seed=5)[0])  # seed ignored when deterministic
    s1, _ = runner.act_chunk(obs, deterministic=False, rng_seed=3)
    assert np.array_equal(s1, runner.act_chunk(obs, deterministic=False, rng_seed=3)[0])
    assert not np.array_equal(s1, runner.act_chunk(obs, deterministic=False, rng_seed=4)[0])
    runner.policy.train()
    runner.act_chunk(obs)
    assert runner.policy.training  # the runner restores the module's mode


def test_runner_denoising_loss(runner, small_config):
    obs = np.zeros(small_config.obs_dim, np.float32)
    actions, _ = runner.act_chunk(obs)
    loss = runner.denoising_loss(obs, actions, rng_seed=1)
    assert loss.shape == () and np.isfinite(loss)
    assert loss == runner.denoising_loss(obs, actions, rng_seed=1)
    assert runner.denoising_loss(np.stack([obs, obs]), np.stack([actions, actions])).shape == (2,)


def test_runner_rejects_a_mismatched_normalizer(small_policy):
    from tdagger_dist.policy import Normalizer

    other = Normalizer().fit(np.zeros((3, 12)) + np.arange(3)[:, None], np.zeros((3, 7)))
    with pytest.raises(ValueError, match=r"normaliser \(obs_dim=12, act_dim=7\) does not match .*obs_dim=40"):
        PolicyRunner(small_policy, other, "x")
