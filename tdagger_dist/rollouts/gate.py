"""Gate construction without Ray: Bridge-PCA on the bridge features of D_ID, gamma_B, and FTA's agreement tolerance.

* :func:`fit_gate`: Bridge-PCA fitted on the policy's bridge features of every stored ID-demo observation.
* :func:`calibrate_threshold`: gamma_B from the successful ones of autonomous ID rollouts (Bridge-PCA's
  ``calibrate``: the (1 - alpha) quantile, ``method="higher"``, of the per-rollout maximum score).
* :func:`agreement_distances` / :func:`calibrate_agreement_tolerance`: FTA's agreement tolerance for *this*
  policy and action space. The reference's 0.05 (L2 in ManiSkill's normalised 7-D action) is stricter than our
  policies ever are even in distribution, so the campaign's default is calibrated: split every ID demo into
  consecutive blocks of Δ (= the policy's ``execute``) oracle actions; at each demo observation the frozen policy
  predicts its next action, exactly as FTA pairs them after a takeover; a block's distance is the maximum paired
  L2 over its actions; the tolerance is the ``quantile`` (default 0.9) of those block maxima (``method="higher"``,
  so it is an observed value). A takeover whose paired block is at least as close to the expert as 90 % of ID
  blocks then counts as agreement. An implementation choice of this project, not the paper's.
"""

from __future__ import annotations

import numpy as np

from tdagger_dist.core import BridgePCA
from tdagger_dist.core.fta import DEFAULT_TOLERANCE_QUANTILE
from tdagger_dist.core.seeds import seed_block
from tdagger_dist.policy import PolicyRunner, image_kwargs
from tdagger_dist.rollouts.autonomous import image_size_of, run_rollout
from tdagger_dist.sim.factory import camera_kwargs, make_env
from tdagger_dist.storage import EpisodeStore

#: Seeds of the calibration rollouts of round r: CALIBRATION_SEED_BASE + 1000 r + i (demos use 1,000,000+,
#: evaluation 0+, so the blocks never overlap), shifted per campaign seed (``core.seeds.seed_block``).
CALIBRATION_SEED_BASE = 500_000


def calibration_seeds(round: int, n: int, campaign_seed: int = 0) -> list[int]:
    """The seeds of round ``round``'s ``n`` calibration rollouts of campaign seed ``campaign_seed``."""
    return [seed_block(CALIBRATION_SEED_BASE, campaign_seed) + 1000 * int(round) + i for i in range(n)]


def _id_demos(store: EpisodeStore) -> list[int]:
    index = store.episode_indices(source=["id_demo"])
    if len(index) == 0:
        raise ValueError(
            f"the store at {store.path} has no id_demo episodes (the gate and the monitors are fitted on them)"
        )
    return [int(i) for i in index]


def fit_gate(runner: PolicyRunner, store: EpisodeStore, rank: int) -> BridgePCA:
    """Bridge-PCA fitted on the bridge features of every ID-demo observation the policy sees (:func:`demo_rows`)."""
    obs, frames = demo_rows(runner, store)
    if frames is None:
        return BridgePCA(rank).fit(runner.bridge(obs))
    features = np.concatenate(
        [runner.bridge(obs[k : k + 512], image=frames[k : k + 512]) for k in range(0, len(obs), 512)]
    )
    return BridgePCA(rank).fit(features)


def _seen_demo_rows(
    runner: PolicyRunner, store: EpisodeStore
) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray]]:
    """Per ID demo, (obs, frames or None, oracle actions) at the rows the policy sees.

    A state policy sees every row (frames None). A camera policy sees frames only where the demo rendered one, so
    only those rows count; a store without frames is refused.
    """
    eps = [store.episode(i) for i in _id_demos(store)]
    if not image_size_of(runner):
        return [(e.obs, None, e.action) for e in eps]
    if any(e.image_mask is None for e in eps):
        raise ValueError(f"the store at {store.path} holds no camera frames, but the policy takes them")
    return [(e.obs[e.image_mask], e.image[e.image_mask], e.action[e.image_mask]) for e in eps]


