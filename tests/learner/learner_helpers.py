"""A hand-made ID demo episode and a tiny policy shape, shared by the learner tests (no simulator)."""

import numpy as np

from tdagger_dist.core.episode import Episode, EpisodeId

OBS_DIM, ACT_DIM = 6, 7
SHAPE = {"d_model": 16, "n_heads": 2, "instruction_dim": 8, "flow_steps": 2, "chunk": 4, "execute": 2}


def _demo(k: int) -> Episode:
    rng = np.random.default_rng(k)
    n = 20
    return Episode(
        episode_id=EpisodeId("demos", 0, 0, 0, k),
        source="id_demo",
        task="StackCube-Green",
        condition="id",
        seed=k,
        obs=rng.standard_normal((n, OBS_DIM)).astype(np.float32),
        action=rng.uniform(-0.5, 0.5, (n, ACT_DIM)).astype(np.float32),
        expert=np.ones(n, dtype=bool),
        gate_score=np.full(n, np.nan, dtype=np.float32),
        phase=np.zeros(n, dtype=np.int8),
        env_state=np.zeros((n, 3), dtype=np.float32),
        takeover_step=0,
        policy_version=0,
        success=True,
        instruction="stack the red cube on the green cube",
    )
