"""The campaign's Ray backend: the actor classes as Ray actors behind :class:`~tdagger_dist.actors.backend.Handle`.

Connecting: if Ray is already initialised (a test, a Ray job's driver) that connection is used and left open;
otherwise :class:`RayBackend` calls ``ray.init`` (``address`` or ``$RAY_ADDRESS`` for a cluster, else an embedded
local instance with its dashboard on ``dashboard_host``, 127.0.0.1 unless asked otherwise) and shuts Ray down again
in :meth:`RayBackend.shutdown`.

:meth:`RayBackend.spawn` is the one place a plain actor class becomes a Ray actor: ``ray.remote`` with the class's
``actor_options`` (CPUs, restarts, retried calls, a name) and the placement of :meth:`RayBackend.place`.

Calls are ``actor.method.remote(...)``; ``wait`` is ``ray.wait(num_returns=1)`` (completion order, never
``ray.get`` over a list in submission order); a ``RayActorError`` becomes :class:`ActorLost`. A crashed collector
is restarted by Ray (``max_restarts``); :meth:`RayBackend.wait_restarted` waits until it answers again.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from tdagger_dist.actors.backend import (
    ActorLost,
    ActorOptions,
    Backend,
    Handle,
    NotInstalled,
    WaitTimeout,
    check_address,
    options_of,
)
from tdagger_dist.core.fta import TimingFeedback

logger = logging.getLogger(__name__)


def _node_id(_actor: Any) -> str:
    """Run inside an actor (``__ray_call__``): the id of the node it runs on."""
    return ray.get_runtime_context().get_node_id()


def _call_resolved(actor: Any, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
    """Run inside an actor (``__ray_call__``): ``method`` with the references among a dict argument's values resolved.

    Ray resolves only references passed as arguments themselves; one inside a dict reaches the actor as a reference.
    """
    args = tuple({k: _get(v) for k, v in a.items()} if isinstance(a, dict) else a for a in args)
    return getattr(actor, method)(*args, **kwargs)


def _get(value: Any) -> Any:
    return ray.get(value) if isinstance(value, ray.ObjectRef) else value


def _holds_refs(args: tuple[Any, ...]) -> bool:
    return any(isinstance(a, dict) and any(isinstance(v, ray.ObjectRef) for v in a.values()) for a in args)


class RemoteThresholdClient:
    """A collector's view of the threshold-server actor, found by name: blocking ``start_episode``/``report`` calls.

    Only the name is pickled into the collector's constructor arguments (no actor handle, so nothing of them lives
    in the object store and a restarted collector finds the server again; ray#53727).
    """

    def __init__(self, name: str, timeout_s: float | None = None) -> None:
        self.name, self.timeout_s = name, timeout_s
        self._handle: Any = None

    @property
    def handle(self) -> Any:
        """The server's actor handle, looked up on first use."""
        if self._handle is None:
            self._handle = ray.get_actor(self.name)
        return self._handle

    def __getstate__(self) -> dict[str, Any]:
        return {"name": self.name, "timeout_s": self.timeout_s, "_handle": None}

    def _get(self, ref: Any, what: str) -> Any:
        try:
            return ray.get(ref, timeout=self.timeout_s)
        except ray.exceptions.GetTimeoutError:
            raise WaitTimeout(
                f"threshold server {self.name}.{what} did not answer within {self.timeout_s:.0f} s"
            ) from None

    def start_episode(self, task: str, round: int) -> Any:
        """(gamma, version, open) of ``task`` at an episode start of ``round``."""
        return self._get(self.handle.start_episode.remote(task, round), "start_episode")

    def report(self, task: str, *, round: int, actor_id: int, episode_id: str, feedback: TimingFeedback) -> Any:
        """Apply feedback on the server and wait for it (so the next episode sees the new gamma)."""
        ref = self.handle.report.remote(task, round=round, actor_id=actor_id, episode_id=episode_id, feedback=feedback)
        return self._get(ref, "report")


