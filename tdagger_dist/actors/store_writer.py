"""The store writer: the single writer of the episode store and the only place that decides retention."""

from __future__ import annotations

import logging
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tdagger_dist.actors.backend import ActorOptions
from tdagger_dist.core.episode import Episode
from tdagger_dist.storage import EpisodeStore

logger = logging.getLogger(__name__)


def _killer(store: Path, kill_at: dict[str, list[int]]) -> Callable[[str, int], None]:
    """``after_write`` hook of injected faults: SIGKILL once a listed part of a listed append is on disk.

    ``kill_at[part]`` lists the first record indices of the appends to kill at. Each fault fires once per campaign:
    a marker file next to the store records it (the retried commit after the restart then goes through).
    """

    def hook(part: str, first_index: int) -> None:
        if first_index not in kill_at.get(part, ()):
            return
        marker = store.parent / f"fault_writer_{part}_{first_index}.done"
        if marker.exists():
            return
        marker.touch()
        logger.warning("store writer: injected kill after writing %s of record %d", part, first_index)
        os.kill(os.getpid(), signal.SIGKILL)

    return hook


class StoreWriter:
    """Owns an :class:`EpisodeStore` opened for appending; commits whole episodes under the round budgets."""

    #: No CPU. Ray restarts it after a crash (reopening the store repairs a torn tail) and retries the calls in
    #: flight: a commit is idempotent by episode id, setting a round's budget again changes nothing, the rest reads.
    actor_options = ActorOptions(max_restarts=-1, retry_calls=True, kills=("kill_at",))

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        dims: dict[str, int] | None = None,
        task: str | None = None,
        family: str | None = None,
        kill_at: dict[str, list[int]] | None = None,
    ) -> None:
        exists = os.path.exists(os.path.join(path, "zarr.json"))
        if not exists and dims is None:
            raise ValueError(f"no store at {path} and no dims given to create one")
        if exists:
            self.store = EpisodeStore.open(path, mode="a")
            if task is not None and family is not None:
                try:
                    self.store.check_task(task, family)
                except BaseException:
                    self.store.close()
                    raise
        else:
            self.store = EpisodeStore.create(path, **dims, task=task, family=family)
        if kill_at:
            self.store.after_write = _killer(Path(path), dict(kill_at))

    def set_round_budget(self, round: int, budget: int, policy: str = "truncate") -> None:
        """Fix round ``round``'s retained expert-action budget B."""
        self.store.set_round_budget(round, budget, policy)

    def commit(self, episodes: list[Episode]) -> list[dict[str, Any]]:
        """Commit in order (budget decision, idempotent by episode id); returns one summary per episode."""
        results = self.store.commit_many(episodes)
        return [
            {"episode_id": e.episode_id.key, "status": str(r.status), "retained": r.retained, "wasted": r.wasted}
            for e, r in zip(episodes, results, strict=True)
        ]

    def ledger(self, round: int) -> dict[str, Any]:
        """The round's ledger summary (retained, spent, wasted by reason, is_full, ...)."""
        return self.store.ledger(round).summary()

    def last_seqs(self, round: int) -> dict[int, int]:
        """Highest episode_seq per actor among round ``round``'s records (a resumed round continues after them)."""
        out: dict[int, int] = {}
        for r in self.store.records():
            if r["round"] == round and r["source"] != "id_demo":
                out[r["actor_id"]] = max(out.get(r["actor_id"], -1), r["episode_seq"])
        return out

    def close(self) -> None:
        """Close the store (release the writer lock)."""
        self.store.close()
