"""A camera campaign's preparation (``obs_mode=rgb``) on the local backend: frames in the store, a camera policy.

The gated collection with a camera policy is tested episode by episode in ``tests/sim/test_camera.py``; a whole
camera round needs a base policy that succeeds in distribution, which takes longer than a test (README, "Camera
observations").
"""

from pathlib import Path

import numpy as np
import pytest

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.policy import load_runner
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import Phase, RunDir

pytestmark = pytest.mark.slow  # minutes: `make test-all` (the fast tier has tests/integration/test_smoke.py)

TINY = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"


@pytest.mark.timeout(900)
def test_a_camera_campaign_stores_frames_and_trains_a_camera_policy(tmp_path):
    overrides = ["obs_mode=rgb", "camera_size=32", "camera_stride=2", "resources.backend=local",
                 "resources.collectors=1", "demos.episodes=4", "base.steps=20", "base.batch_size=32",
                 "evaluation.episodes=1", "evaluation.id_episodes=1"]  # fmt: skip
    config = load_config(TINY, overrides)
    run_dir = tmp_path / "run"
    Campaign(config, run_dir).prepare(evaluate=True, gate=False)
    assert [(e["phase"], e["round"]) for e in RunDir(run_dir).phases] == [
        ("demos", None), ("base", None), ("evaluate", None)
    ]  # fmt: skip
    with EpisodeStore.open(run_dir / "store") as store:
        assert store.image_size == (32, 32)
        episodes = list(store.episodes())
        assert len(episodes) == 4
        for ep in episodes:  # a frame every camera_stride steps of each demo, the privileged state kept beside
            np.testing.assert_array_equal(ep.image_mask, np.arange(ep.length) % 2 == 0)
            assert ep.image[ep.image_mask].std() > 0 and not ep.image[~ep.image_mask].any()
            assert ep.env_state.shape[1] > ep.obs.shape[1]  # obs is the robot's proprioception only
        dims = store.dims
    runner, _ = load_runner(run_dir / "checkpoints" / "v0", "x", obs_dim=dims["obs_dim"], act_dim=dims["act_dim"])
    assert runner.config.image_size == 32  # from the store's frames, not from policy.* (which has no image_size)
    assert RunDir(run_dir).done(Phase.EVALUATE, None)["episodes_per_condition"] == {"id": 1, "ood": 1}
    result = verify_run_dir(run_dir)
    assert result.ok, result.violations


def test_a_camera_campaign_needs_vla_flow_and_a_camera_size_of_whole_patches():
    with pytest.raises(ValueError, match="obs_mode='rgb' needs policy.name='vla_flow'"):
        load_config(TINY, ["obs_mode=rgb", "policy.name=lerobot_act"])
    with pytest.raises(ValueError, match="camera_size=40 must be a multiple of policy.image_patch=16"):
        load_config(TINY, ["obs_mode=rgb", "camera_size=40"])
    with pytest.raises(ValueError, match="image_size"):
        load_config(TINY, ["policy.image_size=64"])  # the store decides; not a policy key
    keypoints = ["obs_mode=rgb", "policy.image_encoder=keypoints"]
    assert load_config(TINY, [*keypoints, "camera_size=40"]).policy.image_encoder == "keypoints"  # no patches
    with pytest.raises(ValueError, match="camera_size=42 must be a multiple of 4 for policy.image_encoder='keypoints'"):
        load_config(TINY, [*keypoints, "camera_size=42"])


def test_the_training_levers_are_campaign_keys():
    config = load_config(TINY, ["base.image_shift=4", "base.ema=0.999", "finetune.image_shift=2"])
    assert (config.base.image_shift, config.base.ema, config.finetune.image_shift, config.finetune.ema) == (
        4,
        0.999,
        2,
        0,
    )
    with pytest.raises(ValueError, match="ema"):
        load_config(TINY, ["base.ema=1.5"])
    from tdagger_dist.campaign.driver import collector_spec

    assert collector_spec(load_config(TINY, ["demos.action_noise=0.2"])).demo_noise == 0.2  # the collectors' demos
    assert collector_spec(load_config(TINY)).demo_noise == 0.0
    with pytest.raises(ValueError, match="action_noise"):
        load_config(TINY, ["demos.action_noise=-0.1"])