def demo_query_scores(runner: PolicyRunner, store: EpisodeStore, gate: BridgePCA, block: int) -> list[np.ndarray]:
    """Per ID demo, the gate's score at the rows a rollout would query, (Q_i,) each.

    Every ``block``-th row of a state policy (queries come every Δ = ``execute`` steps), every row with a frame of a
    camera one. The reference of a time-indexed threshold's profile (``core.time_threshold``).
    """
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ValueError(f"block={block!r} must be an integer >= 1 (the policy's execute)")
    out = []
    for obs, frames, _ in _seen_demo_rows(runner, store):
        if frames is None:
            out.append(gate.score_batch(runner.bridge(obs[::block].astype(np.float32))))
        else:
            out.append(gate.score_batch(runner.bridge(obs.astype(np.float32), image=frames)))
    return out


def demo_rows(runner: PolicyRunner, store: EpisodeStore) -> tuple[np.ndarray, np.ndarray | None]:
    """The stored ID-demo observations (N, obs_dim) float32 the policy sees, with their frames (N, H, W, 3) or None."""
    rows = _seen_demo_rows(runner, store)
    obs = np.concatenate([o for o, _, _ in rows]).astype(np.float32)
    return obs, (None if rows[0][1] is None else np.concatenate([f for _, f, _ in rows]))


def calibrate_threshold(
    gate: BridgePCA, runner: PolicyRunner, task: str, rollouts: int, *, alpha: float, round: int = 0
) -> tuple[float, int]:
    """gamma_B from the successful ones of ``rollouts`` autonomous ID rollouts; returns (gamma_B, n successful).

    In one process; the campaign runs the same rollouts on its collectors and calls ``gate.calibrate`` itself.
    """
    env = make_env(task, "id", fresh_scene_each_reset=True, **camera_kwargs(image_size_of(runner)))
    try:
        runs = [run_rollout(env, runner, s, execute=runner.config.execute) for s in calibration_seeds(round, rollouts)]
    finally:
        env.close()
    features = [r.bridge for r in runs if r.success]
    if not features:
        raise RuntimeError(f"none of {rollouts} ID calibration rollouts on {task} succeeded: the base policy fails ID")
    return gate.calibrate(features, alpha=alpha), len(features)


def agreement_distances(runner: PolicyRunner, store: EpisodeStore, block: int) -> np.ndarray:
    """Per Δ-block of every ID demo: max L2 between the policy's next action and the oracle's, (n_blocks,)."""
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ValueError(f"block={block!r} must be an integer >= 1 (the policy's execute)")
    out: list[float] = []
    for obs, frames, action in _seen_demo_rows(runner, store):
        chunks, _ = runner.act_chunk(obs, **image_kwargs(frames))  # (T, H, A): the frozen policy at every row it sees
        dist = np.linalg.norm(chunks[:, 0, :] - action, axis=1)  # (T,) its next action vs the oracle's
        if frames is not None:  # frames exist only at the rendered rows: one distance per such row
            out += dist.tolist()
        else:
            out += [float(dist[s : s + block].max()) for s in range(0, len(dist), block)]
    return np.asarray(out, dtype=np.float64)


def calibrate_agreement_tolerance(distances: np.ndarray, quantile: float = DEFAULT_TOLERANCE_QUANTILE) -> float:
    """The ``quantile`` (``method="higher"``) of per-block distances: FTA's calibrated agreement tolerance."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 1 or d.size == 0 or not np.all(np.isfinite(d)):
        raise ValueError(f"distances must be a non-empty finite 1-D array, got shape {d.shape}")
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile={quantile!r} must lie in (0, 1)")
    return float(np.quantile(d, quantile, method="higher"))
