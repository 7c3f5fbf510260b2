"""``RolloutSet``: the detection rollouts of one (task, checkpoint), per policy query, on Zarr 3.

Every failure monitor is scored on the same rollouts (docs/design.md §6), so they are recorded once and kept. A set is
written whole: into ``<path>.partial``, which is renamed to ``<path>`` when every rollout is in. A set that exists is
complete; a killed writer leaves only the ``.partial`` directory, which the next write replaces. The tree::

    <path>/
      zarr.json                 root attributes: format, schema_version, task, family, checkpoint, policy_version,
                                execute, samples, phase_names
      meta/rollouts.jsonl       one line per rollout: key, seed, condition, success, success_step, length,
                                shift_step (a stage-triggered shift's step, -1: none), stage_step (the
                                step its trigger stage was first reached, either condition; -1: none) and its
                                query rows [q_start, q_end)
      queries/query_steps (Q,) int64      } every rollout's queries concatenated in line order
              obs         (Q, obs_dim)    }
              bridge      (Q, d)          }
              chunk       (Q, H, A)       } the executed deterministic chunk
              samples     (Q, M, H, A)    } M extra stochastic chunks (M may be 0)
              loss        (Q,)            } the policy's flow-matching loss on its own chunk
              tokens      (Q, T, w)       } the trunk's output tokens
              phase       (Q,) int16      } index into phase_names: the shadow oracle's phase

Values are stored as recorded (float32, the loss float64); nothing is written that is not finite.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.storage import LocalStore

FORMAT_NAME = "tdagger-rollout-set"
SCHEMA_VERSION = 1
ROLLOUTS_FILE = "meta/rollouts.jsonl"
ARRAYS = ("query_steps", "obs", "bridge", "chunk", "samples", "loss", "tokens", "phase")
DTYPES = {"query_steps": np.int64, "loss": np.float64, "phase": np.int16}


@dataclass(frozen=True)
class StoredRollout:
    """One rollout of a set: its record and its per-query arrays (``phase`` as names)."""

    key: str
    seed: int
    condition: str
    success: bool
    success_step: int
    length: int
    arrays: dict[str, np.ndarray]
    phase: tuple[str, ...]
    shift_step: int = -1
    stage_step: int = -1

    @property
    def n_queries(self) -> int:
        """Number of policy queries Q."""
        return int(self.arrays["query_steps"].shape[0])


class RolloutSet:
    """A complete set of detection rollouts opened for reading (see the module docstring)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        root = Path(path)
        if not (root / "zarr.json").is_file():
            partial = root.with_name(root.name + ".partial")
            hint = f" ({partial} is an unfinished write: rerun the command)" if partial.exists() else ""
            raise ValueError(f"path={str(root)!r} is not a rollout set (no zarr.json){hint}")
        group = zarr.open_group(store=LocalStore(root, read_only=True), mode="r")
        attrs = dict(group.attrs)
        if attrs.get("format") != FORMAT_NAME or attrs.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{root} has format={attrs.get('format')!r} schema_version={attrs.get('schema_version')!r}; this "
                f"code reads format={FORMAT_NAME!r} schema_version={SCHEMA_VERSION}"
            )
        self.path = root
        self.attrs = attrs
        self._group = group
        self.records = _read_records(root / ROLLOUTS_FILE)

    @property
    def task(self) -> str:
        """The task the rollouts ran on."""
        return str(self.attrs["task"])

    @property
    def execute(self) -> int:
        """Δ: actions executed per query."""
        return int(self.attrs["execute"])

    def __len__(self) -> int:
        return len(self.records)

    def rollouts(self, condition: str | None = None) -> list[StoredRollout]:
        """Every rollout (of ``condition`` when given), in line order, with its query arrays."""
        data = {name: np.asarray(self._group[f"queries/{name}"][...]) for name in ARRAYS}
        names = list(self.attrs["phase_names"])
        out = []
        for r in self.records:
            if condition is not None and r["condition"] != condition:
                continue
            lo, hi = int(r["q_start"]), int(r["q_end"])
            arrays = {name: data[name][lo:hi] for name in ARRAYS if name != "phase"}
            out.append(
                StoredRollout(
                    key=r["key"],
                    seed=int(r["seed"]),
                    condition=r["condition"],
                    success=bool(r["success"]),
                    success_step=int(r["success_step"]),
                    length=int(r["length"]),
                    arrays=arrays,
                    phase=tuple(names[int(i)] for i in data["phase"][lo:hi]),
                    shift_step=int(r.get("shift_step", -1)),
                    stage_step=int(r.get("stage_step", -1)),
                )
            )
        return out


