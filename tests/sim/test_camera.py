"""``obs_mode="rgb"``: the proprioceptive vector and one fixed camera, rendered only when a frame is asked for."""

import numpy as np
import pytest

from tdagger_dist.sim.factory import make_env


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
