import importlib.util
import json

import numpy as np
import pytest
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, make_episode

from tdagger_dist.core.episode import DATA_KEYS
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.export import export_lerobot, export_npz, lerobot_features


@pytest.fixture
def store(tmp_path):
    s = EpisodeStore.create(tmp_path / "s", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    s.set_round_budget(0, 12)
    s.add_episode(make_episode(0, source="id_demo", length=5))
    s.commit(make_episode(1))
    s.commit(make_episode(2, success=False))
    s.commit(make_episode(3))  # truncated to 4 expert steps
    return s


def test_npz_bundle_round_trip(store, tmp_path):
    out = export_npz(store, tmp_path / "export")
    with np.load(out / "episodes.npz") as npz:
        arrays = dict(npz)
    data = store.load_data()
    for key in DATA_KEYS:
        np.testing.assert_array_equal(arrays[key], data[key])
    np.testing.assert_array_equal(arrays["episode_ends"], [5, 17, 25])
    bundle = json.loads((out / "episodes.json").read_text())
    assert bundle["schema_version"] == 1 and bundle["dims"] == store.dims
    assert [e["key"] for e in bundle["episodes"]] == [m["key"] for m in store.metadata()]
    assert len(bundle["records"]) == 4 and bundle["records"][2]["status"] == "rejected_failed"
    assert bundle["ledgers"]["0"]["retained"] == 12 and bundle["ledgers"]["0"]["wasted"] == 8 + 4


def test_lerobot_features_shape(store):
    feats = lerobot_features(store.dims)
    assert feats["observation.state"]["shape"] == (OBS_DIM,) and feats["action"]["shape"] == (ACT_DIM,)


@pytest.mark.skipif(importlib.util.find_spec("lerobot") is not None, reason="lerobot is installed")
def test_lerobot_export_without_extra_names_the_install(store, tmp_path):
    with pytest.raises(ImportError, match=r"pip install tdagger_dist\[lerobot\]"):
        export_lerobot(store, "user/ds", tmp_path / "lr", fps=20)
