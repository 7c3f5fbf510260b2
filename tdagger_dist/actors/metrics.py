"""Ray application metrics for the dashboard (``ray.util.metrics``), no-ops outside a Ray worker.

Names are prefixed ``tdagger_``; the Ray dashboard's Metrics view (and its Prometheus endpoint) shows them with the
tags given here. Metrics must be created inside the worker that records them, so each actor builds its own.
"""

from __future__ import annotations

import sys
from typing import Any


def in_ray_worker() -> bool:
    """True inside a Ray actor or task (where application metrics are exported); never imports ray itself."""
    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None


class _Null:
    def set(self, value: float, tags: dict[str, str] | None = None) -> None:
        pass

    def inc(self, value: float = 1.0, tags: dict[str, str] | None = None) -> None:
        pass


def gauge(name: str, description: str, tag_keys: tuple[str, ...] = ()) -> Any:
    """A ``ray.util.metrics.Gauge`` in a Ray worker, else an object whose ``set`` does nothing."""
    if not in_ray_worker():
        return _Null()
    from ray.util.metrics import Gauge

    return Gauge(name, description=description, tag_keys=tag_keys)


def counter(name: str, description: str, tag_keys: tuple[str, ...] = ()) -> Any:
    """A ``ray.util.metrics.Counter`` in a Ray worker, else an object whose ``inc`` does nothing."""
    if not in_ray_worker():
        return _Null()
    from ray.util.metrics import Counter

    return Counter(name, description=description, tag_keys=tag_keys)
