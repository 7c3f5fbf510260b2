"""Exports of an ``EpisodeStore``: a plain npz + JSON bundle, and a LeRobotDataset v3 (optional extra).

Both export only the *stored* episodes (a rejected decision has no rows); the npz bundle's JSON also carries
every record and the per-round ledgers, so the budget accounting travels with the data.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tdagger_dist.core.episode import DATA_KEYS
from tdagger_dist.storage.store import SCHEMA_VERSION, EpisodeStore

logger = logging.getLogger(__name__)

NPZ_NAME = "episodes.npz"
JSON_NAME = "episodes.json"
LEROBOT_INSTALL_HINT = "pip install tdagger_dist[lerobot]"


def export_npz(store: EpisodeStore, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``episodes.npz`` (data arrays and ``episode_ends``) and ``episodes.json`` into ``out_dir``.

    ``episodes.npz`` holds every data array over the stored rows, shape (n_steps, ...), and ``episode_ends``
    (n_episodes,) int64, strictly increasing cumulative ends of the stored episodes (rejected records have no
    rows and are left out of it). ``episodes.json`` holds ``schema_version``, ``dims``, ``episodes`` (the
    record of each stored episode, aligned with ``episode_ends``), ``records`` (every decision) and
    ``ledgers`` (per-round budget summaries). Returns ``out_dir``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = store.load_data()
    _, ends = store.episode_bounds()
    arrays: dict[str, Any] = {"episode_ends": ends, **data}
    np.savez(out / NPZ_NAME, **arrays)
    bundle: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "dims": store.dims,
        "data_keys": list(DATA_KEYS),
        "episodes": store.metadata(),
        "records": store.records(),
        "ledgers": {str(r): ledger.summary() for r, ledger in store.ledgers().items()},
    }
    (out / JSON_NAME).write_text(json.dumps(bundle, indent=1, allow_nan=False))
    logger.info("exported %d episodes (%d steps) to %s", store.n_episodes, store.n_steps, out)
    return out


def _lerobot_dataset_class() -> Any:
    """Import ``LeRobotDataset`` lazily (v3 path first, then the older ``lerobot.common`` path)."""
    for module in ("lerobot.datasets.lerobot_dataset", "lerobot.common.datasets.lerobot_dataset"):
        try:
            return importlib.import_module(module).LeRobotDataset
        except ImportError:
            continue
    raise ImportError(f"the LeRobot export needs the optional lerobot extra: {LEROBOT_INSTALL_HINT}")


def lerobot_features(dims: dict[str, int]) -> dict[str, dict[str, Any]]:
    """Return the LeRobot feature spec of the exported columns (state observations, no images)."""
    return {
        "observation.state": {"dtype": "float32", "shape": (dims["obs_dim"],), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (dims["state_dim"],), "names": None},
        "action": {"dtype": "float32", "shape": (dims["act_dim"],), "names": None},
        "expert": {"dtype": "bool", "shape": (1,), "names": None},
        "gate_score": {"dtype": "float32", "shape": (1,), "names": None},
        "phase": {"dtype": "int64", "shape": (1,), "names": None},
    }


def export_lerobot(
    store: EpisodeStore,
    repo_id: str,
    root: str | os.PathLike[str],
    *,
    fps: int,
    source: str | Sequence[str] | None = None,
    round: int | Sequence[int] | None = None,
    robot_type: str | None = "panda",
) -> Any:
    """Write the stored episodes (optionally filtered) as a LeRobotDataset v3 at ``root``; return the dataset.

    Needs the optional extra (``pip install tdagger_dist[lerobot]``); it is imported only here. Columns:
    ``observation.state`` (obs), ``observation.environment_state`` (env_state), ``action``, and ``expert``,
    ``gate_score``, ``phase`` per frame; each frame's ``task`` is the episode's instruction (its task name
    when the instruction is empty). Written from LeRobot's documented recording API
    (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``), untested here since lerobot
    is not installed in this environment.
    """
    dataset_cls = _lerobot_dataset_class()
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps={fps!r} must be an integer >= 1")
    dataset = dataset_cls.create(
        repo_id=repo_id,
        fps=fps,
        features=lerobot_features(store.dims),
        root=Path(root),
        robot_type=robot_type,
        use_videos=False,
    )
    n = 0
    for episode in store.episodes(source=source, round=round):
        task = episode.instruction or episode.task
        for t in range(episode.length):
            dataset.add_frame(
                {
                    "observation.state": episode.obs[t],
                    "observation.environment_state": episode.env_state[t],
                    "action": episode.action[t],
                    "expert": np.asarray([episode.expert[t]], dtype=bool),
                    "gate_score": np.asarray([episode.gate_score[t]], dtype=np.float32),
                    "phase": np.asarray([episode.phase[t]], dtype=np.int64),
                    "task": task,
                }
            )
        dataset.save_episode()
        n += 1
    if hasattr(dataset, "finalize"):  # v3 writes parquet footers here; older versions have no finalize
        dataset.finalize()
    logger.info("exported %d episodes to LeRobotDataset %s at %s", n, repo_id, root)
    return dataset
