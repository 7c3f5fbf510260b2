"""The episode schema: one robot episode as time-first numpy arrays plus the metadata the store indexes.

An episode is what a collector hands to the store writer. Arrays are time-first, one row per executed action::

    obs        (T, obs_dim)   float32  observation the action was chosen at
    action     (T, act_dim)   float32  the executed action (the expert's where ``expert`` is True)
    expert     (T,)           bool     True where the oracle expert acted
    gate_score (T,)           float32  gate score at that step, NaN where the gate did not score
    phase      (T,)           int8     the oracle's phase id at that step, -1 when unknown
    env_state  (T, state_dim) float32  flattened simulator state, for replay and TASR alignment

and, in a camera episode (``obs_mode: rgb``), optionally::

    image      (T, H, W, 3)   uint8    the fixed camera's frame before the action; zeros where none was rendered
    image_mask (T,)           bool     True where ``image`` holds a rendered frame

Rendering costs tens of milliseconds a frame on a CPU, so a collector renders only where a frame is used (the
policy's query steps, and the same stride in expert suffixes and demos); the mask says which rows those are.
Both are None in a state episode.

With an expert pool (``experts:`` in the campaign config) ``experts`` says who drove each part of the suffix:
segments ``(first step, kind, who)``, e.g. ``((40, "human", "ana"), (71, "oracle", "oracle"))`` when a person's
page closed at step 71 and the scripted oracle finished; empty without a pool (the campaign's own oracle).

Expert control is a suffix: once the expert takes over it finishes the episode (docs/design.md §3), so for every
source ``expert[t] == (t >= takeover_step)`` and ``takeover_step`` is the index of the first expert action
(None when the expert never acted). Per source:

==============  =============================================================================
``id_demo``     in-distribution oracle demonstration: every step is expert (``takeover_step == 0``)
``offline_bc``  full OOD oracle demonstration (the Offline BC baseline): every step is expert
``correction``  policy prefix then expert suffix: ``takeover_step`` is set
``rollout``     autonomous policy rollout (calibration, evaluation): no expert step
==============  =============================================================================

Numpy only; no ray, torch, zarr or mani_skill.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

SOURCES: Final = ("id_demo", "correction", "rollout", "offline_bc")
#: Who can drive an expert suffix (:attr:`Episode.experts`).
EXPERT_KINDS: Final = ("oracle", "human")
CONDITIONS: Final = ("id", "ood")

# The time-first arrays of an episode: key -> (dtype, trailing shape name or None for 1-D).
DATA_KEYS: Final = ("obs", "action", "expert", "gate_score", "phase", "env_state")
#: The optional camera arrays (both or neither): frames (T, H, W, 3) uint8 and which rows hold one (T,) bool.
IMAGE_KEYS: Final = ("image", "image_mask")
DATA_DTYPES: Final[dict[str, np.dtype[Any]]] = {
    "obs": np.dtype(np.float32),
    "action": np.dtype(np.float32),
    "expert": np.dtype(np.bool_),
    "gate_score": np.dtype(np.float32),
    "phase": np.dtype(np.int8),
    "env_state": np.dtype(np.float32),
}
# Width name of the 2-D arrays; the 1-D arrays have none.
DATA_WIDTHS: Final[dict[str, str | None]] = {
    "obs": "obs_dim",
    "action": "act_dim",
    "expert": None,
    "gate_score": None,
    "phase": None,
    "env_state": "state_dim",
}

_CAMPAIGN_RE: Final = re.compile(r"[A-Za-z0-9_.\-]+")
_KEY_RE: Final = re.compile(
    r"(?P<campaign_id>[A-Za-z0-9_.\-]+)/r(?P<round>\d+)/a(?P<actor_id>\d+)/i(?P<incarnation>\d+)/e(?P<episode_seq>\d+)"
)


def _non_negative_int(name: str, value: object) -> int:
    """Return ``value`` if it is an int (not bool) >= 0, else raise ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name}={value!r} must be an integer >= 0")
    return int(value)


