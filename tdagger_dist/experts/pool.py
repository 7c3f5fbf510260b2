"""The expert pool: M experts (scripted oracles and/or people) shared by N robots, and the allocator between them.

A collector whose gate fires does not get an expert for free: it :meth:`ExpertPool.request` one and
:meth:`~ExpertPool.poll` until it is granted (its robot holds still meanwhile: the env is not stepped), drives
the takeover with it, and :meth:`~ExpertPool.release` it. When several robots wait and an expert frees up, the
allocation rule picks one (docs/design.md §7):

* ``fifo``: the longest-waiting robot first;
* ``priority``: the largest gate margin ``s - gamma`` first (Fleet-DAgger's priority allocation, Hoque et al.
  2022: the robot that most needs help), ties by arrival.

A person is an expert while their page is connected (:meth:`join` / :meth:`leave`). Between a person's page and
the robot it drives the pool is a mailbox: the robot :meth:`publish` its frame and status and reads the
person's latest :meth:`command`; the page reads :meth:`view` and :meth:`send` input. A page that leaves
mid-takeover ends that grant: the robot's next :meth:`command` says ``connected: False`` and it decides (hold and
ask again, or finish with the scripted oracle: ``experts.on_disconnect``). Nothing the robot executed is lost.

An expert-time budget (:meth:`set_time_budget`, ``experts.time_budget_s``: seconds of expert time per accounting
period, i.e. per round) closes the pool once its experts' summed busy seconds reach it: grants in progress run to
their end (the overshoot is at most one suffix per expert), nothing more is granted, and a waiting robot's
:meth:`poll` answers ``{"closed": ...}`` (it gives its episode up). A fleet is then compared at a matched budget of
its scarce resource, the people's time, rather than of retained actions.

Plain Python, one lock: the same object serves a Ray actor's sequential calls, or the collectors and the
teleoperation server's threads of one process. Times are ``clock()`` seconds (monotonic by default).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

#: Expert kinds of a pool and of one expert.
POOL_KINDS: Final = ("oracle", "human", "mixed")
#: Allocation rules.
ALLOCATION_RULES: Final = ("fifo", "priority")


@dataclass
class _Expert:
    id: str
    kind: str  # "oracle" or "human"
    person: str = ""  # a human's display name
    ticket: str | None = None  # the grant it serves, None when free
    busy_s: float = 0.0  # seconds spent on grants, this accounting period
    busy_since: float | None = None
    # the mailbox, robot -> page and page -> robot (a human's only)
    frame: bytes | None = None
    status: dict[str, Any] = field(default_factory=dict)
    action: list[float] | None = None
    action_t: float | None = None
    action_seq: int = -1
    done: str | None = None  # "success" / "failure": the person ended the takeover
    engaged: bool = False  # the person pressed take-over for the current grant


@dataclass
class _Request:
    ticket: str
    robot: str
    margin: float
    context: dict[str, Any]
    t_request: float
    expert: str | None = None  # granted to
    t_grant: float | None = None
    ended: bool = False  # released, cancelled, or its person left


class ExpertPool:
    """``count`` experts of ``kind``, allocated by ``rule`` (see the module docstring).

    ``kind``: ``oracle`` (``count`` scripted oracles), ``human`` (up to ``count`` people, each joining with a
    page), ``mixed`` (``count`` oracles plus up to ``count`` people; a free person is preferred).
    """

    def __init__(
        self, kind: str = "oracle", count: int = 1, rule: str = "fifo", *, clock: Callable[[], float] | None = None
    ) -> None:
        if kind not in POOL_KINDS:
            raise ValueError(f"experts.kind={kind!r} must be one of {list(POOL_KINDS)}")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"experts.count={count!r} must be an integer >= 1")
        if rule not in ALLOCATION_RULES:
            raise ValueError(f"experts.allocation={rule!r} must be one of {list(ALLOCATION_RULES)}")
        self.kind, self.count, self.rule = kind, count, rule
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._tickets = itertools.count()
        self._people = itertools.count()
        self._experts: dict[str, _Expert] = {}
        if kind in ("oracle", "mixed"):
            for i in range(count):
                self._experts[f"oracle-{i}"] = _Expert(f"oracle-{i}", "oracle")
        self._info: dict[str, Any] = {}  # shown on every page (set_info: the campaign's budget left, round)
        self._requests: dict[str, _Request] = {}
        self._queue: list[str] = []  # waiting tickets, in arrival order
        self._time_budget_s: float | None = None  # expert seconds per accounting period (None: unlimited)
        self._reset_period()

    # -- accounting --------------------------------------------------------------------------------------------
    def _reset_period(self) -> None:
        now = self._clock()
        self._period_start = now
        self._waits: list[float] = []  # seconds from request to grant (or to cancel)
        self._queue_area = 0.0  # integral of the queue length over time
        self._queue_t = now
        self._queue_max = len(self._queue)
        self._grants = 0
        self._cancelled = 0
        self._disconnects = 0
        self._left_busy_s = 0.0  # busy seconds of the people who left this period (still spent expert time)
        for e in self._experts.values():
            e.busy_s = 0.0
            if e.busy_since is not None:
                e.busy_since = now

    def _busy(self, now: float) -> float:
        """The experts' summed busy seconds this period, grants in progress up to ``now``.

        Those of the people who left count too: their time was spent.
        """
        here = sum(e.busy_s + (now - e.busy_since if e.busy_since is not None else 0.0) for e in self._experts.values())
        return here + self._left_busy_s

    def _exhausted(self, now: float) -> bool:
        return self._time_budget_s is not None and self._busy(now) >= self._time_budget_s

    def set_time_budget(self, seconds: float | None) -> None:
        """Close the pool once its experts have been busy ``seconds`` this period (None: no limit)."""
        if seconds is not None:
            if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not seconds > 0:
                raise ValueError(f"experts.time_budget_s={seconds!r} must be a number > 0 (or None: no limit)")
            seconds = float(seconds)
        with self._lock:
            self._time_budget_s = seconds

    def exhausted(self) -> bool:
        """True once this period's expert-time budget is spent (never without one)."""
        with self._lock:
            return self._exhausted(self._clock())

    def _queue_changed(self, now: float) -> None:
        self._queue_area += len(self._queue) * (now - self._queue_t)
        self._queue_t = now

    def stats(self, *, reset: bool = False) -> dict[str, float]:
        """The accounting period's figures (since construction or the last ``reset=True``).

        ``wait_s_mean`` / ``wait_s_max``: robot waits, request to grant (cancelled requests included, to their
        cancel); ``utilization``: experts' busy time / (experts x period), the experts present at the call (a
        person who left is in neither); ``queue_mean`` (time-averaged) and ``queue_max``: waiting robots;
        ``interventions``: grants; ``expert_busy_s``: summed busy seconds, of the people who left this period too
        (what the time budget is charged); ``cancelled``, ``disconnects``;
        ``period_s``; ``time_budget_s`` (NaN: none) and ``closed`` (1.0 once that budget is spent).
        """
        with self._lock:
            now = self._clock()
            self._queue_changed(now)
            period = max(now - self._period_start, 1e-9)
            busy = self._busy(now)
            waiting = [now - self._requests[t].t_request for t in self._queue]
            waits = self._waits + waiting
            out = {
                "wait_s_mean": sum(waits) / len(waits) if waits else 0.0,
                "wait_s_max": max(waits, default=0.0),
                "utilization": (busy - self._left_busy_s) / (max(len(self._experts), 1) * period),
                "queue_mean": self._queue_area / period,
                "queue_max": float(self._queue_max),
                "interventions": float(self._grants),
                "expert_busy_s": busy,
                "cancelled": float(self._cancelled),
                "disconnects": float(self._disconnects),
                "period_s": period,
                "experts": float(len(self._experts)),
                "time_budget_s": float("nan") if self._time_budget_s is None else self._time_budget_s,
                "closed": float(self._exhausted(now)),
            }
            if reset:
                self._reset_period()
            return out

    # -- robots ------------------------------------------------------------------------------------------------
    def request(self, robot: str, margin: float, context: dict[str, Any] | None = None) -> str:
        """Queue ``robot`` for an expert; ``margin`` = gate score - gamma (NaN: unknown, lowest priority)."""
        with self._lock:
            now = self._clock()
            ticket = f"t{next(self._tickets)}"
            m = float(margin)
            self._requests[ticket] = _Request(
                ticket, str(robot), m if m == m else float("-inf"), dict(context or {}), now
            )
            self._queue_changed(now)
            self._queue.append(ticket)
            self._queue_max = max(self._queue_max, len(self._queue))
            self._allocate(now)
            return ticket

    def poll(self, ticket: str) -> dict[str, str] | None:
        """``{"expert", "kind"}`` once ``ticket`` is granted; None while it waits. Raises for an ended ticket.

        ``{"closed": reason}`` when the pool's expert-time budget is spent before the ticket was granted: the
        ticket is cancelled (the robot gives its episode up).
        """
        with self._lock:
            req = self._get(ticket)
            if req.ended:
                raise ValueError(f"ticket {ticket!r} has ended (released, cancelled or its person left)")
            now = self._clock()
            self._allocate(now)
            if req.expert is None:
                if self._exhausted(now):
                    self._cancel_waiting(req, now)
                    return {"closed": f"the expert-time budget of {self._time_budget_s:g} s is spent"}
                return None
            e = self._experts[req.expert]
            return {"expert": e.id, "kind": e.kind, "person": e.person}

    def cancel(self, ticket: str) -> None:
        """The robot stops waiting (it gave up the episode); a granted ticket is released instead."""
        with self._lock:
            req = self._get(ticket)
            if req.ended:
                return
            now = self._clock()
            if req.expert is not None:
                self._end_grant(req, now)
                return
            self._cancel_waiting(req, now)

    def release(self, ticket: str) -> None:
        """The takeover ended: the expert is free again (idempotent; a ticket its person left is already free)."""
        with self._lock:
            req = self._get(ticket)
            if not req.ended:
                if req.expert is None:
                    raise ValueError(f"ticket {ticket!r} was never granted: cancel it instead")
                self._end_grant(req, self._clock())
            self._allocate(self._clock())

    def publish(self, ticket: str, frame: bytes | None, status: dict[str, Any]) -> None:
        """The robot's latest camera frame (JPEG bytes) and status, for the person driving it."""
        with self._lock:
            e = self._granted_expert(ticket)
            if e is not None:
                e.frame = frame if frame is not None else e.frame
                e.status = dict(status)

    def command(self, ticket: str) -> dict[str, Any]:
        """The person's latest input for the robot of ``ticket``.

        ``{"connected", "engaged", "action", "age_s", "seq", "done"}``: ``connected`` False once the page left (the
        grant is over); ``engaged`` once the person pressed take-over; ``action`` the latest action (None: none
        yet) and ``age_s`` its age; ``seq`` the page's sequence number of it; ``done`` "success" / "failure" when
        the person ended the takeover.
        """
        with self._lock:
            req = self._get(ticket)
            e = self._granted_expert(ticket)
            if e is None or req.ended:
                return {"connected": False, "engaged": False, "action": None, "age_s": float("inf"), "seq": -1,
                        "done": None}  # fmt: skip
            age = float("inf") if e.action_t is None else self._clock() - e.action_t
            return {"connected": True, "engaged": e.engaged, "action": e.action, "age_s": age, "seq": e.action_seq,
                    "done": e.done}  # fmt: skip

    def set_info(self, **info: Any) -> None:
        """Campaign facts every page shows beside its robot's status (e.g. ``budget_left``, ``round``)."""
        with self._lock:
            self._info.update(info)

    # -- people ------------------------------------------------------------------------------------------------
    def join(self, person: str = "") -> str:
        """A person's page connected: a new human expert's id. Raises when the pool takes no (more) people."""
        with self._lock:
            if self.kind == "oracle":
                raise ValueError("this pool's experts are scripted oracles (experts.kind=oracle): no person can join")
            humans = [e for e in self._experts.values() if e.kind == "human"]
            if len(humans) >= self.count:
                raise ValueError(f"{len(humans)} people are already joined: experts.count={self.count} is the limit")
            eid = f"human-{next(self._people)}"
            self._experts[eid] = _Expert(eid, "human", person=str(person) or eid)
            self._allocate(self._clock())
            return eid

    def leave(self, expert: str) -> None:
        """A person's page closed: their grant (if any) ends, and they are no longer an expert."""
        with self._lock:
            e = self._experts.get(expert)
            if e is None or e.kind != "human":
                return
            now = self._clock()
            if e.ticket is not None:
                self._disconnects += 1
                self._end_grant(self._requests[e.ticket], now)
            self._left_busy_s += e.busy_s
            del self._experts[expert]
            self._allocate(now)

    def view(self, expert: str) -> dict[str, Any]:
        """What the page of ``expert`` shows: ``state`` ("idle" / "asked" / "driving"), the robot, frame, status."""
        with self._lock:
            e = self._human(expert)
            if e.ticket is None:
                return {"state": "idle", "waiting": len(self._queue), "frame": None, "status": {}}
            req = self._requests[e.ticket]
            return {
                "state": "driving" if e.engaged else "asked",
                "ticket": req.ticket,
                "robot": req.robot,
                "margin": req.margin,
                "context": req.context,
                "waiting": len(self._queue),
                "frame": e.frame,
                "status": {**self._info, **e.status},
            }

    def send(self, expert: str, *, action: list[float] | None = None, seq: int = -1, engage: bool = False,
             done: str | None = None) -> bool:  # fmt: skip
        """A person's input: an ``action``, ``engage`` (take over), or ``done`` ("success" / "failure").

        Returns False when the person holds no robot (nothing to apply it to).
        """
        if done not in (None, "success", "failure"):
            raise ValueError(f"done={done!r} must be None, 'success' or 'failure'")
        with self._lock:
            e = self._human(expert)
            if e.ticket is None:
                return False
            if engage:
                e.engaged = True
            if action is not None and e.engaged:
                e.action, e.action_t, e.action_seq = [float(a) for a in action], self._clock(), int(seq)
            if done is not None and e.engaged:
                e.done = done
            return True

    # -- internals ---------------------------------------------------------------------------------------------
    def _get(self, ticket: str) -> _Request:
        req = self._requests.get(ticket)
        if req is None:
            raise ValueError(f"unknown ticket {ticket!r}")
        return req

    def _human(self, expert: str) -> _Expert:
        e = self._experts.get(expert)
        if e is None or e.kind != "human":
            raise ValueError(f"{expert!r} is not a joined person")
        return e

    def _granted_expert(self, ticket: str) -> _Expert | None:
        req = self._get(ticket)
        return None if req.expert is None or req.ended else self._experts.get(req.expert)

    def _cancel_waiting(self, req: _Request, now: float) -> None:
        self._queue_changed(now)
        self._queue.remove(req.ticket)
        self._waits.append(now - req.t_request)
        self._cancelled += 1
        req.ended = True

    def _end_grant(self, req: _Request, now: float) -> None:
        e = self._experts[req.expert] if req.expert is not None else None
        req.ended = True
        if e is not None and e.ticket == req.ticket:
            if e.busy_since is not None:
                e.busy_s += now - e.busy_since
            e.ticket, e.busy_since = None, None
            e.frame, e.status, e.action, e.action_t, e.action_seq = None, {}, None, None, -1
            e.done, e.engaged = None, False

    def _allocate(self, now: float) -> None:
        """Grant waiting tickets to free experts, by the allocation rule; a free person before a free oracle."""
        if self._exhausted(now):
            return
        while self._queue:
            free = [e for e in self._experts.values() if e.ticket is None]
            if not free:
                return
            expert = next((e for e in free if e.kind == "human"), free[0])
            if self.rule == "priority":  # largest margin first; max() keeps the earliest among ties
                ticket = max(self._queue, key=lambda t: self._requests[t].margin)
            else:
                ticket = self._queue[0]
            req = self._requests[ticket]
            self._queue_changed(now)
            self._queue.remove(ticket)
            req.expert, req.t_grant = expert.id, now
            expert.ticket, expert.busy_since = ticket, now
            self._waits.append(now - req.t_request)
            self._grants += 1
