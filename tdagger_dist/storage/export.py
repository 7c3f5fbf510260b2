"""Exports of an ``EpisodeStore``: a plain npz + JSON bundle, and a LeRobotDataset v3.0 (the lerobot route).

Both export only the *stored* episodes (a rejected decision has no rows); the npz bundle's JSON also carries
every record and the per-round ledgers, so the budget accounting travels with the data.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tdagger_dist.core.episode import SOURCES
from tdagger_dist.extras.lerobot import LEROBOT_VERSION, import_lerobot
from tdagger_dist.storage.store import SCHEMA_VERSION, EpisodeStore

logger = logging.getLogger(__name__)

NPZ_NAME = "episodes.npz"
JSON_NAME = "episodes.json"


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
        "data_keys": list(store.data_keys),
        "image_size": None if store.image_size is None else list(store.image_size),
        "episodes": store.metadata(),
        "records": store.records(),
        "ledgers": {str(r): ledger.summary() for r, ledger in store.ledgers().items()},
    }
    (out / JSON_NAME).write_text(json.dumps(bundle, indent=1, allow_nan=False))
    logger.info("exported %d episodes (%d steps) to %s", store.n_episodes, store.n_steps, out)
    return out


#: The file under a LeRobot export's ``meta/`` with what LeRobot has no place for: the store's records of the
#: exported episodes (in ``episode_index`` order), every decision, the per-round budget ledgers.
LEROBOT_META = "tdagger.json"


#: The export's own README (the dataset card's place): what it holds and how to load it in this project's venv.
LEROBOT_README = "README.md"
#: What to run before importing lerobot in this project's venv (see ``extras.lerobot``: torchvision's compiled
#: operators do not load beside the CPU torch, and ``import torchvision`` then fails on ``torchvision::nms``).
PREPARE_LINE = "from tdagger_dist.extras.lerobot import prepare_torchvision; prepare_torchvision()"


def _lerobot_readme(repo_id: str, root: Path, episodes: int, frames: int) -> str:
    return f"""# {repo_id}

A LeRobotDataset v3.0 exported by tdagger_dist (`tdagger export --format lerobot`): {episodes} episodes,
{frames} frames. `meta/{LEROBOT_META}` holds the store's records, every budget decision and the per-round ledgers.

## Loading

In the tdagger_dist environment (lerobot {LEROBOT_VERSION} beside a CPU torch, torchvision built for CUDA), run this
line first, or importing lerobot fails with `RuntimeError: operator torchvision::nms does not exist`:

```python
{PREPARE_LINE}
```

then:

```python
from lerobot.datasets.lerobot_dataset import LeRobotDataset

dataset = LeRobotDataset("{repo_id}", root="{root}")
```
"""


def _lerobot_dataset_class() -> Any:
    """Import ``LeRobotDataset`` through the lerobot route's import (``extras.lerobot``)."""
    return import_lerobot("lerobot.datasets.lerobot_dataset").LeRobotDataset


#: Names of the two per-frame vectors of a LeRobot export (LeRobot's ``names``).
FRAME_COLUMNS = ("phase", "takeover_step", "source", "round")
GATE_COLUMNS = ("gate_score", "threshold")


