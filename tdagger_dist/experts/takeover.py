"""The robot's side of a takeover: who drives the expert suffix of a gated episode, step by step.

:func:`~tdagger_dist.rollouts.gated.run_gated_episode` asks a *takeover* for the expert's actions once its rule
fires. Two kinds:

* :class:`ScriptedTakeover` (the default, and every bench's): the scripted oracle, at once, free and unlimited.
* :class:`PooledTakeover`: an expert from the campaign's :class:`~tdagger_dist.experts.pool.ExpertPool`. The robot
  asks and holds still until one is granted (``wait: hold``, at most ``max_wait_s``) or gives the episode up at
  once when none is free (``wait: give_up``). A pool oracle acts at ``rate_hz`` (real time); a person drives
  through their page: each tick the robot publishes a frame and its status and reads the person's latest input;
  input older than ``deadman_s`` (0.5 s, lerobot's browser teleoperation) holds the arm: no step is taken and no
  budget is spent. The person ends the takeover with success / failure (the simulator, not the claim, decides
  the episode's success) or by closing the page; then ``on_disconnect`` says who finishes: ``oracle`` (the
  scripted one, at once) or ``hold`` (ask the pool again). A person who applies nothing for ``idle_timeout_s``
  counts as gone.

A takeover reports the suffix's segments ``(first step, kind, who)`` (:attr:`Episode.experts`) and the seconds
the robot waited.
"""

from __future__ import annotations

import io
import logging
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from tdagger_dist.sim.oracle import make_oracle

logger = logging.getLogger(__name__)

#: What a robot does while no expert is free, and who finishes after a person left.
WAIT_MODES = ("hold", "give_up")
DISCONNECT_MODES = ("hold", "oracle")


