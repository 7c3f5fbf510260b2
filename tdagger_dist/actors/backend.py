"""Where the campaign's actors run: small handles over two backends, ``local`` and ``ray``.

The driver never talks to Ray. It asks a :class:`Backend` to ``spawn`` each actor (threshold server, collectors,
store writer, learner, logger: plain classes, each declaring how it runs as an actor in its ``actor_options``) and
gets :class:`Handle` objects with three verbs::

    server = backend.spawn(ThresholdServer, label="threshold_server", run_dir=run_dir, beta=0.05)
    ref = handle.submit("run_episode", round, seq)   # start a call; a backend-specific reference
    value = handle.call("ledger", round)             # start and wait
    handle.tell("log", metrics)                      # fire and forget

plus ``backend.wait(refs)`` (one finished reference, completion order) and ``backend.get(ref)`` (its value;
:class:`ActorLost` when the actor died under it). A reference returned by one handle may be passed as an argument
to another, or as a value of a dict argument (a collector's ``set_state({"policy": ref})``): under Ray the policy
message then travels through the object store once and every collector reads it.

* :class:`LocalBackend`: the plain classes in the driver's process; a call runs when it is submitted, so
  completion order is submission order; nothing can die, nothing restarts; ``import ray`` never happens. With one
  collector it is the paper's sequential Algorithm 1, the reference the Ray backend must reproduce.
* ``RayBackend`` (``actors.ray_backend``): the same classes as Ray actors; imported only when asked for.
"""

from __future__ import annotations

import abc
import socket
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ActorOptions:
    """How an actor class runs on a cluster (its ``actor_options``); the local backend heeds only ``kills``.

    ``max_restarts``: how often Ray restarts it after a crash (-1: without limit); ``retry_calls``: Ray retries the
    calls in flight after a restart (only for actors whose every command is idempotent); ``central``: placed with
    the central actors (``resources.central``), else spread like the collectors; ``named``: it gets a unique name
    that other actors find it by; ``kills``: its constructor arguments that inject a process kill (refused
    in-process: the kill would end the driver).
    """

    num_cpus: float = 0.0
    max_restarts: int = 0
    retry_calls: bool = False
    central: bool = True
    named: bool = False
    kills: tuple[str, ...] = ()


def options_of(cls: type) -> ActorOptions:
    """``cls.actor_options``, or the defaults for a class that declares none (a test's stand-in)."""
    return getattr(cls, "actor_options", None) or ActorOptions()


class ActorLost(RuntimeError):
    """The actor behind a reference died (a collector crash); its request did not complete."""


class NotInstalled(RuntimeError):
    """A restarted actor was called before its state was installed again; the call did nothing.

    Raised by the actor (a collector's ``run_episode`` before ``set_state``). A backend whose actors restart (Ray)
    reports it as :class:`ActorLost`: under load a collector can restart and take a request submitted to its old
    incarnation before the scheduler has seen that incarnation fail and installed the policy and gate again, and
    that request must run again after the reinstall, like one lost with the old incarnation.
    """


class WaitTimeout(RuntimeError):
    """A call did not finish within its timeout; the message names the actor and the method waited for."""


