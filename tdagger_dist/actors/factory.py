"""Ray wrappers: the only module that turns the plain actor classes into Ray actors."""

from __future__ import annotations

import hashlib
import os
from typing import Any

import ray

from tdagger_dist.actors.backend import WaitTimeout
from tdagger_dist.actors.collector import Collector
from tdagger_dist.actors.learner import Learner
from tdagger_dist.actors.logger import CampaignLogger
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer
from tdagger_dist.core.fta import TimingFeedback


class RemoteThresholdClient:
    """A collector's view of the threshold-server actor, found by name: blocking ``get``/``report`` calls.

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


def threshold_server_actor(
    run_dir: str,
    *,
    beta: float,
    name: str | None = None,
    kill_after_seq: tuple[int, ...] = (),
    options: dict[str, Any] | None = None,
) -> Any:
    """The threshold server as a named Ray actor (no CPU reserved: it does arithmetic and appends a log line).

    ``name`` defaults to one derived from ``run_dir``, so two campaigns on one cluster never share a server. Ray
    restarts it after a crash (it restores itself from its log) and retries the calls in flight: every command is
    idempotent (feedback by episode id, a round's reset once), so a retried call changes nothing twice.
    ``options`` (placement: a scheduling strategy or custom resources) go to ``.options``, as for every actor here.
    """
    name = name or server_name(run_dir)
    cls = ray.remote(num_cpus=0, max_restarts=-1, max_task_retries=-1)(ThresholdServer)
    return cls.options(name=name, **(options or {})).remote(run_dir, beta=beta, kill_after_seq=kill_after_seq)


def server_name(run_dir: str) -> str:
    """The threshold server's actor name for a run directory."""
    digest = hashlib.sha1(os.path.abspath(run_dir).encode()).hexdigest()[:12]
    return f"tdagger-threshold-{digest}"


def store_writer_actor(
    path: str,
    *,
    dims: dict[str, int] | None = None,
    task: str | None = None,
    family: str | None = None,
    kill_at: dict[str, list[int]] | None = None,
    options: dict[str, Any] | None = None,
) -> Any:
    """The store writer as a Ray actor (single writer of the store).

    Ray restarts it after a crash (reopening the store repairs a torn tail) and retries the calls in flight: a
    commit is idempotent by episode id, setting a round's budget again changes nothing, the rest only reads.
    """
    cls = ray.remote(num_cpus=0, max_restarts=-1, max_task_retries=-1)(StoreWriter)
    return cls.options(**(options or {})).remote(path, dims=dims, task=task, family=family, kill_at=kill_at)


def collector_actor(
    server_name: str,
    *,
    max_restarts: int = 2,
    num_cpus: float = 1.0,
    threshold_timeout_s: float | None = None,
    options: dict[str, Any] | None = None,
    **kwargs: Any,
) -> Any:
    """A collector as a Ray actor holding one CPU; ``kwargs`` go to :class:`Collector`.

    After a crash Ray restarts it (up to ``max_restarts``) with the same constructor arguments: env, oracle and the
    threshold-server handle come back, the policy and gate do not; the driver reinstalls them and a new incarnation
    (see ``campaign.collect``). The constructor arguments are plain values, not object refs (ray#53727).
    """
    cls = ray.remote(num_cpus=num_cpus, max_restarts=max_restarts)(Collector)
    client = RemoteThresholdClient(server_name, threshold_timeout_s)
    return cls.options(**(options or {})).remote(threshold_client=client, **kwargs)


def learner_actor(
    run_dir: str,
    task: str,
    *,
    policy: dict[str, Any] | None = None,
    num_cpus: float = 0.0,
    threads: int = 0,
    variants: list[dict[str, Any]] | None = None,
    kill_at_step: int | None = None,
    options: dict[str, Any] | None = None,
) -> Any:
    """The learner as a Ray actor; by default it reserves no CPU (it trains while the collectors idle).

    Ray restarts it after a crash and retries the call in flight: a fine-tune starts again from the previous
    version's checkpoint on disk (the new version is saved only when it ends).
    """
    cls = ray.remote(num_cpus=num_cpus, max_restarts=-1, max_task_retries=-1)(Learner)
    return cls.options(**(options or {})).remote(
        run_dir, task, policy=policy, threads=threads, variants=variants, kill_at_step=kill_at_step
    )


def logger_actor(run_dir: str, *, options: dict[str, Any] | None = None, **kwargs: Any) -> Any:
    """The campaign logger as a Ray actor (owns the W&B run); ``kwargs`` go to :class:`CampaignLogger`."""
    return ray.remote(num_cpus=0)(CampaignLogger).options(**(options or {})).remote(run_dir, **kwargs)