@dataclass(frozen=True)
class TakeoverSettings:
    """The robot-side settings of ``experts:`` (see the module docstring; times in seconds, rates in Hz)."""

    rate_hz: float = 10.0  # a pool expert's control rate (docs/design.md §7; ManiSkill's control is 20 Hz)
    wait: str = "hold"
    max_wait_s: float = 600.0
    deadman_s: float = 0.5
    on_disconnect: str = "oracle"
    idle_timeout_s: float = 120.0
    view_size: int = 160  # the person's frame, pixels (square); 0: no frames
    hint: bool = False  # show the scripted oracle's action on the page (a scripted person follows it in tests)
    poll_s: float = 0.02

    def __post_init__(self) -> None:
        if self.wait not in WAIT_MODES:
            raise ValueError(f"experts.wait={self.wait!r} must be one of {list(WAIT_MODES)}")
        if self.on_disconnect not in DISCONNECT_MODES:
            raise ValueError(f"experts.on_disconnect={self.on_disconnect!r} must be one of {list(DISCONNECT_MODES)}")
        for name in ("rate_hz", "max_wait_s", "deadman_s", "idle_timeout_s", "poll_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"experts.{name}={v!r} must be a finite number > 0")


class Takeover(Protocol):
    """Who drives one episode's expert suffix (see the module docstring)."""

    segments: list[tuple[int, str, str]]
    wait_s: float

    def start(self, env: Any, *, margin: float, status: dict[str, Any]) -> bool:
        """The rule fired at ``env.steps``: get an expert (False: none came, the episode is given up)."""
        ...

    def next_action(self, env: Any, obs: np.ndarray, status: dict[str, Any]) -> tuple[np.ndarray | None, int, bool]:
        """``(action, phase id, done)``: the next expert action (None: hold, no step), done: the expert ended."""
        ...

    def finish(self) -> None:
        """The episode ended: give the expert back."""
        ...


class ScriptedTakeover:
    """The scripted oracle, at once (the default): segments stay empty, nothing is waited for."""

    def __init__(self) -> None:
        self.segments: list[tuple[int, str, str]] = []
        self.wait_s = 0.0
        self._oracle: Any = None

    def start(self, env: Any, *, margin: float, status: dict[str, Any]) -> bool:
        """Build the oracle at the takeover state."""
        self._oracle = make_oracle(env.spec.family, env.raw)
        return True

    def next_action(self, env: Any, obs: np.ndarray, status: dict[str, Any]) -> tuple[np.ndarray | None, int, bool]:
        """The oracle's action and phase."""
        a = self._oracle.act()
        return a, self._oracle.phases.index(self._oracle.phase), False

    def finish(self) -> None:
        """Nothing to give back."""


class PoolClient(Protocol):
    """What a robot needs of the pool (in-process: the :class:`ExpertPool` itself)."""

    def request(self, robot: str, margin: float, context: dict[str, Any] | None = None) -> str:
        """Queue for an expert; a ticket."""
        ...

    def poll(self, ticket: str) -> dict[str, str] | None:
        """The grant, None while waiting, ``{"closed": reason}`` when the pool will grant nothing more."""
        ...

    def cancel(self, ticket: str) -> None:
        """Stop waiting."""
        ...

    def release(self, ticket: str) -> None:
        """Give the granted expert back."""
        ...

    def publish(self, ticket: str, frame: bytes | None, status: dict[str, Any]) -> None:
        """The frame and status a person sees."""
        ...

    def command(self, ticket: str) -> dict[str, Any]:
        """The person's latest input."""
        ...


class PooledTakeover:
    """An expert from the pool for one episode's suffix (see the module docstring)."""

    def __init__(self, pool: PoolClient, robot: str, settings: TakeoverSettings, *, sleep: Any = time.sleep) -> None:
        self.pool, self.robot, self.settings = pool, robot, settings
        self._sleep = sleep
        self.segments: list[tuple[int, str, str]] = []
        self.wait_s = 0.0
        self.ticket: str | None = None
        self._kind = ""
        self._oracle: Any = None  # the acting oracle (pool oracle or the fallback), or a person's hint
        self._next_tick = 0.0
        self._paced = True  # False for the scripted fallback after a person left: it acts at once
        self._last_applied = -1
        self._last_input_t = 0.0
        self._margin = float("nan")

    # -- getting an expert -------------------------------------------------------------------------------------
    def start(self, env: Any, *, margin: float, status: dict[str, Any]) -> bool:
        """Ask the pool and hold (or give up, ``wait: give_up``) until an expert is granted."""
        self._margin = float(margin)
        return self._acquire(env, status)

    def _acquire(self, env: Any, status: dict[str, Any]) -> bool:
        s = self.settings
        t0 = time.monotonic()
        context = {k: status.get(k) for k in ("task", "instruction", "gamma", "step", "horizon")}
        ticket = self.pool.request(self.robot, self._margin, context)
        grant = self.pool.poll(ticket)
        while grant is None and s.wait == "hold" and time.monotonic() - t0 < s.max_wait_s:
            self._sleep(s.poll_s)
            grant = self.pool.poll(ticket)
        self.wait_s += time.monotonic() - t0
        if grant is not None and "closed" in grant:  # the pool cancelled the ticket
            logger.info("%s: %s: episode given up", self.robot, grant["closed"])
            return False
        if grant is None:
            self.pool.cancel(ticket)
            logger.info("%s: no expert within %.1f s (wait=%s): episode given up", self.robot, self.wait_s, s.wait)
            return False
        self.ticket, self._kind = ticket, grant["kind"]
        who = grant.get("person") or grant["expert"] if self._kind == "human" else grant["expert"]
        self._begin(env, self._kind, who)
        return True

    def _begin(self, env: Any, kind: str, who: str) -> None:
        if self.segments and self.segments[-1][0] == env.steps:  # nothing was executed by the previous expert
            self.segments.pop()
        self.segments.append((int(env.steps), kind, who))
        self._oracle = make_oracle(env.spec.family, env.raw) if kind == "oracle" or self.settings.hint else None
        self._next_tick = time.monotonic()
        self._last_input_t = time.monotonic()

    # -- acting ------------------------------------------------------------------------------------------------
    def next_action(self, env: Any, obs: np.ndarray, status: dict[str, Any]) -> tuple[np.ndarray | None, int, bool]:
        """One control tick: wait for it, then the pool oracle's action, or the person's (None: hold)."""
        self._tick()
        if self._kind == "oracle":
            return self._oracle.act(), self._oracle.phases.index(self._oracle.phase), False
        assert self.ticket is not None
        hint = self._oracle.act() if self._oracle is not None else None
        frame = _jpeg(env.view()) if self.settings.view_size else None
        shown = {**status, "applied_seq": self._last_applied}
        if hint is not None:
            shown["hint"] = [float(v) for v in hint]
        self.pool.publish(self.ticket, frame, shown)
        cmd = self.pool.command(self.ticket)
        idle = time.monotonic() - self._last_input_t > self.settings.idle_timeout_s
        if not cmd["connected"] or idle:
            return self._person_gone(env, obs, status, "idle" if cmd["connected"] else "left")
        if cmd["done"] is not None:
            return None, -1, True
        if cmd["engaged"] and cmd["action"] is not None and cmd["age_s"] <= self.settings.deadman_s:
            self._last_applied, self._last_input_t = int(cmd["seq"]), time.monotonic()
            return np.asarray(cmd["action"], dtype=np.float32), -1, False
        return None, -1, False

    def _person_gone(
        self, env: Any, obs: np.ndarray, status: dict[str, Any], why: str
    ) -> tuple[np.ndarray | None, int, bool]:
        logger.info("%s: the person %s at step %d (%s)", self.robot, why, env.steps, self.settings.on_disconnect)
        self._release()
        if self.settings.on_disconnect == "oracle":
            self._kind, self._paced = "oracle", False
            self._begin(env, "oracle", "oracle")
            return self.next_action(env, obs, status)
        if not self._acquire(env, status):
            return None, -1, True
        return None, -1, False

    def _tick(self) -> None:
        if not self._paced:
            return
        now = time.monotonic()
        if self._next_tick > now:
            self._sleep(self._next_tick - now)
        self._next_tick = max(self._next_tick, now) + 1.0 / self.settings.rate_hz

    def _release(self) -> None:
        if self.ticket is not None:
            self.pool.release(self.ticket)
            self.ticket = None

    def finish(self) -> None:
        """Give the expert back to the pool."""
        self._release()


def _jpeg(frame: np.ndarray, quality: int = 80) -> bytes:
    """A (H, W, 3) uint8 frame as JPEG bytes (Pillow)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(frame, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
