"""The learner tests' store: four hand-made ID demos (``learner_helpers._demo``), no simulator."""

import pytest
from learner_helpers import ACT_DIM, OBS_DIM, _demo

from tdagger_dist.storage import EpisodeStore


@pytest.fixture
def store(tmp_path):
    with EpisodeStore.create(tmp_path / "store", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=3) as s:
        s.commit_many([_demo(k) for k in range(4)])
    with EpisodeStore.open(tmp_path / "store") as s:
        yield s
