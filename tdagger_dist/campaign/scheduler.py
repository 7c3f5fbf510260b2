"""The one scheduler of every parallel phase: demos, calibration, collection, evaluation, detection rollouts.

At most ``max_in_flight`` requests per collector (docs/design.md §4: 2), results handled in completion order
(``backend.wait``), requests supplied on demand by the phase (``next_request(collector)``: None when it has
nothing more for that collector, e.g. the budget is full). When a collector dies under a request
(:class:`~tdagger_dist.actors.backend.ActorLost`), the first failure of that incarnation waits for the backend
to restart it and calls ``on_restart(i)`` (the driver reinstalls its incarnation, policy and gate); a collector that
cannot come back is dropped; the phase's ``on_lost`` decides what happens to the request (:meth:`Scheduler.map`
runs it again, collection counts the episode as lost). When every collector is gone the phase raises.

A request still running ``request_timeout_s`` after its submission is taken for a hung collector (a simulator or
planner that never returns): the backend kills that collector for a restart, and its requests end as lost.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tdagger_dist.actors.backend import ActorLost, Backend, Handle

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Request:
    """One call on a collector: ``method(*args, **kwargs)``; ``tag`` is the phase's own key for it."""

    method: str
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    tag: Any = None


class Scheduler:
    """Bounded in-flight requests over a fixed list of collectors, completion order, restarts."""

    def __init__(
        self,
        backend: Backend,
        collectors: list[Handle],
        *,
        max_in_flight: int = 2,
        on_restart: Callable[[int], None] | None = None,
        restart_timeout_s: float = 300.0,
        request_timeout_s: float | None = None,
        on_finished: Callable[[], None] | None = None,
    ) -> None:
        if not 1 <= max_in_flight <= 2:
            raise ValueError(f"max_in_flight={max_in_flight} must be 1 or 2 (docs/design.md §4)")
        if not collectors:
            raise ValueError("the scheduler needs at least one collector")
        self.backend, self.collectors, self.max_in_flight = backend, collectors, max_in_flight
        self.on_restart = on_restart
        #: Called after every finished request (result or lost): the driver's kill points.
        self.on_finished = on_finished
        self.restart_timeout_s, self.request_timeout_s = restart_timeout_s, request_timeout_s
        self.alive = set(range(len(collectors)))
        self._epoch = [0] * len(collectors)  # restarts seen per collector

    def run(
        self,
        next_request: Callable[[int], Request | None],
        on_result: Callable[[int, Request, Any], None],
        on_lost: Callable[[int, Request, ActorLost], None],
        on_batch: Callable[[], None] | None = None,
    ) -> None:
        """Keep every live collector busy with ``next_request`` until no request is left in flight.

        With ``on_batch``, every request already finished when one is waited for is handled with it (completion
        order), then ``on_batch()`` runs before new requests go out: a phase can act on the group at once (the
        collection's group commit). Without it, one result at a time.
        """
        in_flight: dict[Any, tuple[int, Request, int]] = {}
        started: dict[Any, float] = {}  # submission time per reference
        load = [0] * len(self.collectors)

        def top_up() -> None:
            for i in sorted(self.alive):
                while load[i] < self.max_in_flight:
                    request = next_request(i)
                    if request is None:
                        break
                    ref = self.collectors[i].submit(request.method, *request.args, **request.kwargs)
                    in_flight[ref] = (i, request, self._epoch[i])
                    started[ref] = time.monotonic()
                    load[i] += 1

        top_up()
        while in_flight:
            ref = self.backend.wait(list(in_flight), timeout_s=self._wait_s(started))
            if ref is None:  # the oldest request is past its timeout
                self._restart_hung(in_flight, started)
                continue
            group = [ref]
            if on_batch is not None:
                group += [r for r in self.backend.finished(list(in_flight)) if r is not ref]
            for ref in group:
                started.pop(ref)
                i, request, epoch = in_flight.pop(ref)
                load[i] -= 1
                self._handle(ref, i, request, epoch, on_result, on_lost)
            if on_batch is not None:
                on_batch()
            top_up()

    def _handle(
        self,
        ref: Any,
        i: int,
        request: Request,
        epoch: int,
        on_result: Callable[[int, Request, Any], None],
        on_lost: Callable[[int, Request, ActorLost], None],
    ) -> None:
        try:
            result = self.backend.get(ref)
        except ActorLost as err:
            if i in self.alive and epoch == self._epoch[i]:  # the first failure of this incarnation
                self._epoch[i] += 1
                if not self._restart(i, err):
                    self.alive.discard(i)
            on_lost(i, request, err)
            if not self.alive:
                raise RuntimeError(
                    f"every collector died and none can come back (out of restarts, see "
                    f"resources.collector_max_restarts, or not back within {self.restart_timeout_s:.0f} s); "
                    f"last error: {str(err).splitlines()[0] if str(err) else type(err).__name__}. What was "
                    f"collected is kept: rerun the same command to resume"
                ) from err
        else:
            on_result(i, request, result)
        if self.on_finished is not None:
            self.on_finished()

    def map(self, requests: list[Request], on_done: Callable[[Any], None] | None = None) -> list[Any]:
        """Run every request once (a request lost with its collector runs again); results in request order."""
        queue = deque(range(len(requests)))
        results: list[Any] = [None] * len(requests)

        def next_request(i: int) -> Request | None:
            if not queue:
                return None
            k = queue.popleft()
            r = requests[k]
            return Request(r.method, r.args, r.kwargs, tag=k)

        def on_result(i: int, request: Request, result: Any) -> None:
            results[request.tag] = result
            if on_done is not None:
                on_done(result)

        def on_lost(i: int, request: Request, err: ActorLost) -> None:
            queue.appendleft(request.tag)

        self.run(next_request, on_result, on_lost)
        return results

    def broadcast(self, method: str, *args: Any) -> dict[int, Any]:
        """Call ``method`` on every live collector, one after the other (installing a policy or a gate).

        A collector found dead (its node died between two phases, say) is restarted and reinstalled like one lost
        mid-request, and the call runs again on it (installing is idempotent); one that cannot come back is dropped.
        Returns the results by collector index.
        """
        out: dict[int, Any] = {}
        for i in sorted(self.alive):
            try:
                out[i] = self.collectors[i].call(method, *args)
            except ActorLost as err:
                self._epoch[i] += 1
                if not self._restart(i, err):
                    self.alive.discard(i)
                    continue
                out[i] = self.collectors[i].call(method, *args)
        if not self.alive:
            raise RuntimeError(
                f"every collector died and none can come back (see resources.collector_max_restarts and "
                f"restart_timeout_s) while installing {method}. What was collected is kept: rerun to resume"
            )
        return out

    def _wait_s(self, started: dict[Any, float]) -> float | None:
        if self.request_timeout_s is None:  # the default: no scan of the in-flight table per wait
            return None
        live = [t for t in started.values() if t != float("inf")]  # inf: already killed for a restart
        if not live:
            return None
        return max(0.0, min(live) + self.request_timeout_s - time.monotonic())

    def _restart_hung(self, in_flight: dict[Any, tuple[int, Request, int]], started: dict[Any, float]) -> None:
        """Kill (for a restart) every collector with a request past ``request_timeout_s``; once per collector."""
        assert self.request_timeout_s is not None
        now, hung = time.monotonic(), {}
        for ref, t0 in started.items():
            i, request, _ = in_flight[ref]
            if now - t0 >= self.request_timeout_s:
                hung.setdefault(i, request)
        for i, request in hung.items():
            logger.warning(
                "collector %d: %s did not finish within %.0f s; killing it for a restart",
                i, request.method, self.request_timeout_s,
            )  # fmt: skip
            for ref in [r for r, (j, _, _) in in_flight.items() if j == i]:
                started[ref] = float("inf")  # its requests end in ActorLost; do not kill it twice
            self.backend.restart(self.collectors[i])

    def _restart(self, i: int, err: Exception) -> bool:
        logger.warning("collector %d died (%s); waiting for its restart", i, err)
        if not self.backend.wait_restarted(self.collectors[i], self.restart_timeout_s):
            logger.warning("collector %d cannot be restarted: dropped", i)
            return False
        if self.on_restart is not None:
            self.on_restart(i)
        return True
