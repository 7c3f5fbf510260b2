"""The crash-safe Zarr episode store with exact expert-action budget accounting (docs/design.md §4).

``EpisodeStore`` is the only code that knows the on-disk layout; everything else reads and writes episodes
through it. See the class docstring for the tree and the crash-safety argument.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import fcntl
import hashlib
import json
import logging
import math
import os
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import zarr
from numpy.typing import NDArray
from zarr.core.sync import sync
from zarr.storage import LocalStore

from tdagger_dist.core.budget import BudgetDecision, BudgetLedger, BudgetPolicy, DecisionStatus, WasteReason
from tdagger_dist.core.episode import (
    DATA_DTYPES,
    DATA_KEYS,
    DATA_WIDTHS,
    IMAGE_KEYS,
    SOURCES,
    Episode,
    EpisodeId,
    expert_segments,
)

logger = logging.getLogger(__name__)

SCHEMA_VERSION: Final = 1
FORMAT_NAME: Final = "tdagger_dist.EpisodeStore"
DEFAULT_TIME_CHUNK: Final = 1024
#: Frames per chunk of ``data/image``: 32 frames of 64 x 64 x 3 are 393 KB raw, compressed together.
DEFAULT_IMAGE_CHUNK: Final = 32
#: The camera frames' codec: zstd at a level that costs little next to rendering (see benchmarks/bench_store.py).
IMAGE_ZSTD_LEVEL: Final = 3
DEFAULT_BUDGETED_SOURCES: Final = ("correction",)
_INDEX_CHUNK: Final = 4096
_RECORDS_FILE: Final = "meta/records.jsonl"
# Fields a record line carries for integrity only (see ``_on_disk``); never part of the in-memory record.
_DISK_ONLY: Final = ("batch", "crc")
_LOCK_FILE: Final = "writer.lock"
# Arrays and metadata fields covered by a record's ``data_hash`` (see :func:`episode_data_hash`).
_HASH_ARRAYS: Final = ("obs", "action", "expert")
_HASH_DIGITS: Final = 16
# Record fields copied from (and back into) an ``Episode``'s metadata.
_EPISODE_FIELDS: Final = (
    "source",
    "task",
    "condition",
    "seed",
    "takeover_step",
    "policy_version",
    "success",
    "threshold",
    "threshold_version",
    "instruction",
)


class StoreReadOnlyError(PermissionError):
    """A write was attempted through a read-only ``EpisodeStore`` handle."""


class StoreLockedError(RuntimeError):
    """Another process holds the store's single-writer lock."""


class StoreCorruptError(ValueError):
    """The store is damaged somewhere other than its last entry: it is refused, never cut (the message says where)."""


class StoreTaskError(ValueError):
    """The store was made for another task (or family) than the command that opened it."""


class EpisodeIdCollisionError(ValueError):
    """A commit reused an episode id that already names a different episode (in the store or the same batch).

    Raised before anything of the batch is written. Episodes are the same when their ``seed``, ``source``,
    ``length`` (as committed, before any truncation) and ``data_hash`` (:func:`episode_data_hash`) agree.
    """


@dataclass(frozen=True)
class CommitResult:
    """What a commit did with one episode.

    ``retained`` counts expert actions kept; for a budgeted source it is what the round's budget was charged.
    ``episode_index`` is the index of the stored episode (for :meth:`EpisodeStore.episode`), None when nothing
    was stored (rejected or duplicate).
    """

    episode_key: str
    status: DecisionStatus
    budgeted: bool
    n_expert_actions: int
    retained: int
    wasted: int
    waste_reason: WasteReason | None
    n_steps_stored: int
    episode_index: int | None

    @property
    def stored(self) -> bool:
        """True when rows of the episode were written."""
        return self.n_steps_stored > 0


@dataclass
class _Scan:
    """The valid prefix of a store as found on disk, and what lies past it (a torn tail)."""

    records: list[dict[str, Any]]
    records_bytes: int  # byte length of the valid record lines
    disk_index_len: int
    disk_record_bytes: int
    disk_data_len: dict[str, int]
    partial_files: list[Path] = field(default_factory=list)

    @property
    def n_steps(self) -> int:
        return int(self.records[-1]["end"]) if self.records else 0

    def torn(self) -> dict[str, Any]:
        """Describe what a repair drops (empty dict when the store is clean)."""
        out: dict[str, Any] = {}
        if self.disk_index_len > len(self.records):
            out["index_entries"] = self.disk_index_len - len(self.records)
        if self.disk_record_bytes > self.records_bytes:
            out["record_bytes"] = self.disk_record_bytes - self.records_bytes
        rows = {k: n - self.n_steps for k, n in self.disk_data_len.items() if n > self.n_steps}
        if rows:
            out["data_rows"] = rows
        if self.partial_files:
            out["partial_files"] = len(self.partial_files)
        return out