@dataclass(frozen=True, order=True)
class EpisodeId:
    """Globally unique, restart-safe id of one episode (docs/design.md §4).

    A restarted collector gets a new ``incarnation``, so ids never repeat across restarts; the store writer
    commits each id at most once. ``key`` is the stable string form, e.g. ``"camp/r0/a1/i0/e12"``.
    """

    campaign_id: str
    round: int
    actor_id: int
    incarnation: int
    episode_seq: int

    def __post_init__(self) -> None:
        if not isinstance(self.campaign_id, str) or not _CAMPAIGN_RE.fullmatch(self.campaign_id):
            raise ValueError(
                f"campaign_id={self.campaign_id!r} must be a non-empty string of letters, digits, '_', '.', '-'"
            )
        for name in ("round", "actor_id", "incarnation", "episode_seq"):
            _non_negative_int(name, getattr(self, name))

    @property
    def key(self) -> str:
        """The stable string key ``"<campaign>/r<round>/a<actor>/i<incarnation>/e<seq>"``."""
        return f"{self.campaign_id}/r{self.round}/a{self.actor_id}/i{self.incarnation}/e{self.episode_seq}"

    @classmethod
    def parse(cls, key: str) -> EpisodeId:
        """Parse a key produced by :attr:`key` back into an ``EpisodeId``."""
        match = _KEY_RE.fullmatch(key) if isinstance(key, str) else None
        if match is None:
            raise ValueError(f"episode key {key!r} must look like 'campaign/r0/a1/i0/e12'")
        g = match.groupdict()
        return cls(
            g["campaign_id"],
            int(g["round"]),
            int(g["actor_id"]),
            int(g["incarnation"]),
            int(g["episode_seq"]),
        )

    def __str__(self) -> str:
        return self.key


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode: time-first arrays (see the module docstring) and its metadata.

    The constructor validates and never converts: arrays must already have the canonical dtypes. Use
    :meth:`from_arrays` to convert array-likes. ``success`` is the outcome of the *whole* episode as executed;
    a truncated copy (:meth:`truncated`) keeps it. ``threshold`` is the gate threshold γ the collector read at
    episode start, ``threshold_version`` its version, ``policy_version`` the policy weights' version.
    """

    episode_id: EpisodeId
    source: str
    task: str
    condition: str
    seed: int
    obs: NDArray[np.float32]
    action: NDArray[np.float32]
    expert: NDArray[np.bool_]
    gate_score: NDArray[np.float32]
    phase: NDArray[np.int8]
    env_state: NDArray[np.float32]
    takeover_step: int | None
    policy_version: int
    success: bool
    threshold: float | None = None
    threshold_version: int | None = None
    instruction: str = ""
    image: NDArray[np.uint8] | None = None
    image_mask: NDArray[np.bool_] | None = None
    #: Who drove the expert suffix: segments ``(first step, kind, who)`` in step order, the first at
    #: ``takeover_step``; ``kind`` is ``oracle`` or ``human``, ``who`` the pool expert's id or the person's name.
    #: Empty: the campaign's own scripted oracle (no expert pool), and every episode without expert steps.
    experts: tuple[tuple[int, str, str], ...] = ()

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def from_arrays(cls, **kwargs: Any) -> Episode:
        """Build an episode converting each data array (any array-like) to its canonical dtype first."""
        for key in DATA_KEYS:
            if key in kwargs:
                kwargs[key] = _convert(key, kwargs[key])
        if kwargs.get("image") is not None:
            kwargs["image"] = np.asarray(kwargs["image"], dtype=np.uint8)
        if kwargs.get("image_mask") is not None:
            kwargs["image_mask"] = np.asarray(kwargs["image_mask"], dtype=np.bool_)
        if "experts" in kwargs:
            kwargs["experts"] = expert_segments(kwargs["experts"])
        return cls(**kwargs)

    # ---------------------------------------------------------------- validation
    def validate(self) -> None:
        """Check every array and metadata field; raise ``ValueError`` naming the offending value."""
        if not isinstance(self.episode_id, EpisodeId):
            raise ValueError(f"episode_id={self.episode_id!r} must be an EpisodeId")
        self._validate_arrays()
        self._validate_metadata()
        self._validate_expert()

    def _validate_arrays(self) -> None:
        lengths = {}
        for key in DATA_KEYS:
            arr = getattr(self, key)
            if not isinstance(arr, np.ndarray):
                raise ValueError(f"{key} must be a numpy array, got {type(arr).__name__}")
            want_ndim = 1 if DATA_WIDTHS[key] is None else 2
            if arr.ndim != want_ndim:
                raise ValueError(f"{key} must have {want_ndim} dimension(s) (time first), got shape {arr.shape}")
            if arr.dtype != DATA_DTYPES[key]:
                raise ValueError(f"{key} must have dtype {DATA_DTYPES[key]}, got {arr.dtype}")
            if want_ndim == 2 and arr.shape[1] < 1:
                raise ValueError(f"{key} must have a width >= 1, got shape {arr.shape}")
            lengths[key] = arr.shape[0]
        if len(set(lengths.values())) != 1:
            raise ValueError(f"all arrays must have the same length T, got {lengths}")
        if lengths["obs"] < 1:
            raise ValueError(f"an episode must have T >= 1 steps, got T={lengths['obs']}")
        for key in ("obs", "action", "env_state"):
            _check_finite(key, getattr(self, key))
        scores = self.gate_score
        if np.any(np.isinf(scores)):
            where = _first(np.isinf(scores))
            raise ValueError(f"gate_score must be finite or NaN (not scored), found inf at index {where}")
        if np.any(self.phase < -1):
            raise ValueError(f"phase must be >= -1 (-1 unknown), found {self.phase.min()}")
        self._validate_images(lengths["obs"])

    def _validate_images(self, n: int) -> None:
        image, mask = self.image, self.image_mask
        if image is None and mask is None:
            return
        if image is None or mask is None:
            raise ValueError("image and image_mask come together: give both (a camera episode) or neither")
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise ValueError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image).__name__)}")
        if image.ndim != 4 or image.shape[0] != n or image.shape[3] != 3 or min(image.shape[1:3]) < 1:
            raise ValueError(f"image must have shape (T={n}, H, W, 3) with H, W >= 1, got {image.shape}")
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (n,):
            got = getattr(mask, "shape", type(mask).__name__), getattr(mask, "dtype", None)
            raise ValueError(f"image_mask must be a bool array of shape (T={n},), got shape/dtype {got}")

    def _validate_metadata(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source={self.source!r} must be one of {list(SOURCES)}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition={self.condition!r} must be one of {list(CONDITIONS)}")
        if not isinstance(self.task, str) or not self.task:
            raise ValueError(f"task={self.task!r} must be a non-empty string")
        if not isinstance(self.instruction, str):
            raise ValueError(f"instruction={self.instruction!r} must be a string")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"seed={self.seed!r} must be an integer")
        if not isinstance(self.success, bool | np.bool_):
            raise ValueError(f"success={self.success!r} must be a bool")
        _non_negative_int("policy_version", self.policy_version)
        if self.threshold_version is not None:
            _non_negative_int("threshold_version", self.threshold_version)
        if self.threshold is not None and (
            isinstance(self.threshold, bool)
            or not isinstance(self.threshold, float | int | np.floating)
            or not math.isfinite(self.threshold)
            or self.threshold <= 0
        ):
            raise ValueError(f"threshold={self.threshold!r} must be None or finite and > 0")

    def _validate_expert(self) -> None:
        n = self.length
        ts = self.takeover_step
        if ts is not None:
            _non_negative_int("takeover_step", ts)
            if ts >= n:
                raise ValueError(f"takeover_step={ts} must be < T={n}")
        first = _first(self.expert)
        if first != ts:
            raise ValueError(f"takeover_step={ts} must be the index of the first expert action, which is {first}")
        if ts is not None and not bool(np.all(self.expert[ts:])):
            back = ts + int(np.flatnonzero(~self.expert[ts:])[0])
            raise ValueError(f"expert control must be a suffix: expert[{back}] is False after takeover_step={ts}")
        if self.source == "correction" and ts is None:
            raise ValueError("a 'correction' episode must have an expert suffix, got takeover_step=None")
        if self.source in ("id_demo", "offline_bc") and ts != 0:
            raise ValueError(f"an {self.source!r} episode must be all expert (takeover_step=0), got {ts}")
        if self.source == "rollout" and ts is not None:
            raise ValueError(f"a 'rollout' episode must have no expert action, got takeover_step={ts}")
        self._validate_segments()

    def _validate_segments(self) -> None:
        segs = self.experts
        if not isinstance(segs, tuple) or any(not isinstance(g, tuple) or len(g) != 3 for g in segs):
            raise ValueError(f"experts={segs!r} must be a tuple of (first step, kind, who) tuples")
        if not segs:
            return
        if self.takeover_step is None:
            raise ValueError(f"experts={segs!r} names expert segments, but the episode has no expert step")
        starts = [g[0] for g in segs]
        if starts[0] != self.takeover_step or any(b <= a for a, b in zip(starts, starts[1:], strict=False)):
            raise ValueError(
                f"experts starts {starts} must begin at takeover_step={self.takeover_step} and increase strictly"
            )
        if starts[-1] >= self.length:
            raise ValueError(f"experts segment start {starts[-1]} must be < T={self.length}")
        for _, kind, who in segs:
            if kind not in EXPERT_KINDS or not isinstance(who, str) or not who:
                raise ValueError(f"experts segment ({kind!r}, {who!r}): kind must be one of {list(EXPERT_KINDS)}, "
                                 "who a non-empty string")  # fmt: skip

    # ---------------------------------------------------------------- views
    @property
    def length(self) -> int:
        """Number of steps T."""
        return int(self.obs.shape[0])

    def __len__(self) -> int:
        return self.length

    @property
    def n_expert_actions(self) -> int:
        """Number of expert actions in the episode (the expert-action budget it spends)."""
        return int(np.count_nonzero(self.expert))

    @property
    def dims(self) -> dict[str, int]:
        """Widths of the 2-D arrays: ``{"obs_dim", "act_dim", "state_dim"}``."""
        return {
            "obs_dim": int(self.obs.shape[1]),
            "act_dim": int(self.action.shape[1]),
            "state_dim": int(self.env_state.shape[1]),
        }

    @property
    def human_mask(self) -> NDArray[np.bool_]:
        """(T,) bool: True on the expert steps a person drove (segments of kind ``human``)."""
        mask = np.zeros(self.length, dtype=np.bool_)
        bounds = [g[0] for g in self.experts[1:]] + [self.length]
        for (start, kind, _), stop in zip(self.experts, bounds, strict=True):
            mask[start:stop] = kind == "human"
        return mask

    @property
    def image_size(self) -> tuple[int, int] | None:
        """``(H, W)`` of the camera frames, None in a state episode."""
        return None if self.image is None else (int(self.image.shape[1]), int(self.image.shape[2]))

    def arrays(self) -> dict[str, NDArray[Any]]:
        """Return the time-first data arrays by key (no copies), the camera arrays included when present."""
        out = {key: getattr(self, key) for key in DATA_KEYS}
        if self.image is not None and self.image_mask is not None:
            out |= {"image": self.image, "image_mask": self.image_mask}
        return out

    def metadata(self) -> dict[str, Any]:
        """Return the metadata fields as a JSON-ready dict (episode id flattened, ``key`` added)."""
        out: dict[str, Any] = {"key": self.episode_id.key, **dataclasses.asdict(self.episode_id)}
        for f in dataclasses.fields(self):
            if f.name != "episode_id" and f.name not in DATA_KEYS and f.name not in IMAGE_KEYS:
                out[f.name] = _plain(getattr(self, f.name))
        if self.experts:  # JSON-ready lists; absent when empty, so stores without an expert pool read as before
            out["experts"] = [list(g) for g in self.experts]
        else:
            del out["experts"]
        return out

    def truncated(self, n_steps: int) -> Episode:
        """Return a copy holding only the first ``n_steps`` steps (1 <= n_steps <= T).

        The store truncates a correction to ``takeover_step + k`` steps to keep the policy prefix and the
        first ``k`` expert actions of a suffix that crosses the budget. Metadata, ``success`` included, is
        unchanged: it describes the episode as executed.
        """
        bad_type = isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer)
        if bad_type or not 1 <= n_steps <= self.length:
            raise ValueError(f"n_steps={n_steps!r} must be an integer in [1, T={self.length}]")
        n = int(n_steps)
        ts = self.takeover_step if self.takeover_step is not None and self.takeover_step < n else None
        return dataclasses.replace(
            self,
            obs=self.obs[:n].copy(),
            action=self.action[:n].copy(),
            expert=self.expert[:n].copy(),
            gate_score=self.gate_score[:n].copy(),
            phase=self.phase[:n].copy(),
            env_state=self.env_state[:n].copy(),
            takeover_step=ts,
            experts=expert_segments(self.experts, n),
            image=None if self.image is None else self.image[:n].copy(),
            image_mask=None if self.image_mask is None else self.image_mask[:n].copy(),
        )

    def equals(self, other: Episode) -> bool:
        """Return True when metadata and every array (NaN equal to NaN) are identical."""
        if self.metadata() != other.metadata() or (self.image is None) != (other.image is None):
            return False
        mine, theirs = self.arrays(), other.arrays()
        return all(np.array_equal(mine[k], theirs[k], equal_nan=k == "gate_score") for k in mine)


def expert_segments(value: Any, length: int | None = None) -> tuple[tuple[int, str, str], ...]:
    """``value`` (a sequence of ``(first step, kind, who)``, e.g. from JSON lists) as :attr:`Episode.experts`.

    ``length``: keep only the segments that begin within the first ``length`` steps (a truncated suffix).
    """
    try:
        segs = tuple((int(step), str(kind), str(who)) for step, kind, who in (value or ()))
    except (TypeError, ValueError):
        raise ValueError(f"experts={value!r} must be a sequence of (first step, kind, who)") from None
    return segs if length is None else tuple(g for g in segs if g[0] < length)


def _convert(key: str, value: Any) -> NDArray[Any]:
    """Convert ``value`` to the canonical dtype of data array ``key`` (a copy only when needed)."""
    return np.asarray(value, dtype=DATA_DTYPES[key])


def _first(mask: NDArray[np.bool_]) -> int | None:
    """Index of the first True of a 1-D mask, None when all False."""
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _check_finite(name: str, arr: NDArray[Any]) -> None:
    """Raise ``ValueError`` naming the first non-finite entry of ``arr``."""
    bad = ~np.isfinite(arr)
    if np.any(bad):
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} must be finite, found {arr[where]} at index {list(where)}")


def _plain(value: Any) -> Any:
    """Convert numpy scalars to plain Python for JSON."""
    if isinstance(value, np.generic):
        return value.item()
    return value
