import pytest

from tdagger_dist.experts.keys import input_to_action


def test_nothing_held_is_a_zero_motion_with_the_gripper_command():
    assert input_to_action([], gripper=1.0) == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert input_to_action([], gripper=-1) == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("ArrowUp", [0.5, 0, 0]),
        ("ArrowDown", [-0.5, 0, 0]),
        ("ArrowLeft", [0, 0.5, 0]),
        ("ArrowRight", [0, -0.5, 0]),
        ("ShiftRight", [0, 0, 0.5]),
        ("ShiftLeft", [0, 0, -0.5]),
    ],
)
def test_each_key_moves_one_axis_at_the_default_speed(key, expected):
    assert input_to_action([key], gripper=1.0) == [*expected, 0.0, 0.0, 0.0, 1.0]


def test_keys_combine_opposites_cancel_and_duplicates_count_once():
    assert input_to_action(["ArrowUp", "ArrowLeft", "ShiftLeft"], gripper=-1.0, speed=1.0) == [
        1.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0,
    ]  # fmt: skip
    assert input_to_action(["ArrowUp", "ArrowDown"], gripper=1.0) == [0.0] * 6 + [1.0]
    assert input_to_action(["ArrowUp", "ArrowUp"], gripper=1.0, speed=0.25)[0] == 0.25


def test_unknown_keys_are_ignored():
    assert input_to_action(["KeyQ", "Space", "nonsense", "ArrowRight"], gripper=1.0) == [
        0.0, -0.5, 0.0, 0.0, 0.0, 0.0, 1.0,
    ]  # fmt: skip


def test_left_stick_is_y_and_x_right_stick_is_z():
    # stick right (+axes[0]) is -y, stick up (-axes[1]) is +x, right stick up (-axes[3]) is +z; axes[2] unused
    action = input_to_action([], [0.8, -0.4, 0.9, -0.6], gripper=1.0, speed=0.5)
    assert action[:3] == pytest.approx([0.2, -0.4, 0.3])
    assert action[3:] == [0.0, 0.0, 0.0, 1.0]


def test_stick_dead_zone():
    assert input_to_action([], [0.14, -0.149, 0.0, 0.1], gripper=1.0) == [0.0] * 6 + [1.0]
    assert input_to_action([], [0.15], gripper=1.0)[1] == pytest.approx(-0.075)


def test_keys_and_sticks_add_and_clip():
    action = input_to_action(["ArrowUp"], [0.0, -1.0], gripper=1.0, speed=0.75)  # 0.75 + 0.75 -> 1
    assert action[0] == 1.0
    action = input_to_action(["ArrowUp"], [0.0, 0.5], gripper=1.0, speed=1.0)  # 1 - 0.5
    assert action[0] == pytest.approx(0.5)


def test_dpad_buttons_are_arrows_and_button_0_is_not_mapped():
    # buttons: 0 (A) pressed, 12 (up) pressed, 15 (right) at 0.9
    buttons = [1.0] + [0.0] * 11 + [True, False, 0.0, 0.9]
    assert input_to_action([], (), buttons, gripper=-1.0) == [0.5, -0.5, 0.0, 0.0, 0.0, 0.0, -1.0]
    # the d-pad and its arrow key held together count once
    assert input_to_action(["ArrowUp"], (), buttons, gripper=-1.0)[0] == 0.5


def test_the_action_stays_in_range():
    action = input_to_action(list("abc") + ["ArrowUp", "ShiftRight"], [-5.0, -5.0, 0.0, -5.0], gripper=1.0, speed=1)
    assert all(-1.0 <= v <= 1.0 for v in action)
    assert action == [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0]


@pytest.mark.parametrize("speed", [0, -0.5, 1.5, float("nan"), True, "0.5"])
def test_speed_out_of_range_raises_naming_it(speed):
    with pytest.raises(ValueError, match=f"speed={speed!r}".replace("(", r"\(").replace(")", r"\)")):
        input_to_action(["ArrowUp"], gripper=1.0, speed=speed)


@pytest.mark.parametrize("gripper", [2.0, -1.5, float("nan")])
def test_gripper_out_of_range_raises(gripper):
    with pytest.raises(ValueError, match="gripper="):
        input_to_action([], gripper=gripper)


def test_non_finite_axis_raises():
    with pytest.raises(ValueError, match=r"axes\[1\]=inf"):
        input_to_action([], [0.0, float("inf")], gripper=1.0)
