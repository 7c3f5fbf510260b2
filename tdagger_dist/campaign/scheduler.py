"""The one scheduler of every parallel phase: demos, calibration, collection, evaluation (and later rollouts).

At most ``max_in_flight`` requests per collector (DESIGN §4: 2), results handled in completion order
(``backend.wait``), requests supplied on demand by the phase (``next_request(collector)``: None when it has
nothing more for that collector, e.g. the budget is full). When a collector dies under a request
(:class:`~tdagger_dist.actors.backend.ActorLost`), the first failure of that incarnation waits for the backend
to restart it and calls ``on_restart(i)`` (the driver reinstalls its incarnation, policy and gate); a collector that
cannot come back is dropped; the phase's ``on_lost`` decides what happens to the request (:meth:`Scheduler.map`
runs it again, collection counts the episode as lost). When every collector is gone the phase raises.
"""

from __future__ import annotations

import logging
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
    ) -> None:
        if not 1 <= max_in_flight <= 2:
            raise ValueError(f"max_in_flight={max_in_flight} must be 1 or 2 (DESIGN §4)")
        if not collectors:
            raise ValueError("the scheduler needs at least one collector")
        self.backend, self.collectors, self.max_in_flight = backend, collectors, max_in_flight
        self.on_restart = on_restart
        self.restart_timeout_s = restart_timeout_s
        self.alive = set(range(len(collectors)))
        self._epoch = [0] * len(collectors)  # restarts seen per collector

    def run(
        self,
        next_request: Callable[[int], Request | None],
        on_result: Callable[[int, Request, Any], None],
        on_lost: Callable[[int, Request, ActorLost], None],
    ) -> None:
        """Keep every live collector busy with ``next_request`` until no request is left in flight."""
        in_flight: dict[Any, tuple[int, Request, int]] = {}
        load = [0] * len(self.collectors)

        def top_up() -> None:
            for i in sorted(self.alive):
                while load[i] < self.max_in_flight:
                    request = next_request(i)
                    if request is None:
                        break
                    ref = self.collectors[i].submit(request.method, *request.args, **request.kwargs)
                    in_flight[ref] = (i, request, self._epoch[i])
                    load[i] += 1

        top_up()
        while in_flight:
            ref = self.backend.wait(list(in_flight))
            i, request, epoch = in_flight.pop(ref)
            load[i] -= 1
            try:
                result = self.backend.get(ref)
            except ActorLost as err:
                if i in self.alive and epoch == self._epoch[i]:  # the first failure of this incarnation
                    self._epoch[i] += 1
                    if not self._restart(i, err):
                        self.alive.discard(i)
                on_lost(i, request, err)
                if not self.alive:
                    raise RuntimeError(f"every collector died; last error: {err}") from err
            else:
                on_result(i, request, result)
            top_up()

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

    def _restart(self, i: int, err: Exception) -> bool:
        logger.warning("collector %d died (%s); waiting for its restart", i, err)
        if not self.backend.wait_restarted(self.collectors[i], self.restart_timeout_s):
            logger.warning("collector %d cannot be restarted: dropped", i)
            return False
        if self.on_restart is not None:
            self.on_restart(i)
        return True
