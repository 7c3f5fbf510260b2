import importlib.util
import json

import numpy as np
import pytest
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, make_episode

from tdagger_dist.core.episode import DATA_KEYS, SOURCES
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
    assert feats["tdagger.frame"]["names"] == ["phase", "takeover_step", "source", "round"]


HAS_LEROBOT = importlib.util.find_spec("lerobot") is not None


def test_lerobot_export_without_the_route_names_the_install(store, tmp_path, hide_lerobot):
    with pytest.raises(ImportError, match=r"make setup EXTRAS=dev,lerobot"):
        export_lerobot(store, "user/ds", tmp_path / "lr", fps=20)


def test_lerobot_export_refuses_bad_arguments(store, tmp_path):
    with pytest.raises(ValueError, match="fps=0 must be an integer >= 1"):
        export_lerobot(store, "user/ds", tmp_path / "lr", fps=0)
    (tmp_path / "there").mkdir()
    with pytest.raises(ValueError, match="exists: LeRobot writes a new dataset directory"):
        export_lerobot(store, "user/ds", tmp_path / "there", fps=20)


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
def test_lerobots_own_loader_returns_exactly_what_the_store_holds(store, tmp_path):
    """LeRobotDataset(root=...) reads back every stored frame, its episode boundaries and our per-frame columns."""
    from tdagger_dist.extras.lerobot import import_lerobot
    from tdagger_dist.storage.export import LEROBOT_META

    root = tmp_path / "lr"
    export_lerobot(store, "local/roundtrip", root, fps=20)
    dataset_cls = import_lerobot("lerobot.datasets.lerobot_dataset").LeRobotDataset
    back = dataset_cls("local/roundtrip", root=root)  # offline: everything is under root
    episodes = list(store.episodes())
    assert back.num_episodes == len(episodes) == 3 and len(back) == sum(e.length for e in episodes) == 25
    i = 0
    for k, ep in enumerate(episodes):
        for t in range(ep.length):
            frame = back[i]
            assert int(frame["episode_index"]) == k and int(frame["frame_index"]) == t
            np.testing.assert_array_equal(frame["observation.state"].numpy(), ep.obs[t])
            np.testing.assert_array_equal(frame["observation.environment_state"].numpy(), ep.env_state[t])
            np.testing.assert_array_equal(frame["action"].numpy(), ep.action[t])
            assert bool(frame["expert"]) == bool(ep.expert[t])
            phase, takeover, source, round_ = frame["tdagger.frame"].tolist()
            assert phase == int(ep.phase[t]) and round_ == ep.episode_id.round
            assert takeover == (-1 if ep.takeover_step is None else ep.takeover_step)
            assert SOURCES[source] == ep.source and frame["task"] == (ep.instruction or ep.task)
            threshold = np.nan if ep.threshold is None else ep.threshold
            want = np.asarray([ep.gate_score[t], threshold], dtype=np.float32)
            np.testing.assert_array_equal(frame["tdagger.gate"].numpy(), want)  # NaN == NaN here
            i += 1
    meta = json.loads((root / "meta" / LEROBOT_META).read_text())
    assert [e["key"] for e in meta["episodes"]] == [m["key"] for m in store.metadata()]
    assert meta["ledgers"] == {str(r): ledger.summary() for r, ledger in store.ledgers().items()}
    assert meta["ledgers"]["0"]["retained"] == 12 and len(meta["records"]) == 4


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
def test_the_exports_readme_loads_it_in_a_fresh_interpreter(store, tmp_path):
    """The README's code blocks, run as written in a fresh interpreter (its prepare line first), load the dataset."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = tmp_path / "lr"
    export_lerobot(store, "local/readme", root, fps=20)
    readme = (root / "README.md").read_text()
    assert "3 episodes" in readme and "25 frames" in readme
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    code = "".join(blocks) + "print(dataset.num_episodes)\n"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().splitlines()[-1] == "3", out.stderr[-2000:]


def test_the_export_command_writes_either_format_and_names_a_missing_route(store, tmp_path, capsys, request):
    from tdagger_dist.cli import main

    store.close()
    assert main(["export", str(tmp_path / "s"), "--out", str(tmp_path / "npz")]) == 0
    assert "exported 3 episodes" in capsys.readouterr().out and (tmp_path / "npz" / "episodes.npz").is_file()
    if HAS_LEROBOT:
        out = tmp_path / "lr"
        args = ["export", str(tmp_path / "s"), "--out", str(out), "--format", "lerobot", "--source", "correction"]
        assert main(args) == 0
        assert "exported 2 episodes" in capsys.readouterr().out and (out / "meta" / "info.json").is_file()
    request.getfixturevalue("hide_lerobot")  # from here on lerobot looks uninstalled
    assert main(["export", str(tmp_path / "s"), "--out", str(tmp_path / "lr2"), "--format", "lerobot"]) == 2
    assert "make setup EXTRAS=dev,lerobot" in capsys.readouterr().err


@pytest.fixture
def camera_store(tmp_path):
    s = EpisodeStore.create(tmp_path / "cam", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM, image_size=(8, 6))
    s.set_round_budget(0, 12)
    s.add_episode(make_episode(0, source="id_demo", length=5, image_size=(8, 6)))
    s.commit(make_episode(1, image_size=(8, 6), image_stride=2))
    return s


def test_npz_bundle_carries_a_camera_stores_frames(camera_store, tmp_path):
    out = export_npz(camera_store, tmp_path / "export")
    with np.load(out / "episodes.npz") as npz:
        data = camera_store.load_data(["image", "image_mask"])
        np.testing.assert_array_equal(npz["image"], data["image"])
        np.testing.assert_array_equal(npz["image_mask"], data["image_mask"])
    bundle = json.loads((out / "episodes.json").read_text())
    assert bundle["image_size"] == [8, 6] and bundle["data_keys"][-2:] == ["image", "image_mask"]


@pytest.mark.skipif(not HAS_LEROBOT, reason="the lerobot route is not installed (make setup EXTRAS=dev,lerobot)")
def test_lerobot_reads_a_camera_stores_frames_as_an_image_feature(camera_store, tmp_path):
    from tdagger_dist.extras.lerobot import import_lerobot

    root = tmp_path / "lr"
    export_lerobot(camera_store, "local/camera", root, fps=20)
    back = import_lerobot("lerobot.datasets.lerobot_dataset").LeRobotDataset("local/camera", root=root)
    assert back.features["observation.image"]["dtype"] == "image"
    i = 0
    for ep in camera_store.episodes():
        for t in range(ep.length):
            frame = back[i]
            image = (frame["observation.image"] * 255).round().to(dtype=__import__("torch").uint8).permute(1, 2, 0)
            np.testing.assert_array_equal(image.numpy(), ep.image[t])  # PNG is lossless: the same bytes
            assert bool(frame["tdagger.has_frame"]) == bool(ep.image_mask[t])
            i += 1
    assert i == len(back) == camera_store.n_steps
