"""A person's keyboard / gamepad input as a ManiSkill ``pd_ee_delta_pose`` action.

The action is 7 floats in [-1, 1]: ``[dx, dy, dz, drx, dry, drz, gripper]``, each translation a fraction of the
controller's largest step per control step (ManiSkill scales it to metres). The conventions are lerobot's keyboard
end-effector teleoperation:

==============================  ==========================================
input                           action
==============================  ==========================================
``ArrowUp`` / ``ArrowDown``     +x / -x (forward / back)
``ArrowLeft`` / ``ArrowRight``  +y / -y (left / right)
``ShiftRight`` / ``ShiftLeft``  +z / -z (up / down)
gamepad left stick              y (``-axes[0]``) and x (``-axes[1]``)
gamepad right stick, vertical   z (``-axes[3]``)
gamepad d-pad (buttons 12-15)   as the arrow keys
==============================  ==========================================

Rotation stays 0. The gripper is the page's current command (1 open, -1 closed), which the page toggles (key ``g``,
gamepad button 0): it is passed in, not derived here. Key names are ``KeyboardEvent.code`` strings; unknown keys
and buttons are ignored. Stick axes (standard mapping, ``navigator.getGamepads``: right and down positive) inside
the dead zone read 0. Keys, sticks and d-pad add up; each component is clipped to [-1, 1].
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Final

#: Per key: (action component, sign).
KEY_AXES: Final[dict[str, tuple[int, float]]] = {
    "ArrowUp": (0, 1.0),
    "ArrowDown": (0, -1.0),
    "ArrowLeft": (1, 1.0),
    "ArrowRight": (1, -1.0),
    "ShiftRight": (2, 1.0),
    "ShiftLeft": (2, -1.0),
}
#: Standard-mapping d-pad buttons (up, down, left, right), the arrow keys' equivalents.
DPAD_KEYS: Final[dict[int, str]] = {12: "ArrowUp", 13: "ArrowDown", 14: "ArrowLeft", 15: "ArrowRight"}
#: Per stick axis (standard mapping): (action component, sign). Up on a stick is negative.
STICK_AXES: Final[dict[int, tuple[int, float]]] = {0: (1, -1.0), 1: (0, -1.0), 3: (2, -1.0)}
#: Stick deflections with ``|value| <`` this read 0 (a resting stick is rarely exactly centred).
DEAD_ZONE: Final = 0.15
#: A button counts as pressed above this value (``GamepadButton.value``, or a bool).
BUTTON_PRESSED: Final = 0.5


def input_to_action(
    keys: Iterable[str],
    axes: Sequence[float] = (),
    buttons: Sequence[float | bool] = (),
    *,
    gripper: float,
    speed: float = 0.5,
) -> list[float]:
    """The 7-float ``pd_ee_delta_pose`` action for the held ``keys``, gamepad ``axes`` and ``buttons``.

    ``speed`` in (0, 1]: the fraction of the largest step a held key (or a fully deflected stick) commands.
    ``gripper`` in [-1, 1]: the page's gripper command, copied to the last component. A key held twice counts
    once. Raises ValueError for a ``speed`` or ``gripper`` out of range, or a non-finite axis.
    """
    if isinstance(speed, bool) or not isinstance(speed, int | float) or not 0.0 < speed <= 1.0:
        raise ValueError(f"speed={speed!r} must be in (0, 1]")
    if isinstance(gripper, bool) or not isinstance(gripper, int | float) or not -1.0 <= gripper <= 1.0:
        raise ValueError(f"gripper={gripper!r} must be in [-1, 1] (1 open, -1 closed)")
    held = {str(k) for k in keys}
    for index, value in enumerate(buttons):
        if index in DPAD_KEYS and float(value) > BUTTON_PRESSED:
            held.add(DPAD_KEYS[index])
    out = [0.0] * 7
    for key in held:
        if key in KEY_AXES:
            component, sign = KEY_AXES[key]
            out[component] += sign * speed
    for index, value in enumerate(axes):
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"axes[{index}]={value!r} must be finite")
        if index in STICK_AXES and abs(v) >= DEAD_ZONE:
            component, sign = STICK_AXES[index]
            out[component] += sign * max(-1.0, min(1.0, v)) * speed
    out = [max(-1.0, min(1.0, v)) for v in out]
    out[6] = float(gripper)
    return out
