"""Ray wrappers: the only module that turns the plain actor classes into Ray actors."""

from __future__ import annotations

from typing import Any

import ray

from tdagger_dist.actors.collector import Collector
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer
from tdagger_dist.core.fta import TimingFeedback


class RemoteThresholdClient:
    """A collector's view of the threshold-server actor: blocking ``get``/``report`` through its handle."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle

    def get(self, task: str) -> Any:
        """(gamma, version) of ``task``."""
        return ray.get(self.handle.get.remote(task))

    def report(self, task: str, *, round: int, actor_id: int, episode_id: str, feedback: TimingFeedback) -> Any:
        """Apply feedback on the server and wait for it (so the next episode sees the new gamma)."""
        return ray.get(
            self.handle.report.remote(task, round=round, actor_id=actor_id, episode_id=episode_id, feedback=feedback)
        )


def threshold_server_actor(run_dir: str, *, beta: float) -> Any:
    """The threshold server as a Ray actor (no CPU reserved: it only does arithmetic and appends a log line)."""
    return ray.remote(num_cpus=0, max_restarts=-1)(ThresholdServer).remote(run_dir, beta=beta)


def store_writer_actor(path: str, *, dims: dict[str, int] | None = None) -> Any:
    """The store writer as a Ray actor (single writer of the store)."""
    return ray.remote(num_cpus=0)(StoreWriter).remote(path, dims=dims)


def collector_actor(server: Any, *, max_restarts: int = 2, **kwargs: Any) -> Any:
    """A collector as a Ray actor holding one CPU; ``kwargs`` go to :class:`Collector`."""
    cls = ray.remote(num_cpus=1, max_restarts=max_restarts)(Collector)
    return cls.remote(threshold_client=RemoteThresholdClient(server), **kwargs)
