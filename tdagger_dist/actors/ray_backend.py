"""The campaign's Ray backend: the actor classes as Ray actors behind :class:`~tdagger_dist.actors.backend.Handle`.

Connecting: if Ray is already initialised (a test, a Ray job's driver) that connection is used and left open;
otherwise :class:`RayBackend` calls ``ray.init`` (``address`` or ``$RAY_ADDRESS`` for a cluster, else an embedded
local instance with its dashboard on ``dashboard_host``, 127.0.0.1 unless asked otherwise) and shuts Ray down again
in :meth:`RayBackend.shutdown`.

Calls are ``actor.method.remote(...)``; ``wait`` is ``ray.wait(num_returns=1)`` (completion order, never
``ray.get`` over a list in submission order); a ``RayActorError`` becomes :class:`ActorLost`. A crashed collector
is restarted by Ray (``max_restarts``); :meth:`RayBackend.wait_restarted` waits until it answers again.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from tdagger_dist.actors.backend import ActorLost, Backend, Handle, WaitTimeout, check_address
from tdagger_dist.actors.factory import (
    collector_actor,
    learner_actor,
    logger_actor,
    server_name,
    store_writer_actor,
    threshold_server_actor,
)

logger = logging.getLogger(__name__)


def _node_id(_actor: Any) -> str:
    """Run inside an actor (``__ray_call__``): the id of the node it runs on."""
    return ray.get_runtime_context().get_node_id()


class RayBackend(Backend):
    """Actors on a Ray cluster (embedded or remote)."""

    name = "ray"

    def __init__(
        self,
        *,
        address: str | None = None,
        runtime_env: dict[str, Any] | None = None,
        dashboard_host: str = "127.0.0.1",
    ) -> None:
        self._owns_ray = False
        if not ray.is_initialized():
            source = "--address" if address else "$RAY_ADDRESS"
            address = address or os.environ.get("RAY_ADDRESS") or None
            if address:
                check_address(address, source)
                try:
                    context = ray.init(address=address, runtime_env=runtime_env, log_to_driver=False)
                except ConnectionError as err:
                    raise ValueError(f"{source}={address!r}: no Ray cluster to connect to ({err})") from None
            else:
                context = ray.init(
                    runtime_env=runtime_env, include_dashboard=True, dashboard_host=dashboard_host, log_to_driver=False
                )
            self._owns_ray = True
            self.dashboard_url = context.dashboard_url or None
        self._server_name: str | None = None
        self._central: dict[str, Any] = {}
        self._spread: dict[str, Any] = {}

    # -- placement -------------------------------------------------------------------------------------
    def place(self, *, central: str = "driver", spread_collectors: bool = True, learner_cpus: float = 0.0) -> None:
        """Pin the central actors and spread the collectors (or pack them: Ray's default).

        ``central``: ``driver`` pins to the driver's node, ``resource:NAME`` to the node advertising NAME, ``any``
        nowhere. Raises ValueError when no live node can hold them (none advertises NAME, or too few CPUs for the
        learner).
        """
        self._spread = {"scheduling_strategy": "SPREAD"} if spread_collectors else {}
        if central == "any":
            self._central = {}
            return
        alive = [n for n in ray.nodes() if n.get("Alive")]
        if central == "driver":
            node_id = ray.get_runtime_context().get_node_id()
            hosts = [n for n in alive if n["NodeID"] == node_id]
            where, options = (
                "the driver's node",
                {"scheduling_strategy": NodeAffinitySchedulingStrategy(node_id, soft=False)},
            )
        else:
            name = central.split(":", 1)[1]
            hosts = [n for n in alive if n.get("Resources", {}).get(name, 0) > 0]
            if not hosts:
                raise ValueError(
                    f"resources.central={central!r}: no live node of the cluster advertises the resource {name!r} "
                    f"(start the node that keeps the run directory with ray start --resources '{{\"{name}\": 1}}')"
                )
            where, options = f"the node with resource {name!r}", {"resources": {name: 0.001}}
        cpus = max((n.get("Resources", {}).get("CPU", 0.0) for n in hosts), default=0.0)
        if learner_cpus > cpus:
            raise ValueError(
                f"resources.learner_cpus={learner_cpus:g} but {where}, where resources.central={central!r} puts the "
                f"learner, has {cpus:g} CPU: lower learner_cpus (0 trains while the collectors idle) or change central"
            )
        self._central = options

    def nodes_of(self, handles: list[Handle], timeout_s: float = 60.0) -> dict[str, str | None]:
        """The node id each actor runs on, asked of the actor itself (None if it does not answer in ``timeout_s``)."""
        refs = {h.label: h.target.__ray_call__.remote(_node_id) for h in handles}
        out: dict[str, str | None] = {}
        for label, ref in refs.items():
            try:
                out[label] = ray.get(ref, timeout=timeout_s)
            except (ray.exceptions.GetTimeoutError, ray.exceptions.RayActorError) as err:
                logger.warning("where %s runs is not known: %s", label, type(err).__name__)
                out[label] = None
        return out

    # -- the actors -------------------------------------------------------------------------------------
    def threshold_server(self, run_dir: str, *, beta: float, kill_after_seq: tuple[int, ...] = ()) -> Handle:
        """A named threshold-server actor (collectors find it by name, also after a restart)."""
        self._server_name = server_name(run_dir)
        return Handle(
            self,
            threshold_server_actor(
                run_dir, beta=beta, name=self._server_name, kill_after_seq=kill_after_seq, options=self._central
            ),
            "threshold_server",
        )

    def collector(
        self,
        server: Handle,
        *,
        max_restarts: int,
        num_cpus: float,
        threshold_timeout_s: float | None = None,
        **kwargs: Any,
    ) -> Handle:
        """A collector actor holding ``num_cpus``; Ray restarts it up to ``max_restarts`` times."""
        if self._server_name is None:
            raise RuntimeError("start the threshold server before the collectors")
        actor = collector_actor(
            self._server_name,
            max_restarts=max_restarts,
            num_cpus=num_cpus,
            threshold_timeout_s=threshold_timeout_s,
            options=self._spread,
            **kwargs,
        )
        return Handle(self, actor, f"collector {kwargs['actor_id']}")

    def store_writer(
        self,
        path: str,
        *,
        dims: dict[str, int] | None,
        task: str | None = None,
        family: str | None = None,
        kill_at: dict[str, list[int]] | None = None,
    ) -> Handle:
        """The store-writer actor."""
        return Handle(
            self,
            store_writer_actor(path, dims=dims, task=task, family=family, kill_at=kill_at, options=self._central),
            "store_writer",
        )

    def learner(
        self,
        run_dir: str,
        task: str,
        *,
        policy: dict[str, Any],
        num_cpus: float,
        threads: int,
        variants: list[dict[str, Any]] | None = None,
        kill_at_step: int | None = None,
    ) -> Handle:
        """The learner actor."""
        actor = learner_actor(
            run_dir, task, policy=policy, num_cpus=num_cpus, threads=threads, variants=variants,
            kill_at_step=kill_at_step, options=self._central,
        )  # fmt: skip
        return Handle(self, actor, "learner")

    def logger(self, run_dir: str, **kwargs: Any) -> Handle:
        """The logger actor."""
        return Handle(self, logger_actor(run_dir, options=self._central, **kwargs), "logger")

    # -- calls -----------------------------------------------------------------------------------------
    def submit(self, handle: Handle, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        """``actor.method.remote(*args, **kwargs)``."""
        return getattr(handle.target, method).remote(*args, **kwargs)

    def wait(self, refs: list[Any], *, timeout_s: float | None = None) -> Any:
        """The first reference to finish, or None when none did within ``timeout_s``."""
        done, _ = ray.wait(list(refs), num_returns=1, timeout=timeout_s)
        return done[0] if done else None

    def finished(self, refs: list[Any]) -> list[Any]:
        """The finished ones of ``refs``, without waiting."""
        done, _ = ray.wait(list(refs), num_returns=len(refs), timeout=0)
        return done

    def get(self, ref: Any, *, timeout_s: float | None = None, what: str = "a call") -> Any:
        """``ray.get``; a dead actor raises :class:`ActorLost`, a call past ``timeout_s`` :class:`WaitTimeout`."""
        try:
            return ray.get(ref, timeout=timeout_s)
        except ray.exceptions.GetTimeoutError:
            raise WaitTimeout(f"{what} did not answer within {timeout_s:.0f} s") from None
        except ray.exceptions.RayActorError as err:
            raise ActorLost(f"{type(err).__name__}: {err}") from err

    def restart(self, handle: Handle) -> None:
        """``ray.kill`` with a restart (counts against the actor's ``max_restarts``)."""
        ray.kill(handle.target, no_restart=False)

    def wait_restarted(self, handle: Handle, timeout_s: float = 300.0) -> bool:
        """Poll the actor's ``ready`` until Ray has restarted it (True) or it is out of restarts (False)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                ray.get(handle.target.ready.remote())
                return True
            except ray.exceptions.ActorUnavailableError:  # still restarting
                if time.monotonic() > deadline:
                    logger.warning("%s did not come back within %.0f s", handle.label, timeout_s)
                    return False
                time.sleep(0.5)
            except ray.exceptions.RayActorError:  # out of restarts
                return False

    def stop(self, handles: list[Handle]) -> None:
        """Kill the actors."""
        for handle in handles:
            ray.kill(handle.target)

    def shutdown(self) -> None:
        """Stop the Ray instance this backend started (a connection it found stays open)."""
        if self._owns_ray:
            ray.shutdown()
            self._owns_ray = False