class EpisodeStore:
    """A single-writer, append-only episode store on Zarr 3 (local filesystem).

    Layout (``T_total`` stored rows, ``R`` records)::

        <root>/
          zarr.json                  root attributes: format, schema_version, obs_dim, act_dim, state_dim,
                                     time_chunk, budgeted_sources, round_budgets {round: {budget, policy}},
                                     task and family (the task it was made for, if ``create`` named one),
                                     image_size [H, W] (a camera store only)
          writer.lock                flock held by the one writer (mode "a")
          data/
            obs         (T_total, obs_dim)   float32   } time-first, every stored episode's rows
            action      (T_total, act_dim)   float32   } concatenated in record order;
            expert      (T_total,)           bool      } chunks of ``time_chunk`` rows along time
            gate_score  (T_total,)           float32   }
            phase       (T_total,)           int8      }
            env_state   (T_total, state_dim) float32   }
            image       (T_total, H, W, 3)   uint8     } a camera store only (``image_size`` set): frames
            image_mask  (T_total,)           bool      } zstd-compressed, chunks of ``image_chunk`` rows
          meta/
            episode_ends  (R,) int64       cumulative end row of each record; fill value -1
            records.jsonl                  one JSON record per line: episode id and metadata, the budget
                                           decision, n_steps stored, start/end rows, ``length`` and
                                           ``data_hash`` of the episode as committed, ``truncated``

    Every commit decision is a record, including rejected ones (a failed suffix, a suffix past a full
    budget): they store no rows (``n_steps == 0``, the end repeats the previous one) but keep the expert
    actions they spent, so ``expert_actions_wasted`` is never lost and each round's :class:`BudgetLedger` is
    recomputed from the store on open (and checked against the ``expert`` rows actually stored). A correction
    whose suffix is truncated to fill the budget is stored as its policy prefix plus the first
    ``retain_steps`` expert steps; the dropped tail is only counted. Unbudgeted sources are stored whole.

    Record fields beyond the episode metadata: ``length`` and ``n_expert_actions`` describe the episode as
    committed (``n_steps`` is what was stored, shorter for a truncated one, 0 for a rejected one);
    ``data_hash`` is :func:`episode_data_hash` of the episode as committed; ``truncated`` is True exactly when
    the decision is ``truncated`` (its stored rows stop before the end of the episode). ``success`` keeps
    meaning "the episode as run succeeded": the stored rows reach success only when
    ``success and not truncated``.

    An episode id names one episode. Re-committing an identical episode (same ``seed``, ``source``, ``length``
    and ``data_hash``) is an idempotent ``duplicate``; committing a different episode under an id already
    recorded, or twice in one batch, raises :class:`EpisodeIdCollisionError` and writes nothing of the batch.

    Crash safety (against a killed process; power loss is not claimed: Zarr's ``LocalStore`` does not fsync).
    An append writes the data rows first, then the record lines, then the ``episode_ends`` entries. Zarr's
    ``LocalStore`` writes every chunk and metadata file to a temporary file and renames it, so a kill leaves
    each file either old or new, never half-written; an append therefore never damages rows already indexed.
    On open, index entry ``i`` is valid only if it is >= the previous end, its data rows exist in every
    data array, and record line ``i`` exists, parses, matches its checksum (``crc``, CRC-32 of the line's other
    fields) and names the same end. The first invalid entry and everything after it is a *torn tail* only when
    a killed writer can have left it: the invalid entry is the last index entry, or every index entry from it on
    is still the fill value -1 and the record lines past the valid prefix all belong to one final commit (each
    line carries ``batch``, the first index of its commit). Anything else — a garbled or edited record, a
    missing index chunk, with intact entries after it — raises :class:`StoreCorruptError` naming the entry,
    line and byte, in both modes, and changes nothing: cutting there would delete every later episode. Mode
    ``"a"`` repairs a torn tail: resets and drops those index entries first, then the record bytes, truncates
    data past the last valid end and removes leftover temporary files. Mode ``"r"`` never writes: it presents
    the same repaired view. ``crc`` and ``batch`` live on disk only (not in :meth:`records`); a record line without
    its ``crc`` is invalid.
    """

    # ---------------------------------------------------------------- construction
    def __init__(self, root: Path, group: zarr.Group, mode: Literal["r", "a"], lock_fd: int | None) -> None:
        self._root = root
        self._group = group
        self._mode = mode
        self._lock_fd = lock_fd
        self._closed = False
        attrs: dict[str, Any] = dict(group.attrs)
        self._dims = {name: int(attrs[name]) for name in ("obs_dim", "act_dim", "state_dim")}
        self._time_chunk = int(attrs["time_chunk"])
        self._task: str | None = attrs.get("task")
        self._family: str | None = attrs.get("family")
        self._budgeted = tuple(str(s) for s in attrs["budgeted_sources"])
        self._round_budgets: dict[int, tuple[int, BudgetPolicy]] = {
            int(r): (int(v["budget"]), BudgetPolicy(v["policy"])) for r, v in attrs["round_budgets"].items()
        }
        size = attrs.get("image_size")
        self._image_size: tuple[int, int] | None = None if size is None else (int(size[0]), int(size[1]))
        self._keys_data = DATA_KEYS if self._image_size is None else (*DATA_KEYS, *IMAGE_KEYS)
        self._data = {key: _array(group, f"data/{key}") for key in self._keys_data}
        self._ends_arr = _array(group, "meta/episode_ends")
        self._check_arrays()
        self._records: list[dict[str, Any]] = []
        self._records_bytes = 0
        self._stored: list[int] = []  # record index of each stored episode
        self._keys: dict[str, int] = {}
        self._ledgers: dict[int, BudgetLedger] = {}
        self.repaired: dict[str, Any] = {}
        #: Called as ``after_write(part, first_index)`` once each part of an append is on disk (``data``,
        #: ``records``, ``index``): where fault injection kills a writer mid-commit. None in normal use.
        self.after_write: Callable[[str, int], None] | None = None

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        *,
        obs_dim: int,
        act_dim: int,
        state_dim: int,
        budgeted_sources: Sequence[str] = DEFAULT_BUDGETED_SOURCES,
        time_chunk: int = DEFAULT_TIME_CHUNK,
        task: str | None = None,
        family: str | None = None,
        image_size: tuple[int, int] | None = None,
        image_chunk: int = DEFAULT_IMAGE_CHUNK,
    ) -> EpisodeStore:
        """Create an empty store at ``path`` (which must not exist) and return it open for appending.

        ``task`` and ``family`` name what the store holds episodes of; :meth:`check_task` refuses a command for
        another one. ``image_size=(H, W)`` makes a camera store: every episode must carry frames of that size.
        """
        root = Path(path)
        if root.exists():
            raise ValueError(f"path={str(root)!r} already exists; use EpisodeStore.open(path, mode='a')")
        dims = {"obs_dim": obs_dim, "act_dim": act_dim, "state_dim": state_dim, "time_chunk": time_chunk}
        for name, value in dims.items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be an integer >= 1")
        unknown = [s for s in budgeted_sources if s not in SOURCES]
        if unknown:
            raise ValueError(f"budgeted_sources={list(budgeted_sources)!r}: {unknown} not in {list(SOURCES)}")
        for name, value in (("task", task), ("family", family)):
            if value is not None and (not isinstance(value, str) or not value):
                raise ValueError(f"{name}={value!r} must be a non-empty string or None")
        if image_size is not None:
            ok = isinstance(image_size, tuple | list) and len(image_size) == 2
            if not ok or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in image_size):
                raise ValueError(f"image_size={image_size!r} must be None or (H, W), two integers >= 1")
            if isinstance(image_chunk, bool) or not isinstance(image_chunk, int) or image_chunk < 1:
                raise ValueError(f"image_chunk={image_chunk!r} must be an integer >= 1")
        attrs: dict[str, Any] = {
            **dims,
            "budgeted_sources": list(dict.fromkeys(budgeted_sources)),
            "round_budgets": {},
            **({"task": task} if task is not None else {}),
            **({"family": family} if family is not None else {}),
            **({"image_size": [int(v) for v in image_size]} if image_size is not None else {}),
        }
        group = zarr.open_group(store=LocalStore(root), mode="w-", attributes=attrs)
        widths = {"obs_dim": obs_dim, "act_dim": act_dim, "state_dim": state_dim}
        for key in DATA_KEYS:
            width = DATA_WIDTHS[key]
            tail = () if width is None else (widths[width],)
            group.create_array(
                f"data/{key}",
                shape=(0, *tail),
                chunks=(time_chunk, *tail),
                dtype=DATA_DTYPES[key],
                fill_value=DATA_DTYPES[key].type(0),
            )
        if image_size is not None:
            h, w = (int(v) for v in image_size)
            group.create_array(
                "data/image",
                shape=(0, h, w, 3),
                chunks=(image_chunk, h, w, 3),
                dtype=np.uint8,
                fill_value=0,
                compressors=zarr.codecs.ZstdCodec(level=IMAGE_ZSTD_LEVEL),
            )
            group.create_array("data/image_mask", shape=(0,), chunks=(time_chunk,), dtype=np.bool_, fill_value=False)
        group.create_array("meta/episode_ends", shape=(0,), chunks=(_INDEX_CHUNK,), dtype=np.int64, fill_value=-1)
        (root / _RECORDS_FILE).touch()
        # The format marker goes last: a create killed half-way leaves a directory that is not a store.
        group.update_attributes({"format": FORMAT_NAME, "schema_version": SCHEMA_VERSION})
        logger.info("created episode store at %s (schema %d, dims %s)", root, SCHEMA_VERSION, widths)
        return cls.open(root, mode="a")

    @classmethod
    def open(cls, path: str | os.PathLike[str], mode: Literal["r", "a"] = "r") -> EpisodeStore:
        """Open a store: ``"a"`` takes the writer lock and repairs a torn tail; ``"r"`` never writes."""
        if mode not in ("r", "a"):
            raise ValueError(f"mode={mode!r} must be 'r' (read-only) or 'a' (append)")
        root = Path(path)
        if not (root / "zarr.json").is_file():
            raise ValueError(f"path={str(root)!r} is not an episode store (no zarr.json)")
        try:
            group = zarr.open_group(store=LocalStore(root, read_only=True), mode="r")
        except (ValueError, KeyError, TypeError) as err:  # zarr.json that is not JSON or not a group's metadata
            raise StoreCorruptError(f"store {root}: zarr.json cannot be read ({type(err).__name__}: {err})") from None
        _check_schema(root, dict(group.attrs))  # before taking the lock: never touch a foreign directory
        if not (root / _RECORDS_FILE).is_file():
            raise StoreCorruptError(
                f"store {root} has no {_RECORDS_FILE}: its episodes cannot be identified; restore it from a copy"
            )
        lock_fd = _take_lock(root) if mode == "a" else None
        store: EpisodeStore | None = None
        try:
            if mode == "a":
                group = zarr.open_group(store=LocalStore(root), mode="r+")
            store = cls(root, group, mode, lock_fd)
            store._load()
        except BaseException:
            if store is not None:
                store._lock_fd = None  # closed here, not again (maybe a reused descriptor) by its __del__
            if lock_fd is not None:
                os.close(lock_fd)
            raise
        return store

    def close(self) -> None:
        """Release the writer lock; the handle can still read but no longer write."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        self._closed = True

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_lock_fd", None) is not None:
            self.close()

    # ---------------------------------------------------------------- open: scan, repair, rebuild
    def _check_arrays(self) -> None:
        """Check every array's dtype and width against the root attributes."""
        for key, arr in self._data.items():
            if key == "image":
                assert self._image_size is not None
                if arr.dtype != np.uint8 or arr.shape[1:] != (*self._image_size, 3):
                    raise ValueError(
                        f"data/image has dtype {arr.dtype} shape {arr.shape}; expected uint8 and trailing shape "
                        f"{(*self._image_size, 3)} (image_size)"
                    )
                continue
            if key == "image_mask":
                if arr.dtype != np.bool_ or arr.ndim != 1:
                    raise ValueError(f"data/image_mask has dtype {arr.dtype} shape {arr.shape}; expected bool, 1-D")
                continue
            width = DATA_WIDTHS[key]
            want = (0,) if width is None else (0, self._dims[width])
            if arr.dtype != DATA_DTYPES[key] or arr.ndim != len(want) or arr.shape[1:] != want[1:]:
                raise ValueError(
                    f"data/{key} has dtype {arr.dtype} shape {arr.shape}; expected dtype {DATA_DTYPES[key]} "
                    f"and trailing shape {want[1:]}"
                )
        if self._ends_arr.dtype != np.int64 or self._ends_arr.ndim != 1:
            raise ValueError(f"meta/episode_ends has dtype {self._ends_arr.dtype}; expected int64, 1-D")

    def _scan(self) -> _Scan:
        """Find the valid prefix of index entries and records (reads only)."""
        raw = (self._root / _RECORDS_FILE).read_bytes()
        ends = np.asarray(self._ends_arr[:], dtype=np.int64)
        data_len = {key: int(arr.shape[0]) for key, arr in self._data.items()}
        max_end = min(data_len.values())
        records: list[dict[str, Any]] = []
        offset, prev, why = 0, 0, ""
        for i, end in enumerate(ends.tolist()):
            rec, why = _entry_problem(raw, offset, i, end, prev, max_end)
            if why:
                break
            newline = raw.find(b"\n", offset)
            for key in _DISK_ONLY:  # checked above; the in-memory record is what was committed
                rec.pop(key, None)
            records.append(rec)
            offset, prev = newline + 1, end
        partial = [p for p in self._root.rglob("*.partial") if p.is_file()]
        scan = _Scan(records, offset, len(ends), len(raw), data_len, partial)
        self._refuse_damage_before_the_tail(scan, raw, ends, why)
        return scan

    def _refuse_damage_before_the_tail(self, scan: _Scan, raw: bytes, ends: NDArray[np.int64], why: str) -> None:
        """Raise :class:`StoreCorruptError` unless what failed the scan is a torn tail (docs/design.md §4).

        An append writes rows, then record lines, then index entries, and a repair resets index entries before it
        cuts records; so a killed writer leaves either a damaged *last* index entry or index entries that are all
        still the fill value -1 from the first invalid one on. Anything else (a garbled record or a missing index
        chunk with valid entries after it) is damage, and cutting there would delete every later episode.
        """
        i = len(scan.records)
        if i >= len(ends) - 1:
            return
        if bool(np.all(ends[i:] == -1)):
            why = _unindexed_problem(raw[scan.records_bytes :], i)
            if not why:
                return
        later = int(np.count_nonzero(ends[i + 1 :] != -1)) or len(ends) - i - 1
        raise StoreCorruptError(
            f"store {self._root} is damaged at index entry {i} of {len(ends)} (meta/episode_ends[{i}] = "
            f"{int(ends[i])}; {_RECORDS_FILE} line {i + 1}, byte {scan.records_bytes}): {why}. {later} later "
            "entries look intact, so this is not a torn tail and nothing was cut: restore the store from a copy"
        )

    def _load(self) -> None:
        """Scan, repair (mode ``"a"``) and rebuild the in-memory index and ledgers."""
        scan = self._scan()
        self.repaired = scan.torn()
        if self.repaired:
            if self._mode == "a":
                self._repair(scan)
                logger.warning("repaired a torn tail of %s: dropped %s", self._root, self.repaired)
            else:
                logger.info("read-only view of %s ignores a torn tail: %s", self._root, self.repaired)
        self._records = scan.records
        self._records_bytes = scan.records_bytes
        self._stored = [i for i, rec in enumerate(self._records) if rec["n_steps"] > 0]
        self._keys = {rec["key"]: i for i, rec in enumerate(self._records)}
        if len(self._keys) != len(self._records):
            raise ValueError(f"store {self._root} holds a repeated episode key; the store is corrupt")
        self._ledgers = self._rebuild_ledgers()

    def _repair(self, scan: _Scan) -> None:
        """Drop the torn tail found by ``scan``; each step is idempotent, so a kill during repair is safe."""
        n, n_steps = len(scan.records), scan.n_steps
        if scan.disk_index_len > n:
            # Index first (a kill after it leaves fill values past the prefix: still a torn tail), and each dropped
            # entry overwritten with the fill value before the shrink: Zarr keeps stale values in a chunk that is
            # only partly cut by a shrink, and they would reappear when the array grows again.
            self._ends_arr[n:] = -1
            self._ends_arr.resize((n,))
        with open(self._root / _RECORDS_FILE, "r+b") as f:
            f.truncate(scan.records_bytes)
        for arr in self._data.values():
            if arr.shape[0] > n_steps:
                arr.resize((n_steps, *arr.shape[1:]))
        for p in scan.partial_files:
            p.unlink(missing_ok=True)

    def _rebuild_ledgers(self) -> dict[int, BudgetLedger]:
        """Recompute every round's ledger from the records; check each record's fields and its ``expert`` rows."""
        by_round: dict[int, list[BudgetDecision]] = {}
        for rec in self._records:
            if rec["truncated"] != (rec["status"] == DecisionStatus.TRUNCATED.value):
                raise ValueError(
                    f"record {rec['key']!r} has truncated={rec['truncated']!r} but status={rec['status']!r} "
                    "(truncated must be true exactly for status 'truncated'); the store is corrupt"
                )
            if rec["budgeted"]:
                by_round.setdefault(int(rec["round"]), []).append(BudgetDecision.from_dict(rec["decision"]))
        ledgers: dict[int, BudgetLedger] = {}
        for rnd, decisions in by_round.items():
            if rnd not in self._round_budgets:
                raise ValueError(f"store {self._root} has budgeted records of round {rnd} but no budget for it")
            budget, policy = self._round_budgets[rnd]
            ledgers[rnd] = BudgetLedger.from_decisions(budget, policy, decisions)
        for rnd, (budget, policy) in self._round_budgets.items():
            ledgers.setdefault(rnd, BudgetLedger(budget, policy))
        budgeted_stored = [i for i in self._stored if self._records[i]["budgeted"]]
        if budgeted_stored:
            expert = self._read("expert", slice(0, self.n_steps))
            for i in budgeted_stored:
                rec = self._records[i]
                kept = int(np.count_nonzero(expert[rec["start"] : rec["end"]]))
                if kept != rec["decision"]["retain_steps"]:
                    raise ValueError(
                        f"record {rec['key']!r} retains {rec['decision']['retain_steps']} expert actions but "
                        f"{kept} are stored; the store is corrupt"
                    )
        return ledgers

    # ---------------------------------------------------------------- properties
    @property
    def path(self) -> Path:
        """Root directory of the store."""
        return self._root

    @property
    def mode(self) -> str:
        """``"r"`` or ``"a"``."""
        return self._mode

    @property
    def dims(self) -> dict[str, int]:
        """``{"obs_dim", "act_dim", "state_dim"}``."""
        return dict(self._dims)

    @property
    def image_size(self) -> tuple[int, int] | None:
        """``(H, W)`` of a camera store's frames; None in a state store."""
        return self._image_size

    @property
    def data_keys(self) -> tuple[str, ...]:
        """The data arrays this store holds: ``DATA_KEYS``, plus ``IMAGE_KEYS`` in a camera store."""
        return self._keys_data

    @property
    def task(self) -> str | None:
        """The task the store holds episodes of (None in a store made before stores recorded it)."""
        return self._task

    @property
    def family(self) -> str | None:
        """The task's family (None in a store made before stores recorded it)."""
        return self._family

    def check_task(self, task: str, family: str) -> None:
        """Raise :class:`StoreTaskError` unless the store is for ``task`` (of ``family``), or records neither."""
        if self._family is not None and self._family != family:
            raise StoreTaskError(
                f"store {self._root} holds episodes of {self._task!r} (family {self._family!r}); it cannot take "
                f"task={task!r} of family {family!r}: use another store path"
            )
        if self._task is not None and self._task != task:
            raise StoreTaskError(
                f"store {self._root} holds episodes of task {self._task!r}, not task={task!r}: use another store "
                f"path (variants of one family share ID demos only through `tdagger bench`)"
            )

    def retag(self, task: str, family: str) -> None:
        """Make the store a store of ``task``: allowed within the family it records (bench cells share ID demos)."""
        self._require_writable()
        if self._family is not None and self._family != family:
            raise StoreTaskError(
                f"store {self._root} is of family {self._family!r}; it cannot become a store of task={task!r} "
                f"(family {family!r})"
            )
        self._group.update_attributes({"task": task, "family": family})
        self._task, self._family = task, family

    @property
    def budgeted_sources(self) -> tuple[str, ...]:
        """Sources whose commits are charged to the round budget."""
        return self._budgeted

    @property
    def n_records(self) -> int:
        """Number of commit decisions recorded, rejected ones included."""
        return len(self._records)

    @property
    def n_episodes(self) -> int:
        """Number of stored episodes (records with rows)."""
        return len(self._stored)

    @property
    def n_steps(self) -> int:
        """Number of stored rows over all episodes."""
        return int(self._records[-1]["end"]) if self._records else 0

    def __len__(self) -> int:
        return self.n_episodes

    def __contains__(self, episode_id: object) -> bool:
        key = episode_id.key if isinstance(episode_id, EpisodeId) else episode_id
        return key in self._keys

    # ---------------------------------------------------------------- budgets
    def set_round_budget(self, round: int, budget: int, policy: BudgetPolicy | str = BudgetPolicy.TRUNCATE) -> None:
        """Set round ``round``'s retained expert-action budget; fixed once the round has a budgeted record."""
        self._require_writable()
        if isinstance(round, bool) or not isinstance(round, int) or round < 0:
            raise ValueError(f"round={round!r} must be an integer >= 0")
        fresh = BudgetLedger(budget, policy)  # validates budget and policy
        current = self._round_budgets.get(round)
        if current == (fresh.budget, fresh.policy):
            return
        ledger = self._ledgers.get(round)
        if current is not None and ledger is not None and ledger.spent > 0:
            raise ValueError(
                f"round {round} already has budget={current[0]} policy={current[1].value!r} and committed "
                f"decisions; cannot change it to budget={budget} policy={fresh.policy.value!r}"
            )
        current_attrs: dict[str, Any] = self._group.attrs.asdict()
        budgets: dict[str, Any] = dict(current_attrs["round_budgets"])
        budgets[str(round)] = {"budget": fresh.budget, "policy": fresh.policy.value}
        self._group.update_attributes({"round_budgets": budgets})
        self._round_budgets[round] = (fresh.budget, fresh.policy)
        self._ledgers[round] = fresh

    def round_budget(self, round: int) -> tuple[int, BudgetPolicy] | None:
        """Return ``(budget, policy)`` of a round, None when unset."""
        return self._round_budgets.get(round)

    def ledger(self, round: int) -> BudgetLedger:
        """Return a copy of round ``round``'s ledger (rebuilt from the records on open, kept up to date)."""
        if round not in self._ledgers:
            raise ValueError(f"round={round!r} has no budget; rounds with one: {sorted(self._ledgers)}")
        return self._ledgers[round].copy()

    def ledgers(self) -> dict[int, BudgetLedger]:
        """Return a copy of every round's ledger."""
        return {rnd: self.ledger(rnd) for rnd in sorted(self._ledgers)}

    # ---------------------------------------------------------------- writing
    def add_episode(self, episode: Episode) -> CommitResult:
        """Store a whole episode of an unbudgeted source.

        Budgeted sources (``budgeted_sources``, default ``correction``) must go through :meth:`commit`. An
        identical recommit is a no-op reporting ``duplicate``; a different episode under a recorded id raises
        :class:`EpisodeIdCollisionError` (see the class docstring).
        """
        self._check_episode(episode)
        if episode.source in self._budgeted:
            raise ValueError(f"source={episode.source!r} is budgeted in this store; use commit() so the budget decides")
        return self.commit(episode)

    def commit(self, episode: Episode) -> CommitResult:
        """Decide and store one episode: the single entry point of the store writer."""
        return self.commit_many([episode])[0]

    def commit_many(self, episodes: Iterable[Episode]) -> list[CommitResult]:
        """Decide and store episodes in order with one write per array (the results are in the same order).

        Each episode is decided as if committed alone and in sequence; all are durable when this returns. An
        identical recommit of a recorded id, or a repeat of an id earlier in the batch by an identical episode,
        is a ``duplicate`` (nothing recorded). Errors raise before anything of the batch is written: a
        ``ValueError`` for an invalid episode or a round without a budget, :class:`EpisodeIdCollisionError`
        for an id that names a different episode in the store or earlier in the batch.
        """
        self._require_writable()
        batch = list(episodes)
        for ep in batch:
            self._check_episode(ep)
        plans, results = self._plan(batch)
        if plans:
            self._append(plans)
        return results

    def _plan(self, batch: list[Episode]) -> tuple[list[tuple[Episode | None, dict[str, Any]]], list[CommitResult]]:
        """Decide a batch against scratch ledgers; return what to write and the results (writes nothing).

        Raises :class:`EpisodeIdCollisionError` when an id already names a different episode, in the store or
        earlier in the batch.
        """
        scratch: dict[int, BudgetLedger] = {}
        planned: dict[str, dict[str, Any]] = {}  # key -> record planned earlier in this batch
        plans: list[tuple[Episode | None, dict[str, Any]]] = []
        results: list[CommitResult] = []
        start, index, n_stored = self.n_steps, self.n_records, self.n_episodes
        for ep in batch:
            key = ep.episode_id.key
            budgeted = ep.source in self._budgeted
            data_hash = episode_data_hash(ep)
            held = self._records[self._keys[key]] if key in self._keys else planned.get(key)
            if held is not None:
                _check_same_episode(ep, data_hash, held, in_batch=key not in self._keys)
                results.append(
                    CommitResult(key, DecisionStatus.DUPLICATE, budgeted, ep.n_expert_actions, 0, 0, None, 0, None)
                )
                continue
            decision = self._decide(ep, scratch) if budgeted else None
            rows = _rows_to_store(ep, decision)
            n_rows = 0 if rows is None else rows.length
            rec = _record(ep, decision, index=index, start=start, n_steps=n_rows, data_hash=data_hash)
            planned[key] = rec
            plans.append((rows, rec))
            kept = ep.n_expert_actions if decision is None else decision.retain_steps
            results.append(
                CommitResult(
                    key,
                    DecisionStatus.COMMITTED if decision is None else decision.status,
                    budgeted,
                    ep.n_expert_actions,
                    kept,
                    0 if decision is None else decision.wasted,
                    None if decision is None else decision.waste_reason,
                    n_rows,
                    n_stored if n_rows else None,
                )
            )
            index, start, n_stored = index + 1, start + n_rows, n_stored + (1 if n_rows else 0)
        return plans, results

    def _decide(self, ep: Episode, scratch: dict[int, BudgetLedger]) -> BudgetDecision:
        """Decide one budgeted episode against a scratch copy of its round's ledger (applied there)."""
        rnd = ep.episode_id.round
        if rnd not in scratch:
            if rnd not in self._round_budgets:
                raise ValueError(
                    f"round={rnd} of {ep.episode_id.key!r} has no budget; call set_round_budget({rnd}, B) first"
                )
            scratch[rnd] = self.ledger(rnd)
        return scratch[rnd].decide(ep.episode_id.key, ep.n_expert_actions, ep.success)

    def _append(self, plans: list[tuple[Episode | None, dict[str, Any]]]) -> None:
        """Write rows, then record lines, then index entries; on a failure roll the disk back to the index."""
        n_records, n_steps = self.n_records, self.n_steps
        rows = [ep for ep, _ in plans if ep is not None]
        records = [rec for _, rec in plans]
        lines = b"".join(json.dumps(_on_disk(rec, n_records), allow_nan=False).encode() + b"\n" for rec in records)
        hook = self.after_write
        try:
            if rows:
                values = {key: np.concatenate([getattr(ep, key) for ep in rows]) for key in self._keys_data}
                sync(_write_rows([(self._data[k], values[k]) for k in self._keys_data], n_steps))
            if hook is not None:
                hook("data", n_records)
            _append_bytes(self._root / _RECORDS_FILE, lines)
            if hook is not None:
                hook("records", n_records)
            ends = np.asarray([rec["end"] for rec in records], dtype=np.int64)
            sync(_write_rows([(self._ends_arr, ends)], n_records))
            if hook is not None:
                hook("index", n_records)
        except BaseException:
            logger.exception("append to %s failed; rolling back to the last indexed episode", self._root)
            with contextlib.suppress(Exception):
                self._repair(self._scan())
            raise
        self._records_bytes += len(lines)
        for rec in records:
            self._keys[rec["key"]] = rec["index"]
            self._records.append(rec)
            if rec["n_steps"] > 0:
                self._stored.append(rec["index"])
            if rec["budgeted"]:
                self._ledgers[int(rec["round"])].apply(BudgetDecision.from_dict(rec["decision"]))

    # ---------------------------------------------------------------- reading
    def records(self) -> list[dict[str, Any]]:
        """Return every record (rejected decisions included) as plain dicts, in commit order."""
        return [copy.deepcopy(rec) for rec in self._records]

    def metadata(
        self, source: str | Sequence[str] | None = None, round: int | Sequence[int] | None = None
    ) -> list[dict[str, Any]]:
        """Return the records of stored episodes, optionally filtered by source(s) and round(s)."""
        return [copy.deepcopy(self._records[self._stored[i]]) for i in self.episode_indices(source, round)]

    def episode_indices(
        self, source: str | Sequence[str] | None = None, round: int | Sequence[int] | None = None
    ) -> list[int]:
        """Return indices of stored episodes matching the source(s) and round(s) (None: all)."""
        sources = _as_set("source", source, str)
        rounds = _as_set("round", round, int)
        if sources is not None and not sources <= set(SOURCES):
            raise ValueError(f"source={source!r} must be drawn from {list(SOURCES)}")
        out = []
        for i, r in enumerate(self._stored):
            rec = self._records[r]
            if (sources is None or rec["source"] in sources) and (rounds is None or rec["round"] in rounds):
                out.append(i)
        return out

    def episode(self, i: int) -> Episode:
        """Return stored episode ``i`` (0 <= i < n_episodes) as it was stored."""
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not -self.n_episodes <= i < self.n_episodes:
            raise IndexError(f"episode index {i!r} out of range for {self.n_episodes} stored episodes")
        rec = self._records[self._stored[int(i)]]
        sl = slice(rec["start"], rec["end"])
        arrays = {key: self._read(key, sl) for key in self._keys_data}
        return _episode_from(rec, arrays)

    def episodes(
        self, source: str | Sequence[str] | None = None, round: int | Sequence[int] | None = None
    ) -> Iterator[Episode]:
        """Iterate over stored episodes matching the source(s) and round(s) (one bulk read when several)."""
        chosen = self.episode_indices(source, round)
        if len(chosen) <= 1:
            yield from (self.episode(i) for i in chosen)
            return
        data = self.load_data()
        for i in chosen:
            rec = self._records[self._stored[i]]
            sl = slice(rec["start"], rec["end"])
            yield _episode_from(rec, {key: data[key][sl].copy() for key in self._keys_data})

    def episode_bounds(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Return ``(starts, ends)`` rows of each stored episode, shape (n_episodes,) each."""
        starts = np.asarray([self._records[r]["start"] for r in self._stored], dtype=np.int64)
        ends = np.asarray([self._records[r]["end"] for r in self._stored], dtype=np.int64)
        return starts, ends

    def load_data(self, keys: Sequence[str] | None = None) -> dict[str, NDArray[Any]]:
        """Read the stored rows of the given data arrays (None: all) into memory, shape (n_steps, ...) each."""
        keys = self._keys_data if keys is None else keys
        unknown = [k for k in keys if k not in self._keys_data]
        if unknown:
            held = "" if self._image_size is not None else " (a state store: no camera arrays)"
            raise ValueError(f"keys={list(keys)!r}: {unknown} not in {list(self._keys_data)}{held}")
        return {key: self._read(key, slice(0, self.n_steps)) for key in keys}

    def read_rows(self, key: str, rows: NDArray[np.integer[Any]]) -> NDArray[Any]:
        """Rows ``rows`` (stored-row indices) of one data array, read without loading the whole array.

        A sampler's batch of camera frames reads this way.
        """
        if key not in self._keys_data:
            raise ValueError(f"key={key!r} not in {list(self._keys_data)}")
        idx = np.asarray(rows, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_steps):
            raise IndexError(f"rows outside [0, {self.n_steps}) of data/{key}")
        try:
            return np.asarray(self._data[key].get_orthogonal_selection((idx,)))
        except Exception as err:
            raise StoreCorruptError(
                f"store {self._root}: data/{key} rows cannot be read ({type(err).__name__}: {err}); restore the "
                "store from a copy"
            ) from None

    def _read(self, key: str, rows: slice) -> NDArray[Any]:
        """Rows of ``data/<key>``; a chunk that does not decode raises :class:`StoreCorruptError` naming it."""
        try:
            return np.asarray(self._data[key][rows])
        except Exception as err:  # zarr's codecs raise their own types (e.g. a zstd error) for a damaged chunk
            raise StoreCorruptError(
                f"store {self._root}: data/{key} rows {rows.start}..{rows.stop} cannot be read "
                f"({type(err).__name__}: {err}); restore the store from a copy"
            ) from None

    # ---------------------------------------------------------------- checks
    def _require_writable(self) -> None:
        if self._closed:
            raise ValueError(f"the store handle for {self._root} is closed")
        if self._mode != "a":
            raise StoreReadOnlyError(
                f"store {self._root} is open read-only (mode='r'); "
                "reopen it with EpisodeStore.open(path, mode='a') to write"
            )

    def _check_episode(self, episode: Episode) -> None:
        """Re-validate an episode (its arrays may have been mutated) and check it fits the store's widths."""
        if not isinstance(episode, Episode):
            raise ValueError(f"expected an Episode, got {type(episode).__name__}")
        episode.validate()
        if episode.dims != self._dims:
            raise ValueError(f"episode {episode.episode_id.key!r} has dims {episode.dims}; the store has {self._dims}")
        if episode.image_size != self._image_size:
            what = "a state store (no image_size)" if self._image_size is None else f"image_size={self._image_size}"
            raise ValueError(
                f"episode {episode.episode_id.key!r} has image_size={episode.image_size}; the store is {what}: "
                "a camera episode needs a camera store of its frame size, and the other way round"
            )


# -------------------------------------------------------------------- helpers (layout-private)
def _array(group: zarr.Group, name: str) -> zarr.Array[Any]:
    """Return the array ``name`` of ``group``, raising ``ValueError`` when it is missing."""
    try:
        node = group[name]
    except KeyError:
        raise ValueError(f"store {group.store} is missing the array {name!r}") from None
    if not isinstance(node, zarr.Array):
        raise ValueError(f"store node {name!r} is a {type(node).__name__}, expected an array")
    return node


def _check_schema(root: Path, attrs: dict[str, Any]) -> None:
    """Raise ``ValueError`` unless the root attributes name this format and schema version."""
    if attrs.get("format") != FORMAT_NAME:
        raise ValueError(f"path={str(root)!r} has format={attrs.get('format')!r}; expected {FORMAT_NAME!r}")
    if attrs.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(
            f"store {root} has schema_version={attrs.get('schema_version')!r}; this code reads "
            f"schema_version={SCHEMA_VERSION}"
        )
    missing = [
        k
        for k in ("obs_dim", "act_dim", "state_dim", "time_chunk", "budgeted_sources", "round_budgets")
        if k not in attrs
    ]
    if missing:
        raise ValueError(f"store {root} root attributes lack {missing}")


def _take_lock(root: Path) -> int:
    """Take the single-writer lock (released by the OS if the process dies)."""
    fd = os.open(root / _LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise StoreLockedError(f"store {root} is open for appending by another handle or process") from None
    return fd


async def _write_rows(targets: list[tuple[Any, NDArray[Any]]], start: int) -> None:
    """Grow each array to ``start + len(values)`` rows and write ``values`` at ``start``, concurrently."""

    async def one(arr: zarr.Array[Any], values: NDArray[Any]) -> None:
        aa = arr.async_array
        stop = start + values.shape[0]
        await aa.resize((stop, *aa.shape[1:]))
        await aa.setitem(slice(start, stop), values)  # resize updated the shared metadata in place

    await asyncio.gather(*(one(arr, values) for arr, values in targets))


def _record_crc(rec: dict[str, Any]) -> str:
    """CRC-32 (8 hex digits) of a record's canonical JSON without its ``crc`` field."""
    body = {k: v for k, v in rec.items() if k != "crc"}
    return f"{zlib.crc32(json.dumps(body, sort_keys=True, separators=(',', ':')).encode()):08x}"


def _on_disk(rec: dict[str, Any], batch: int) -> dict[str, Any]:
    """A record as its line stores it: plus ``batch`` (the first index of its commit) and its ``crc``."""
    line = {**rec, "batch": batch}
    return {**line, "crc": _record_crc(line)}


def _entry_problem(raw: bytes, offset: int, i: int, end: int, prev: int, max_end: int) -> tuple[dict[str, Any], str]:
    """Index entry ``i``'s record (its line at byte ``offset``) and why it is invalid ("" when it is valid)."""
    newline = raw.find(b"\n", offset)
    if newline < 0:
        return {}, "its record line is missing or incomplete"
    try:
        rec = json.loads(raw[offset:newline])
    except ValueError as err:
        return {}, f"its record line is not JSON ({err})"
    if not isinstance(rec, dict):
        return {}, "its record line is not a JSON object"
    if "crc" not in rec:
        return rec, "its record has no checksum (crc)"
    if rec["crc"] != _record_crc(rec):
        return rec, f"its record's checksum {rec['crc']!r} does not match its content ({_record_crc(rec)!r})"
    if rec.get("index") != i or rec.get("end") != end:
        named = f"index {rec.get('index')!r} and end {rec.get('end')!r}"
        return rec, f"its record names {named}, the index says {i} and {end}"
    if not prev <= end <= max_end:
        return rec, f"its end {end} is outside [{prev}, {max_end}] (the previous end and the stored rows)"
    if rec.get("start") != prev or rec.get("n_steps") != end - prev:
        return rec, f"its record's start {rec.get('start')!r} / n_steps {rec.get('n_steps')!r} do not follow {prev}"
    return rec, ""


def _unindexed_problem(raw: bytes, i: int) -> str:
    """Why the record bytes ``raw`` from entry ``i`` on are not one unindexed final commit ("" when they are).

    Index entries that are all the fill value past a valid prefix are a torn tail only when their record lines
    are the last commit's (every complete line names ``batch`` = ``i``; a final line may be half-written): a
    missing index chunk under older, committed records is damage.
    """
    lines = raw.split(b"\n")[:-1]  # complete lines only; what follows the last newline is a torn write
    for j, line in enumerate(lines):
        try:
            rec = json.loads(line)
        except ValueError:
            return f"record line {i + j + 1} is not JSON, and complete lines follow its index entry"
        batch = rec.get("batch") if isinstance(rec, dict) else None
        if batch != i:
            commit = "names no commit" if batch is None else f"was committed before them (commit starting at {batch})"
            return f"the index entries from {i} on are missing (fill value -1) but record line {i + j + 1} {commit}"
    return ""


def _append_bytes(path: Path, data: bytes) -> None:
    """Append ``data`` to ``path`` with one ``write`` on an O_APPEND descriptor."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
    finally:
        os.close(fd)


def _rows_to_store(ep: Episode, decision: BudgetDecision | None) -> Episode | None:
    """Return the rows to store: the whole episode, its prefix plus retained expert steps, or None."""
    if decision is None:
        return ep
    if decision.retain_steps == 0:
        return None
    if decision.retain_steps == ep.n_expert_actions:
        return ep
    if ep.takeover_step is None:  # unreachable: a budgeted decision needs n_expert_actions >= 1
        raise ValueError(f"episode {ep.episode_id.key!r} has no expert step to truncate to")
    return ep.truncated(ep.takeover_step + decision.retain_steps)


def _record(
    ep: Episode, decision: BudgetDecision | None, *, index: int, start: int, n_steps: int, data_hash: str
) -> dict[str, Any]:
    """Build the JSON record of one decision (fields in the :class:`EpisodeStore` docstring)."""
    meta = ep.metadata()
    if meta["threshold"] is not None:
        meta["threshold"] = float(meta["threshold"])
        if not math.isfinite(meta["threshold"]):
            raise ValueError(f"threshold={meta['threshold']} must be finite")
    return {
        "index": index,
        **meta,
        "length": ep.length,
        "n_expert_actions": ep.n_expert_actions,
        "data_hash": data_hash,
        "budgeted": decision is not None,
        "status": DecisionStatus.COMMITTED.value if decision is None else decision.status.value,
        "truncated": decision is not None and decision.status is DecisionStatus.TRUNCATED,
        "decision": None if decision is None else decision.to_dict(),
        "start": start,
        "end": start + n_steps,
        "n_steps": n_steps,
    }


def episode_data_hash(episode: Episode) -> str:
    """Return the content hash a record stores as ``data_hash``: 16 hex digits of a sha256.

    The sha256 is fed, in order: for each of ``obs``, ``action`` and ``expert`` (then ``image`` and
    ``image_mask`` in a camera episode), the key, the shape (``str`` of the tuple) and the C-order little-endian
    bytes of the array; then the JSON (sorted keys, no spaces) of
    ``{"length", "seed", "source", "takeover_step"}``. Other metadata (``success``, ``threshold``, ...) is not
    hashed. Hash the episode as committed, before any truncation.
    """
    h = hashlib.sha256()
    keys = _HASH_ARRAYS if episode.image is None else (*_HASH_ARRAYS, *IMAGE_KEYS)  # state hashes unchanged
    for key in keys:
        arr = np.ascontiguousarray(getattr(episode, key))
        arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        h.update(key.encode())
        h.update(str(tuple(arr.shape)).encode())
        h.update(arr.tobytes())
    meta = {
        "length": episode.length,
        "seed": int(episode.seed),
        "source": episode.source,
        "takeover_step": None if episode.takeover_step is None else int(episode.takeover_step),
    }
    h.update(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()[:_HASH_DIGITS]


def _identity(seed: Any, source: Any, length: Any, data_hash: Any) -> str:
    """``"seed=3 source='correction' length=12 data_hash='0123456789abcdef'"`` for collision messages."""
    return f"seed={seed!r} source={source!r} length={length!r} data_hash={data_hash!r}"


def _check_same_episode(ep: Episode, data_hash: str, held: dict[str, Any], *, in_batch: bool) -> None:
    """Raise :class:`EpisodeIdCollisionError` unless ``ep`` is the episode of record ``held`` (same id).

    Same: equal ``seed``, ``source``, ``length`` and ``data_hash``.
    """
    new = {"seed": int(ep.seed), "source": ep.source, "length": ep.length, "data_hash": data_hash}
    old = {name: held[name] for name in new}
    differ = [name for name in new if old[name] != new[name]]
    if not differ:
        return
    key = ep.episode_id.key
    where = (
        "is used twice in this batch by different episodes"
        if in_batch
        else f"already names a different episode in the store (record {held['index']})"
    )
    first = "first" if in_batch else "stored"
    second = "second" if in_batch else "new"
    raise EpisodeIdCollisionError(
        f"episode id {key!r} {where}: {first} {_identity(**old)}; {second} {_identity(**new)}; they differ "
        f"in {differ}. An id must name one episode (only an identical recommit is a no-op duplicate); nothing of "
        "this batch was written"
    )


def _episode_from(rec: dict[str, Any], arrays: dict[str, Any]) -> Episode:
    """Rebuild a stored episode from its record and rows."""
    eid = EpisodeId(rec["campaign_id"], rec["round"], rec["actor_id"], rec["incarnation"], rec["episode_seq"])
    fields = {name: rec[name] for name in _EPISODE_FIELDS}
    # the record names every segment as executed; a suffix the budget truncated keeps those that began in its rows
    experts = expert_segments(rec.get("experts"), len(arrays["obs"]))
    return Episode(episode_id=eid, **fields, experts=experts, **arrays)


def _as_set(name: str, value: Any, kind: type) -> set[Any] | None:
    """Normalise a filter argument (None, one value, or a sequence) to a set."""
    if value is None:
        return None
    values = [value] if isinstance(value, kind) else list(value)
    bad = [v for v in values if not isinstance(v, kind) or isinstance(v, bool)]
    if bad:
        raise ValueError(f"{name}={value!r} must be a {kind.__name__} or a sequence of them; bad: {bad}")
    return set(values)