class Handle:
    """One actor, as the driver sees it: ``submit`` / ``call`` / ``tell`` its methods by name.

    ``timeout_s`` bounds every :meth:`call` (None: no bound); past it :class:`WaitTimeout` names this actor and the
    method. The local backend runs a call to its end when it is submitted, so only the Ray backend can time out.
    """

    def __init__(
        self,
        backend: Backend,
        target: Any,
        label: str,
        timeout_s: float | None = None,
        actor_name: str | None = None,
    ) -> None:
        self.backend, self.target, self.label, self.timeout_s = backend, target, label, timeout_s
        self.actor_name = actor_name  # the name other actors find it by (a named Ray actor), else None

    def submit(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """Start ``method(*args, **kwargs)``; returns a reference for :meth:`Backend.wait` / :meth:`Backend.get`."""
        return self.backend.submit(self, method, args, kwargs)

    def call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """Run ``method`` and return its value (within ``timeout_s``)."""
        ref = self.submit(method, *args, **kwargs)
        return self.backend.get(ref, timeout_s=self.timeout_s, what=f"{self.label}.{method}")

    def tell(self, method: str, *args: Any, **kwargs: Any) -> None:
        """Run ``method`` without waiting for it (logging)."""
        self.submit(method, *args, **kwargs)

    def __repr__(self) -> str:
        return f"Handle({self.label!r} on {self.backend.name})"


class Backend(abc.ABC):
    """Builds the campaign's actors and runs calls on them (see the module docstring)."""

    name: str = "?"
    #: The Ray dashboard's address, when there is one.
    dashboard_url: str | None = None

    # -- the actors -------------------------------------------------------------------------------------
    @abc.abstractmethod
    def spawn(self, cls: type, *args: Any, label: str, options: ActorOptions | None = None, **init: Any) -> Handle:
        """An actor of ``cls(*args, **init)`` run as ``options`` say (default: :func:`options_of` ``cls``)."""

    @abc.abstractmethod
    def threshold_client(self, server: Handle, timeout_s: float | None = None) -> Any:
        """What a collector holds to reach ``server`` (it waits at most ``timeout_s`` for each call)."""

    def client(self, handle: Handle, timeout_s: float | None = None) -> Any:
        """What another actor (or a thread) holds to call ``handle``'s methods and wait for them (the expert pool).

        The local backend gives the object itself; Ray a client that finds the named actor by name.
        """
        return handle.target

    def named_client(self, name: str, timeout_s: float | None = None, namespace: str | None = None) -> Any:
        """A client of an actor another process made, found by its ``name`` (and its driver's ``namespace``)."""
        raise ValueError(f"the {self.name} backend's actors live in their own process: none can be found by name")

    def logger(self, run_dir: str, **kwargs: Any) -> Handle:
        """The campaign logger (``spawn`` of :class:`~tdagger_dist.actors.logger.CampaignLogger`)."""
        from tdagger_dist.actors.logger import CampaignLogger

        return self.spawn(CampaignLogger, label="logger", run_dir=run_dir, **kwargs)

    def place(self, *, central: str = "driver", spread_collectors: bool = True, learner_cpus: float = 0.0) -> None:
        """Where the actors made after this call go (``ResourcesConfig.central``, ``spread_collectors``).

        Raises ValueError when no node can take the central actors. One process has nowhere else to put them.
        """
        return None

    def nodes_of(self, handles: list[Handle]) -> dict[str, str | None]:
        """The node each actor runs on, by label (None where it is not known)."""
        return {h.label: "local" for h in handles}

    # -- calls -----------------------------------------------------------------------------------------
    @abc.abstractmethod
    def submit(self, handle: Handle, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        """Start a call on ``handle``'s actor."""

    @abc.abstractmethod
    def wait(self, refs: list[Any], *, timeout_s: float | None = None) -> Any:
        """One reference of ``refs`` that has finished (completion order); None if none did within ``timeout_s``."""

    @abc.abstractmethod
    def get(self, ref: Any, *, timeout_s: float | None = None, what: str = "a call") -> Any:
        """The value of a call.

        Raises :class:`ActorLost` if its actor died (or, restarted by the backend, was called before its state
        was installed again: :class:`NotInstalled`), :class:`WaitTimeout` (naming ``what``) if it did not finish
        within ``timeout_s``, or the call's own error.
        """

    def finished(self, refs: list[Any]) -> list[Any]:
        """Those of ``refs`` that have finished, without waiting (in the order given)."""
        return list(refs)

    def wait_restarted(self, handle: Handle, timeout_s: float = 300.0) -> bool:
        """After :class:`ActorLost`: wait until the actor is back (True) or gone for good (False)."""
        return False

    def restart(self, handle: Handle) -> None:
        """Kill a hung actor so that it restarts (its calls in flight end in :class:`ActorLost`)."""
        raise NotImplementedError(f"the {self.name} backend cannot restart {handle.label}")

    def stop(self, handles: list[Handle]) -> None:  # noqa: B027 - optional hook: local actors need no release
        """Release the actors (the backend itself stays usable)."""

    def shutdown(self) -> None:  # noqa: B027 - optional hook: nothing to disconnect locally
        """Disconnect (a Ray instance this backend started is stopped)."""


@dataclass(eq=False)  # hashable by identity: the scheduler keys its in-flight table by reference
class _Done:
    """A local call that already ran: its value, or the exception it raised."""

    value: Any = None
    error: BaseException | None = None


class LocalBackend(Backend):
    """The actor classes in this process, called directly (see the module docstring)."""

    name = "local"

    def spawn(self, cls: type, *args: Any, label: str, options: ActorOptions | None = None, **init: Any) -> Handle:
        """A ``cls`` object in this process; an injected kill among ``init`` is refused."""
        opts = options or options_of(cls)
        kills = {k: init[k] for k in opts.kills if init.get(k)}
        if kills:
            raise ValueError(f"{label}: an injected kill ({kills}) needs the Ray backend (it would end this process)")
        return Handle(self, cls(*args, **init), label)

    def threshold_client(self, server: Handle, timeout_s: float | None = None) -> Any:
        """The server object itself (a local call cannot time out)."""
        return server.target

    def submit(self, handle: Handle, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> _Done:
        """Run the call now (references among the arguments, and among a dict argument's values, are resolved)."""
        args = tuple(self._resolved(a) for a in args)
        kwargs = {k: self._resolved(v) for k, v in kwargs.items()}
        try:
            return _Done(value=getattr(handle.target, method)(*args, **kwargs))
        except Exception as err:  # re-raised by get(), where the caller waits for it
            return _Done(error=err)

    def _resolved(self, value: Any) -> Any:
        if isinstance(value, dict):
            return {k: self.get(v) if isinstance(v, _Done) else v for k, v in value.items()}
        return self.get(value) if isinstance(value, _Done) else value

    def wait(self, refs: list[Any], *, timeout_s: float | None = None) -> Any:
        """The first reference (every local call is finished, in submission order)."""
        if not refs:
            raise ValueError("wait needs at least one reference")
        return refs[0]

    def get(self, ref: Any, *, timeout_s: float | None = None, what: str = "a call") -> Any:
        """The call's value, or its exception raised again (a local call has already finished: no timeout)."""
        if not isinstance(ref, _Done):
            raise TypeError(f"{ref!r} is not a reference of the local backend")
        if ref.error is not None:
            raise ref.error
        return ref.value


def make_backend(
    kind: str,
    *,
    address: str | None = None,
    runtime_env: dict[str, Any] | None = None,
    dashboard_host: str = "127.0.0.1",
) -> Backend:
    """The backend ``kind`` (``local`` or ``ray``); Ray is imported only for ``ray``.

    ``address`` names a Ray cluster (None: the connected one, else an embedded local instance with a dashboard on
    ``dashboard_host``, this machine only by default); ``runtime_env`` is passed to ``ray.init`` when this call
    connects.
    """
    if kind == "local":
        return LocalBackend()
    if kind == "ray":
        from tdagger_dist.actors.ray_backend import RayBackend

        return RayBackend(address=address, runtime_env=runtime_env, dashboard_host=dashboard_host)
    raise ValueError(f"backend={kind!r} must be one of ['local', 'ray']")


#: Seconds to wait for a Ray cluster's address to accept a connection before giving up.
CONNECT_TIMEOUT_S = 5.0


def check_address(address: str, source: str = "address", timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Raise ``ValueError`` when ``host:port`` (or ``ray://host:port``) does not accept a TCP connection in time.

    ``auto`` is left to ``ray.init`` (it finds a local cluster or raises). Ray itself retries an unanswered address
    for a long time, printing warnings; this check turns that into one message.
    """
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"{source}={address!r} must look like host:port, ray://host:port or auto")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as err:
        raise ValueError(
            f"{source}={address!r} does not answer ({err.strerror or err}, waited up to {timeout:.0f} s): start the "
            "cluster (`ray start --head`), fix the address, or unset RAY_ADDRESS for an embedded local instance"
        ) from None