class RemoteClient:
    """Blocking calls on a named actor, any method: ``client.poll(ticket)`` is ``ray.get(actor.poll.remote(ticket))``.

    Like :class:`RemoteThresholdClient`, only the name is pickled; the handle is looked up on first use.
    """

    def __init__(self, name: str, timeout_s: float | None = None, namespace: str | None = None) -> None:
        self.name, self.timeout_s, self.namespace = name, timeout_s, namespace
        self._handle: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {"name": self.name, "timeout_s": self.timeout_s, "namespace": self.namespace, "_handle": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def __getattr__(self, method: str) -> Any:
        if method.startswith("_"):
            raise AttributeError(method)

        def call(*args: Any, **kwargs: Any) -> Any:
            if self._handle is None:  # named actors live in their driver's namespace (another process names it)
                self._handle = ray.get_actor(self.name, namespace=self.namespace)
            try:
                return ray.get(getattr(self._handle, method).remote(*args, **kwargs), timeout=self.timeout_s)
            except ray.exceptions.GetTimeoutError:
                raise WaitTimeout(f"{self.name}.{method} did not answer within {self.timeout_s:.0f} s") from None

        return call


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
        #: The cluster's GCS address and this driver's namespace (what another process needs to reach its named
        #: actors, e.g. ``tdagger teleop``).
        context = ray.get_runtime_context()
        self.address: str | None = context.gcs_address
        self.namespace: str | None = context.namespace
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
    def spawn(self, cls: type, *args: Any, label: str, options: ActorOptions | None = None, **init: Any) -> Handle:
        """``cls`` as a Ray actor: ``options`` (default: the class's) and the placement of :meth:`place`.

        The constructor arguments are plain values, not object refs (ray#53727): Ray passes them again to a restart.
        """
        opts = options or options_of(cls)
        settings: dict[str, Any] = {
            "num_cpus": opts.num_cpus,
            "max_restarts": opts.max_restarts,
            "max_task_retries": -1 if opts.retry_calls else 0,
            **(self._central if opts.central else self._spread),
        }
        name = None
        if opts.named:  # unique, so two campaigns on one cluster never share an actor
            name = settings["name"] = f"tdagger-{cls.__name__.lower()}-{uuid.uuid4().hex[:12]}"
        actor = ray.remote(cls).options(**settings).remote(*args, **init)
        return Handle(self, actor, label, actor_name=name)

    def threshold_client(self, server: Handle, timeout_s: float | None = None) -> Any:
        """A :class:`RemoteThresholdClient` of ``server``, a named actor."""
        if server.actor_name is None:
            raise ValueError(f"{server.label} is not a named actor: collectors cannot find it (spawn it named)")
        return RemoteThresholdClient(server.actor_name, timeout_s)

    def client(self, handle: Handle, timeout_s: float | None = None) -> Any:
        """A :class:`RemoteClient` of ``handle``, a named actor."""
        if handle.actor_name is None:
            raise ValueError(f"{handle.label} is not a named actor: other actors cannot find it (spawn it named)")
        return RemoteClient(handle.actor_name, timeout_s)

    def named_client(self, name: str, timeout_s: float | None = None, namespace: str | None = None) -> Any:
        """A :class:`RemoteClient` of the named actor ``name`` in ``namespace`` (e.g. another campaign's pool)."""
        return RemoteClient(name, timeout_s, namespace)

    # -- calls -----------------------------------------------------------------------------------------
    def submit(self, handle: Handle, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        """``actor.method.remote(*args, **kwargs)``; a dict argument holding references goes by ``__ray_call__``."""
        if _holds_refs(args):
            return handle.target.__ray_call__.remote(_call_resolved, method, args, kwargs)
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
        except ray.exceptions.RayTaskError as err:
            if isinstance(getattr(err, "cause", None), NotInstalled):  # a restarted actor, not yet reinstalled
                raise ActorLost(f"NotInstalled: {err.cause}") from err
            raise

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