def lerobot_features(dims: dict[str, int], image_size: tuple[int, int] | None = None) -> dict[str, dict[str, Any]]:
    """The LeRobot feature spec of the exported columns.

    Per frame, beside LeRobot's own: ``observation.state`` (obs), ``observation.environment_state`` (the flat
    simulator state), ``action``, ``expert`` (the oracle acted), and two named vectors: ``tdagger.frame`` (int64:
    the oracle's ``phase`` id, the episode's ``takeover_step`` with -1 when the expert never acted, its ``source``
    as an index into :data:`~tdagger_dist.core.episode.SOURCES`, its ``round``) and ``tdagger.gate`` (float32: the
    ``gate_score``, NaN where the gate did not score, and the episode's ``threshold`` gamma, NaN when none).
    Vectors, not one-element columns: lerobot 0.4.4 stores a shape-(1,) number as a scalar and converts it with
    ``float(array)``, which numpy 2.4 refuses (a bool still converts). A camera store (``image_size``) adds
    ``observation.image``, a LeRobot image feature (H, W, 3), and ``tdagger.has_frame`` (bool: the row holds a
    rendered frame; the others hold zeros). Not ``...image_mask``: lerobot 0.4.4 checks every feature whose name
    contains "image" for per-channel image statistics.
    """
    camera = {}
    if image_size is not None:
        h, w = image_size
        camera = {
            "observation.image": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
            "tdagger.has_frame": {"dtype": "bool", "shape": (1,), "names": None},
        }
    return camera | {
        "observation.state": {"dtype": "float32", "shape": (dims["obs_dim"],), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (dims["state_dim"],), "names": None},
        "action": {"dtype": "float32", "shape": (dims["act_dim"],), "names": None},
        "expert": {"dtype": "bool", "shape": (1,), "names": None},
        "tdagger.frame": {"dtype": "int64", "shape": (len(FRAME_COLUMNS),), "names": list(FRAME_COLUMNS)},
        "tdagger.gate": {"dtype": "float32", "shape": (len(GATE_COLUMNS),), "names": list(GATE_COLUMNS)},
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
    """Write the stored episodes (optionally filtered) as a LeRobotDataset v3.0 at ``root``; return the dataset.

    Through LeRobot's recording API (``LeRobotDataset.create``, ``add_frame``, ``save_episode``, ``finalize``); the
    columns are :func:`lerobot_features`, each frame's ``task`` the episode's instruction (its task name when the
    instruction is empty). ``meta/tdagger.json`` (:data:`LEROBOT_META`) holds the exported episodes' store records,
    every record and the budget ledgers; ``README.md`` (:data:`LEROBOT_README`) says what the dataset holds and how
    to load it: ``LeRobotDataset(repo_id, root=root)`` reads it back offline, in this project's venv after
    :data:`PREPARE_LINE`. Needs the lerobot route (``make setup EXTRAS=dev,lerobot``); ``root`` must not exist yet.
    """
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps={fps!r} must be an integer >= 1")
    if Path(root).exists():
        raise ValueError(f"root={str(root)!r} exists: LeRobot writes a new dataset directory")
    dataset_cls = _lerobot_dataset_class()
    dataset = dataset_cls.create(
        repo_id=repo_id,
        fps=fps,
        features=lerobot_features(store.dims, store.image_size),
        root=Path(root),
        robot_type=robot_type,
        use_videos=False,
    )
    exported = []
    for record, episode in zip(store.metadata(source=source, round=round), store.episodes(source=source, round=round),
                               strict=True):  # fmt: skip
        task = episode.instruction or episode.task
        takeover = -1 if episode.takeover_step is None else episode.takeover_step
        threshold = np.nan if episode.threshold is None else episode.threshold
        for t in range(episode.length):
            frame = [episode.phase[t], takeover, SOURCES.index(episode.source), episode.episode_id.round]
            camera = {}
            if episode.image is not None and episode.image_mask is not None:
                camera = {
                    "observation.image": episode.image[t],
                    "tdagger.has_frame": np.asarray([episode.image_mask[t]], dtype=bool),
                }
            dataset.add_frame(
                camera
                | {
                    "observation.state": episode.obs[t],
                    "observation.environment_state": episode.env_state[t],
                    "action": episode.action[t],
                    "expert": np.asarray([episode.expert[t]], dtype=bool),
                    "tdagger.frame": np.asarray(frame, dtype=np.int64),
                    "tdagger.gate": np.asarray([episode.gate_score[t], threshold], dtype=np.float32),
                    "task": task,
                }
            )
        dataset.save_episode()
        exported.append(record)
    dataset.finalize()
    meta = {
        "schema_version": SCHEMA_VERSION,
        "dims": store.dims,
        "image_size": None if store.image_size is None else list(store.image_size),
        "sources": list(SOURCES),
        "episodes": exported,
        "records": store.records(),
        "ledgers": {str(r): ledger.summary() for r, ledger in store.ledgers().items()},
    }
    (Path(root) / "meta" / LEROBOT_META).write_text(json.dumps(meta, indent=1, allow_nan=False))
    frames = sum(int(r["n_steps"]) for r in exported)
    readme = _lerobot_readme(repo_id, Path(root).resolve(), len(exported), frames)
    (Path(root) / LEROBOT_README).write_text(readme)
    logger.info("exported %d episodes to LeRobotDataset %s at %s", len(exported), repo_id, root)
    return dataset
