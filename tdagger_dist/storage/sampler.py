"""Mixed ID/correction mini-batches of fixed-length action-chunk windows (docs/design.md §3, policy update).

Each batch holds a fixed number of samples from each pool, in the configured ratio (default 1:1, the paper's
setting): ``batch_size * a / (a + b)`` rounded to the nearest integer from the ID pool, the rest from the
correction pool. A sample is a start step ``t`` of one stored episode, drawn uniformly over the pool's valid
starts, and returns ``obs[t]`` with the action chunk ``action[t : t + chunk]``. A window never crosses an
episode end: steps past the end are padded with the episode's last action and masked False. ID-pool starts are
every step of an episode; correction-pool starts are only expert steps (``t >= takeover_step``), so a
correction sample never supervises a policy action.

With ``images=True`` (a camera policy on a camera store) a start must also be a row with a camera frame
(``image_mask``): collectors render only every ``execute``-th step, so a 100-step demo gives about 20 starts. The
frames of those rows are read once, at construction, and a batch adds ``image`` (B, H, W, 3) uint8.

Torch-free: batches are plain numpy dicts. The store's arrays are read into memory once, at construction.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tdagger_dist.storage.store import EpisodeStore

logger = logging.getLogger(__name__)

DEFAULT_ID_SOURCES = ("id_demo",)
DEFAULT_CORRECTION_SOURCES = ("correction",)


class MixedChunkSampler:
    """Sample mini-batches mixing ID demos and corrections at a fixed ratio.

    Args:
        store: the episode store to read (any mode).
        batch_size: samples per batch (>= 1).
        chunk: action-chunk length H (>= 1); docs/design.md §5 measured H = 10 (executing 5) as the good setting.
        ratio: ``(id, correction)`` weights, non-negative integers, not both 0. A pool with weight 0 is not
            sampled and may be empty.
        rounds: keep only episodes of these rounds (both pools); None keeps all.
        id_sources / correction_sources: the sources of each pool (e.g. ``("offline_bc",)`` as the
            correction pool of the Offline BC baseline).
        seed: seed of the numpy ``Generator``.
        images: sample only rows with a camera frame and return it (the store must be a camera store).
        state_columns: also return these columns of each sample's stored ``env_state`` as ``state`` (B, C)
            float32 (privileged training targets, e.g. ``sim.factory.object_position_columns``).

    Each batch is a dict of arrays: ``obs`` (B, obs_dim) float32, ``action`` (B, H, act_dim) float32,
    ``action_mask`` (B, H) bool, ``is_correction`` (B,) bool, ``episode_index`` (B,) int64 (store episode
    index), ``t`` (B,) int64 (step within the episode), and with ``images`` ``image`` (B, H, W, 3) uint8.
    """

    def __init__(
        self,
        store: EpisodeStore,
        batch_size: int,
        *,
        chunk: int = 10,
        ratio: tuple[int, int] = (1, 1),
        rounds: int | Sequence[int] | None = None,
        id_sources: Sequence[str] = DEFAULT_ID_SOURCES,
        correction_sources: Sequence[str] = DEFAULT_CORRECTION_SOURCES,
        seed: int = 0,
        images: bool = False,
        state_columns: Sequence[int] | None = None,
    ) -> None:
        for name, value in (("batch_size", batch_size), ("chunk", chunk)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be an integer >= 1")
        if (
            len(ratio) != 2
            or any(isinstance(r, bool) or not isinstance(r, int) or r < 0 for r in ratio)
            or sum(ratio) == 0
        ):
            raise ValueError(f"ratio={ratio!r} must be two integers >= 0, not both 0")
        overlap = set(id_sources) & set(correction_sources)
        if overlap:
            raise ValueError(f"id_sources and correction_sources share {sorted(overlap)}")
        self.batch_size = batch_size
        self.chunk = chunk
        self.ratio = (int(ratio[0]), int(ratio[1]))
        self.n_id = int(round(batch_size * self.ratio[0] / sum(self.ratio)))
        self.n_correction = batch_size - self.n_id
        self._rng = np.random.default_rng(seed)
        data = store.load_data(("obs", "action", "expert"))
        self._obs: NDArray[np.float32] = data["obs"]  # (N, obs_dim)
        self._action: NDArray[np.float32] = data["action"]  # (N, act_dim)
        self.images = bool(images)
        self._state: NDArray[np.float32] | None = None
        if state_columns is not None:
            env_state = store.load_data(("env_state",))["env_state"]  # (N, state_dim)
            cols = np.asarray(list(state_columns), dtype=np.int64)
            if cols.size == 0 or cols.min() < 0 or cols.max() >= env_state.shape[1]:
                raise ValueError(
                    f"state_columns={list(state_columns)!r} must be non-empty column indices of env_state "
                    f"(width {env_state.shape[1]})"
                )
            self._state = env_state[:, cols].astype(np.float32)
        framed: NDArray[np.bool_] | None = None
        if self.images:
            if store.image_size is None:
                raise ValueError(
                    f"images=True needs a camera store; {store.path} is a state store (no image_size): collect "
                    "with obs_mode rgb, or train a state policy"
                )
            framed = store.load_data(("image_mask",))["image_mask"]  # (N,) bool
            rows_with_frame = np.flatnonzero(framed)
            self._frames = store.read_rows("image", rows_with_frame)  # (F, H, W, 3) uint8
            self._frame_of = np.full(self._obs.shape[0], -1, dtype=np.int64)
            self._frame_of[rows_with_frame] = np.arange(rows_with_frame.size)
        starts, ends = store.episode_bounds()
        self._id_pool = _pool(store, starts, ends, data["expert"], id_sources, rounds, expert_only=False, framed=framed)
        self._corr_pool = _pool(
            store, starts, ends, data["expert"], correction_sources, rounds, expert_only=True, framed=framed
        )
        for name, pool, n in (
            ("ID", self._id_pool, self.n_id),
            ("correction", self._corr_pool, self.n_correction),
        ):
            if n > 0 and pool[0].size == 0:
                raise ValueError(
                    f"the {name} pool (sources {list(id_sources if name == 'ID' else correction_sources)}, "
                    f"rounds {rounds!r}) has no valid start{' with a camera frame' if self.images else ''}, but "
                    f"ratio={ratio!r} draws {n} per batch from it"
                )
        logger.info(
            "sampler: %d ID starts, %d correction starts, %d+%d per batch, chunk %d",
            self._id_pool[0].size,
            self._corr_pool[0].size,
            self.n_id,
            self.n_correction,
            chunk,
        )

    @property
    def state(self) -> NDArray[np.float32] | None:
        """The ``state_columns`` of every stored row (N, C), or None without them."""
        return self._state

    @property
    def n_starts(self) -> dict[str, int]:
        """Number of valid window starts in each pool."""
        return {"id": int(self._id_pool[0].size), "correction": int(self._corr_pool[0].size)}

    def sample(self) -> dict[str, NDArray[Any]]:
        """Draw one batch (layout in the class docstring): ID samples first, then corrections."""
        picks = [
            self._draw(self._id_pool, self.n_id),
            self._draw(self._corr_pool, self.n_correction),
        ]
        rows = np.concatenate([p[0] for p in picks])  # (B,) global start rows
        stop = np.concatenate([p[1] for p in picks])  # (B,) episode end rows (exclusive)
        offsets = np.arange(self.chunk)  # (H,)
        want = rows[:, None] + offsets[None, :]  # (B, H)
        mask = want < stop[:, None]
        idx = np.minimum(want, stop[:, None] - 1)  # pad with the episode's last action
        batch = {
            "obs": self._obs[rows],
            "action": self._action[idx],
            "action_mask": mask,
            "is_correction": np.concatenate([np.zeros(self.n_id, bool), np.ones(self.n_correction, bool)]),
            "episode_index": np.concatenate([p[2] for p in picks]),
            "t": np.concatenate([p[3] for p in picks]),
        }
        if self.images:
            batch["image"] = self._frames[self._frame_of[rows]]
        if self._state is not None:
            batch["state"] = self._state[rows]
        return batch

    def __iter__(self) -> Iterator[dict[str, NDArray[Any]]]:
        """Yield batches forever."""
        while True:
            yield self.sample()

    def _draw(self, pool: tuple[NDArray[np.int64], ...], n: int) -> tuple[NDArray[np.int64], ...]:
        """Draw ``n`` starts uniformly from a pool: (rows, episode end rows, episode index, step)."""
        rows, stops, episodes, steps = pool
        if n == 0:
            empty = np.zeros(0, np.int64)
            return empty, empty, empty, empty
        pick = self._rng.integers(0, rows.size, size=n)
        return rows[pick], stops[pick], episodes[pick], steps[pick]


def _pool(
    store: EpisodeStore,
    starts: NDArray[np.int64],
    ends: NDArray[np.int64],
    expert: NDArray[np.bool_],
    sources: Sequence[str],
    rounds: int | Sequence[int] | None,
    *,
    expert_only: bool,
    framed: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Return a pool's valid starts: global rows, their episode's end row, episode index, step in episode.

    ``framed`` (N,) keeps only rows with a camera frame.
    """
    chosen = store.episode_indices(list(sources), rounds) if sources else []
    parts: list[tuple[NDArray[np.int64], ...]] = []
    for i in chosen:
        row = np.arange(starts[i], ends[i], dtype=np.int64)
        if expert_only:
            row = row[expert[row]]
        if framed is not None:
            row = row[framed[row]]
        parts.append((row, np.full(row.size, ends[i]), np.full(row.size, i), row - starts[i]))
    if not parts:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, empty
    cols = [np.concatenate([p[k] for p in parts]).astype(np.int64) for k in range(4)]
    return cols[0], cols[1], cols[2], cols[3]
