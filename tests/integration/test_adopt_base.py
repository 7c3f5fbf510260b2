"""A campaign adopts a trained pi_0 by path (``base.checkpoint``) instead of training one, on the local backend."""

import json
import shutil
from pathlib import Path

import pytest

from tdagger_dist.campaign.archive import weights_hash
from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.evaluation.report import write_report
from tdagger_dist.storage.run_dir import Phase, RunDir

TINY = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
FEW = ["demos.episodes=3", "evaluation.episodes=2", "resources.backend=local"]  # D_ID only gives the store its widths
pytestmark = pytest.mark.slow  # a tiny campaign's demos and evaluation


def test_an_adopted_base_is_the_given_tensors_as_version_0_and_is_evaluated(tmp_path, tiny_base):
    source = tiny_base.checkpoint(0)
    settings = [*FEW, f"base.checkpoint={source}", "base.steps=99999"]
    Campaign(load_config(TINY, settings), tmp_path / "run").prepare(gate=False)
    run = RunDir(tmp_path / "run")
    base = run.done(Phase.BASE, None)
    assert base["adopted_checkpoint"] == str(source.resolve()) and base["train_steps"] == 0  # nothing trained
    assert base["base_weights"] == weights_hash(source / "weights.safetensors")
    assert weights_hash(run.checkpoint(0) / "weights.safetensors") == base["base_weights"]
    assert json.loads((run.checkpoint(0) / "meta.json").read_text())["version"] == 0
    assert run.done(Phase.EVALUATE, None)["policy_version"] == 0  # the adopted pi_0 ran its evaluation
    assert f"v0: adopted from {source.resolve()}" in write_report(run.root).read_text()


def test_a_checkpoint_of_another_task_or_none_at_all_is_refused_naming_it(tmp_path, tiny_base):
    missing = load_config(TINY, [*FEW, "base.checkpoint=/nonexistent/v0"])
    with pytest.raises(ValueError, match=r"base.checkpoint='/nonexistent/v0' is not a checkpoint directory"):
        Campaign(missing, tmp_path / "a").run()
    assert not (tmp_path / "a" / "store").exists()  # refused before any demo was collected
    other = [*FEW, "task=StackCube-Green", "resources.collectors=1"]
    with pytest.raises(ValueError, match=r"does not fit this campaign: obs_dim \d+ \(the campaign's: \d+\)"):
        Campaign(load_config(TINY, [*other, f"base.checkpoint={tiny_base.checkpoint(0)}"]), tmp_path / "b").prepare()


def test_a_checkpoint_whose_weights_changed_after_saving_is_refused_before_it_is_copied(tmp_path, tiny_base):
    tampered = tmp_path / "tampered"
    shutil.copytree(tiny_base.checkpoint(0), tampered)
    weights = tampered / "weights.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 0xFF  # a tensor byte: the file still parses, its SHA-256 no longer matches meta.json's
    weights.write_bytes(bytes(blob))
    config = load_config(TINY, [*FEW, f"base.checkpoint={tampered}"])
    with pytest.raises(ValueError, match=r"base.checkpoint=.*tampered' is not a usable checkpoint: .*SHA-256"):
        Campaign(config, tmp_path / "run").prepare(gate=False)
    assert not RunDir(tmp_path / "run").checkpoint(0).exists()  # nothing adopted
