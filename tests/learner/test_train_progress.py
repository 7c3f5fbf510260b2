"""Training reports its progress as it goes: the callback of ``train_policy`` and the learner's progress file.

A tiny policy on a hand-made store of ID demos (no simulator): what is checked is when reports come and what they
hold, not what the policy learns.
"""

import math

import numpy as np
import pytest
from learner_helpers import ACT_DIM, OBS_DIM, SHAPE

from tdagger_dist.actors.learner import Learner, read_train_progress
from tdagger_dist.learner import TrainConfig, train_policy
from tdagger_dist.policy import PolicyConfig
from tdagger_dist.storage.run_dir import RunDir


def test_progress_reports_come_every_n_steps_and_after_the_last(store):
    reports = []
    config = TrainConfig(steps=7, batch_size=8, warmup_steps=1)
    policy_config = PolicyConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, **SHAPE)
    result = train_policy(store, policy_config, config, ratio=(1, 0), on_progress=reports.append, progress_every=3)
    assert [(p.step, p.total) for p in reports] == [(3, 7), (6, 7), (7, 7)]  # every 3 steps, then the last
    windows = [result.losses[0:3], result.losses[3:6], result.losses[6:7]]
    assert [p.loss for p in reports] == pytest.approx([float(np.mean(w)) for w in windows])  # mean since the last
    assert all(math.isfinite(p.loss) and math.isfinite(p.samples_per_s) and p.samples_per_s > 0 for p in reports)
    with pytest.raises(ValueError, match=r"progress_every=0 must be an integer >= 1"):
        train_policy(store, policy_config, config, ratio=(1, 0), progress_every=0)


def test_the_learner_writes_each_trainings_reports_to_the_run_dir(store, tmp_path):
    learner = Learner(tmp_path, "StackCube-Green", policy={"name": "vla_flow", **SHAPE}, threads=1)
    train = {"steps": 60, "batch_size": 4, "lr": 1e-3, "ratio": [1, 0]}  # reports at 50 and 60
    RunDir(tmp_path).train_progress.write_text('{"version": 0, "step": 99, "total": 99}\n')  # an older training's
    out = learner.train(0, train, seed=0)
    reports = read_train_progress(tmp_path, 0)
    assert [(r["version"], r["step"], r["total"]) for r in reports] == [(0, 50, 60), (0, 60, 60)]
    assert all(math.isfinite(r["loss"]) and r["samples_per_s"] > 0 for r in reports)
    assert out["train_steps"] == 60 and (tmp_path / "checkpoints" / "v0").is_dir()
    assert read_train_progress(tmp_path, 1) == []


def test_the_learner_trains_with_the_sections_image_shift_and_ema(store, tmp_path, monkeypatch):
    import tdagger_dist.actors.learner as learner_module

    seen = []
    real = learner_module.train_policy

    def spy(store, config, cfg, **kw):
        seen.append(cfg)
        return real(store, config, cfg, **kw)

    monkeypatch.setattr(learner_module, "train_policy", spy)
    learner = Learner(tmp_path, "StackCube-Green", policy={"name": "vla_flow", **SHAPE}, threads=1)
    learner.train(0, {"steps": 2, "batch_size": 4, "lr": 1e-3, "ratio": [1, 0], "image_shift": 3, "ema": 0.9}, seed=0)
    learner.train(1, {"steps": 2, "batch_size": 4, "lr": 1e-3, "ratio": [1, 0]}, seed=0)  # a record without them
    assert [(c.image_shift, c.ema) for c in seen] == [(3, 0.9), (0, 0.0)]
