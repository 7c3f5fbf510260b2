"""The driver's phase bookkeeping with stand-in actors (no sim, no Ray): one place decides "done?", aggregation."""

import pytest

from tdagger_dist.actors.backend import Handle, LocalBackend
from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign, Progress


class FakeLearner:
    def __init__(self):
        self.calls = []

    def train(self, version, train, *, seed, rounds=None):
        self.calls.append((version, seed, rounds))
        return {"policy_version": version, "train_steps": train["steps"], "final_loss": 0.1}


class FakeLogger:
    def __init__(self):
        self.logged = []

    def log(self, metrics):
        self.logged.append(metrics)


class Skips(Progress):
    def __init__(self):
        self.skipped_phases = []

    def skipped(self, name, round, record):
        self.skipped_phases.append((name, round))


def _campaign(tmp_path, *overrides):
    progress = Skips()
    campaign = Campaign(load_config(None, list(overrides)), tmp_path, progress=progress)
    backend = LocalBackend()
    campaign.learner = Handle(backend, FakeLearner(), "learner")
    campaign.logger = Handle(backend, FakeLogger(), "logger")
    return campaign, progress


@pytest.mark.parametrize(("aggregate", "expected"), [("all", [0, 1, 2]), ("round", [2])])
def test_finetune_sees_the_corrections_the_aggregation_names(tmp_path, aggregate, expected):
    campaign, _ = _campaign(tmp_path, f"collection.aggregate={aggregate}", "seed=7")
    record = campaign.finetune(2)
    assert campaign.learner.target.calls == [(3, 10, expected)]  # version r+1, seed + r + 1
    assert record["correction_rounds"] == expected and record["phase"] == "finetune" and record["round"] == 2
    assert campaign.logger.target.logged[-1]["event"] == "phase"


def test_a_recorded_phase_is_skipped_and_not_run_again(tmp_path):
    campaign, progress = _campaign(tmp_path)
    first = campaign.finetune(0)
    again, progress = _campaign(tmp_path)  # a resumed campaign on the same run dir
    assert again.finetune(0) == first
    assert again.learner.target.calls == [] and progress.skipped_phases == [("finetune", 0)]