def write_rollout_set(
    path: str | os.PathLike[str],
    rollouts: Sequence[Any],
    *,
    task: str,
    family: str,
    checkpoint: str,
    policy_version: int,
    execute: int,
    samples: int,
) -> RolloutSet:
    """Write ``rollouts`` (:class:`~tdagger_dist.rollouts.recorded.RecordedRollout`) as a set at ``path``.

    ``path`` must not exist; keys are ``<task>/<condition>/<seed>``. Raises ``ValueError`` naming the rollout and
    array for a shape mismatch or a non-finite value, before anything is renamed into place.
    """
    root = Path(path)
    if root.exists():
        raise ValueError(f"path={str(root)!r} already exists: a rollout set is written once (choose a new path)")
    if not rollouts:
        raise ValueError("no rollouts to write")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    names = sorted({p for r in rollouts for p in r.phase})
    records, columns = [], {name: [] for name in ARRAYS}
    q = 0
    for r in rollouts:
        key = f"{task}/{r.condition}/{r.seed}"
        arrays = {name: np.asarray(getattr(r, name)) for name in ARRAYS if name != "phase"}
        arrays["phase"] = np.asarray([names.index(p) for p in r.phase], dtype=np.int16)
        n = arrays["query_steps"].shape[0]
        for name, value in arrays.items():
            if value.shape[0] != n:
                raise ValueError(f"rollout {key}: {name} has {value.shape[0]} rows, query_steps has {n}")
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise ValueError(f"rollout {key}: {name} has non-finite values")
            columns[name].append(value)
        records.append(
            {"key": key, "seed": int(r.seed), "condition": r.condition, "success": bool(r.success),
             "success_step": int(r.success_step), "length": int(r.length),
             "shift_step": int(getattr(r, "shift_step", -1)), "stage_step": int(getattr(r, "stage_step", -1)),
             "q_start": q, "q_end": q + n}
        )  # fmt: skip
        q += n
    if len({rec["key"] for rec in records}) != len(records):
        raise ValueError("two rollouts share a (condition, seed): every rollout of a set must be distinct")
    attrs = {
        "task": task,
        "family": family,
        "checkpoint": str(checkpoint),
        "policy_version": int(policy_version),
        "execute": int(execute),
        "samples": int(samples),
        "phase_names": names,
    }
    group = zarr.open_group(store=LocalStore(partial), mode="w-", attributes=attrs)
    for name in ARRAYS:
        try:
            value = np.concatenate(columns[name], axis=0)
        except ValueError as err:
            raise ValueError(f"rollouts disagree on the shape of {name}: {err}") from None
        value = value.astype(DTYPES.get(name, np.float32), copy=False)
        chunks = tuple(max(1, n) for n in value.shape)  # one chunk per array (M = 0 gives an empty axis)
        arr = group.create_array(f"queries/{name}", shape=value.shape, dtype=value.dtype, chunks=chunks)
        arr[...] = value
    (partial / "meta").mkdir(parents=True, exist_ok=True)
    (partial / ROLLOUTS_FILE).write_text("".join(json.dumps(rec) + "\n" for rec in records))
    group.update_attributes({"format": FORMAT_NAME, "schema_version": SCHEMA_VERSION})  # last: a complete set
    os.replace(partial, root)
    return RolloutSet(root)


def _read_records(path: Path) -> list[dict[str, Any]]:
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} line {i} is not JSON: {err}") from None
    return out
