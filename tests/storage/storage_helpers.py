"""Episode builders and checksums shared by the storage tests and the crash-test writer script."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from tdagger_dist.core.episode import DATA_KEYS, Episode, EpisodeId

OBS_DIM, ACT_DIM, STATE_DIM = 5, 3, 4


def make_episode(
    seq: int,
    *,
    length: int = 12,
    takeover_step: int | None = 4,
    source: str = "correction",
    success: bool = True,
    round: int = 0,
    actor_id: int = 1,
    incarnation: int = 0,
    campaign: str = "camp",
    dims: tuple[int, int, int] = (OBS_DIM, ACT_DIM, STATE_DIM),
    marker: float | None = None,
    image_size: tuple[int, int] | None = None,
    image_stride: int = 3,
) -> Episode:
    """Build a deterministic episode; ``action[:, 0]`` = marker (default seq), ``action[:, 1]`` = t.

    ``image_size=(H, W)`` adds camera frames every ``image_stride`` steps (zeros elsewhere, as a collector does).
    """
    obs_dim, act_dim, state_dim = dims
    if source in ("id_demo", "offline_bc"):
        takeover_step = 0
    if source == "rollout":
        takeover_step = None
    rng = np.random.default_rng([seq, round, actor_id, incarnation])
    t = np.arange(length, dtype=np.float32)
    action = rng.standard_normal((length, act_dim)).astype(np.float32)
    action[:, 0] = seq if marker is None else marker
    if act_dim > 1:
        action[:, 1] = t
    obs = rng.standard_normal((length, obs_dim)).astype(np.float32)
    obs[:, 0] = t
    expert = np.zeros(length, dtype=bool)
    if takeover_step is not None:
        expert[takeover_step:] = True
    gate = rng.random(length).astype(np.float32)
    gate[::3] = np.nan
    image = mask = None
    if image_size is not None:
        mask = np.arange(length) % image_stride == 0
        image = np.zeros((length, *image_size, 3), dtype=np.uint8)
        image[mask] = rng.integers(0, 256, size=(int(mask.sum()), *image_size, 3), dtype=np.uint8)
    return Episode(
        episode_id=EpisodeId(campaign, round, actor_id, incarnation, seq),
        source=source,
        task="StackCube-Green",
        condition="ood" if source in ("correction", "offline_bc") else "id",
        seed=int(rng.integers(0, 2**31)),
        obs=obs,
        action=action,
        expert=expert,
        gate_score=gate,
        phase=rng.integers(-1, 4, size=length).astype(np.int8),
        env_state=rng.standard_normal((length, state_dim)).astype(np.float32),
        takeover_step=takeover_step,
        policy_version=round,
        success=success,
        threshold=1.25 if source == "correction" else None,
        threshold_version=3 if source == "correction" else None,
        instruction="stack the red cube on the green cube",
        image=image,
        image_mask=mask,
    )


def checksum(episode: Episode) -> str:
    """Return a sha256 over every array's bytes and the metadata."""
    h = hashlib.sha256()
    for key in DATA_KEYS:
        arr = np.ascontiguousarray(getattr(episode, key))
        h.update(key.encode())
        h.update(str(arr.dtype).encode())
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    h.update(json.dumps(episode.metadata(), sort_keys=True).encode())
    return h.hexdigest()


def stored_form(episode: Episode, n_steps_stored: int) -> Episode:
    """Return the episode as the store keeps it after a commit that stored ``n_steps_stored`` rows."""
    return episode if n_steps_stored == episode.length else episode.truncated(n_steps_stored)
