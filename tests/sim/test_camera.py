"""``obs_mode="rgb"``: the proprioceptive vector and one fixed camera, rendered only when a frame is asked for."""

import numpy as np
import pytest

from tdagger_dist.sim.factory import make_env

pytestmark = pytest.mark.xdist_group("test_camera")  # one xdist worker: module fixtures built once


@pytest.fixture(scope="module")
def rgb_env():
    env = make_env("StackCube-Size", "ood", obs_mode="rgb", camera_size=32)
    yield env
    env.close()


def test_rgb_mode_keeps_the_proprioceptive_part_and_drops_what_the_camera_shows(rgb_env):
    state = make_env("StackCube-Size", "ood")
    try:
        obs_rgb, obs_state = rgb_env.reset(5), state.reset(5)
        # qpos 9 + qvel 9 + TCP pose 7; the state vector adds the cubes' poses, offsets and sizes
        assert rgb_env.obs_dim == obs_rgb.shape[0] == 25 and state.obs_dim == obs_state.shape[0] == 50
        np.testing.assert_array_equal(obs_rgb, obs_state[:25])  # the same robot, in the same order
    finally:
        state.close()


def test_frames_come_on_demand_and_show_the_current_state(rgb_env):
    rgb_env.reset(5)
    frame = rgb_env.image()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 0  # a scene, not a blank
    cached = rgb_env.raw._last_sensor_data
    for _ in range(3):
        rgb_env.step(np.full(7, 0.5, dtype=np.float32))  # the arm moves
    assert rgb_env.raw._last_sensor_data is cached  # stepping rendered nothing
    assert not np.array_equal(rgb_env.image(), frame)  # a new frame shows the moved arm
    again = rgb_env.image()
    np.testing.assert_array_equal(rgb_env.image(), again)  # same state, same frame


def test_bad_observation_settings_raise_naming_the_value():
    with pytest.raises(ValueError, match=r"obs_mode='depth' must be one of \['state', 'rgb'\]"):
        make_env("StackCube-Green", "id", obs_mode="depth")
    with pytest.raises(ValueError, match=r"camera_size=4 must be an integer in \[8, 512\]"):
        make_env("StackCube-Green", "id", obs_mode="rgb", camera_size=4)
    env = make_env("StackCube-Green", "id")
    try:
        with pytest.raises(ValueError, match="image\\(\\) needs obs_mode='rgb'"):
            env.image()
    finally:
        env.close()


def test_oracle_demos_render_a_frame_every_stride_steps(rgb_env):
    from tdagger_dist.core.episode import EpisodeId
    from tdagger_dist.sim.demos import oracle_to_episode
    from tdagger_dist.sim.factory import run_oracle_episode

    run = run_oracle_episode(rgb_env, 3, record_state=True, image_stride=5)
    assert run.image.shape == (run.length, 32, 32, 3)
    np.testing.assert_array_equal(run.image_mask, np.arange(run.length) % 5 == 0)
    assert not run.image[~run.image_mask].any() and run.image[run.image_mask].std() > 0
    ep = oracle_to_episode(run, episode_id=EpisodeId("c", 0, 0, 0, 0), source="id_demo", task="StackCube-Size",
                           condition="ood", seed=3, instruction="x")  # fmt: skip
    assert ep.image_size == (32, 32)
    state = make_env("StackCube-Size", "ood")
    try:
        with pytest.raises(ValueError, match="image_stride=5 needs a camera env"):
            run_oracle_episode(state, 3, image_stride=5)
    finally:
        state.close()


def test_a_camera_policy_sees_a_frame_at_every_query_and_its_suffix_keeps_one_per_block(rgb_env):
    from tdagger_dist.core.episode import EpisodeId
    from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner, make_policy
    from tdagger_dist.rollouts.acquisition import fixed_step_rule
    from tdagger_dist.rollouts.autonomous import run_rollout
    from tdagger_dist.rollouts.gated import run_gated_episode, to_episode

    config = PolicyConfig(obs_dim=rgb_env.obs_dim, d_model=32, n_heads=2, image_size=32, image_patch=8)
    two = np.asarray([[0.0], [1.0]], np.float32)
    norm = Normalizer().fit(np.zeros((2, config.obs_dim), np.float32) + two, np.zeros((2, 7), np.float32) + two)
    runner = PolicyRunner(make_policy("vla_flow", config).eval(), norm, "stack")
    seen = []
    original = runner.act_chunk

    def spy(obs, deterministic=True, rng_seed=None, *, image=None):
        seen.append(image)
        return original(obs, deterministic, rng_seed, image=image)

    runner.act_chunk = spy
    renders, render = [], rgb_env.image
    rgb_env.image = lambda: renders.append(1) or render()  # counts the frames rendered
    try:
        ep = run_gated_episode(rgb_env, runner, fixed_step_rule(10), 4, execute=5)
    finally:
        del rgb_env.image
    assert ep.takeover_step == 10 and all(f is not None and f.shape == (32, 32, 3) for f in seen)
    assert len(renders) == ep.image_mask.sum()  # one render per kept frame: the takeover step's is not redone
    want = np.zeros(ep.length, bool)
    want[[0, 5]] = True  # the policy's queries
    want[10:15] = True  # its predictions at the expert's first block (FTA's agreement)
    want[15::5] = True  # then one frame per block of the expert suffix
    np.testing.assert_array_equal(ep.image_mask, want)
    stored = to_episode(ep, episode_id=EpisodeId("c", 0, 0, 0, 0), task="StackCube-Size", condition="ood",
                        instruction="x", policy_version=0)  # fmt: skip
    assert stored.image_size == (32, 32) and stored.source == "correction"
    every = run_gated_episode(rgb_env, runner, fixed_step_rule(10), 4, execute=5, image_stride=1)
    assert every.image_mask[10:].all() and every.image_mask[:10].sum() == 2  # the suffix keeps every frame
    seen.clear()
    r = run_rollout(rgb_env, runner, 4, execute=5)
    assert len(seen) == len(r.query_steps) and all(f is not None for f in seen)
    state = make_env("StackCube-Size", "ood")
    try:
        with pytest.raises(ValueError, match="takes 32x32 camera frames but the env has obs_mode='state'"):
            run_rollout(state, runner, 4, execute=5)
    finally:
        state.close()
