"""Zarr storage: the crash-safe ``EpisodeStore`` (the only code knowing the layout), sampler and exports."""

from tdagger_dist.storage.store import (
    SCHEMA_VERSION,
    CommitResult,
    EpisodeIdCollisionError,
    EpisodeStore,
    StoreCorruptError,
    StoreLockedError,
    StoreReadOnlyError,
    StoreTaskError,
)

__all__ = [
    "SCHEMA_VERSION",
    "CommitResult",
    "EpisodeIdCollisionError",
    "EpisodeStore",
    "StoreCorruptError",
    "StoreLockedError",
    "StoreReadOnlyError",
    "StoreTaskError",
]
