"""The driver's phase bookkeeping with stand-in actors (no sim, no Ray): one place decides "done?", aggregation."""

from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tdagger_dist.actors.backend import Handle, LocalBackend
from tdagger_dist.actors.logger import TRAIN_LOSS, TRAIN_SAMPLES_PER_S, TRAIN_STEP
from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign, Progress
from tdagger_dist.campaign.scheduler import Scheduler
from tdagger_dist.core import BridgePCA
from tdagger_dist.core.jsonl import append_jsonl
from tdagger_dist.storage.run_dir import Phase, RunDir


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


class ReportingLearner(FakeLearner):
    """Writes two progress reports of 4 steps, as the learner does while it trains (and a stale one first)."""

    def __init__(self, run_dir):
        super().__init__()
        self.path = RunDir(run_dir).train_progress

    def train(self, version, train, *, seed, rounds=None):
        append_jsonl(self.path, {"version": version - 1, "step": 9, "total": 9, "loss": 9.0, "samples_per_s": 9.0})
        for step in (2, 4):
            report = {"version": version, "step": step, "total": 4, "loss": 1 / step, "samples_per_s": 50.0}
            append_jsonl(self.path, report)
        return super().train(version, train, seed=seed, rounds=rounds)


class Bars(Progress):
    def __init__(self):
        self.bars = []

    @contextmanager
    def phase(self, name, round, total):
        advances = []
        self.bars.append((name, round, total, advances))
        yield lambda n=1, **fields: advances.append((n, fields))


def test_a_training_phase_bar_counts_the_steps_the_learner_reports_and_logs_loss_and_rate(tmp_path):
    progress = Bars()
    campaign = Campaign(load_config(None, ["finetune.steps=4"]), tmp_path, progress=progress)
    backend = LocalBackend()
    campaign.learner = Handle(backend, ReportingLearner(tmp_path), "learner")
    campaign.logger = Handle(backend, FakeLogger(), "logger")
    campaign.finetune(0)
    fields = [{"loss": 0.5, "samples_per_s": 50.0}, {"loss": 0.25, "samples_per_s": 50.0}]
    assert progress.bars == [("finetune", 0, 4, [(2, fields[0]), (2, fields[1])])]  # of version 1 only
    train = [m for m in campaign.logger.target.logged if m["event"] == "train"]
    assert [(m[TRAIN_STEP], m[TRAIN_LOSS], m[TRAIN_SAMPLES_PER_S]) for m in train] == [(2, 0.5, 50.0), (4, 0.25, 50.0)]
    assert train[0]["phase"] == "finetune" and train[0]["round"] == 0 and train[0]["policy_version"] == 1


class GateLearner(FakeLearner):
    #: the ID demos' scores at their query rows: 12 demos, the profile is their median per index, [1, 2, 4]
    DEMO_SCORES = [np.array([1.0, 2.0, 4.0])] * 12

    def construct_gate(self, rank, tolerance_quantile=None):
        gate = BridgePCA(rank=2).fit(np.random.default_rng(0).normal(size=(30, 4)))
        out = {"gate": gate.state_dict(), "agreement": {"tolerance": None, "blocks": 0}}
        return {**out, "demo_scores": self.DEMO_SCORES}


class CalibrationCollector:
    """Rollouts whose success and per-query scores are scripted by seed; records what it was asked and given."""

    SCORES = {0: [0.1, 0.7], 1: [0.3], 2: [5.0, 9.0], 3: [0.2, 0.4, 0.6]}  # seed offset -> per-query scores

    def __init__(self):
        self.kwargs, self.gates, self.states = [], [], []

    def rollout(self, condition, seed, *, with_bridge=False, with_scores=False):
        k = seed % 1000
        self.kwargs.append({"with_bridge": with_bridge, "with_scores": with_scores})
        scores = self.SCORES[k]
        out = {"seed": seed, "success": k != 2, "length": 5 * len(scores), "version": 0}
        if with_bridge:
            out["bridge"] = np.random.default_rng(k).normal(size=(len(scores), 4))
        if with_scores:
            out["scores"] = np.asarray(scores)
        return out

    def set_state(self, state):
        self.states.append(state)
        if "gate" in state:
            self.gates.append((state["agreement_tolerance"], state["rule_threshold"]))


def _gate_campaign(tmp_path, *overrides):
    campaign, _ = _campaign(tmp_path, "gate.calibration_rollouts=4", "fta.tolerance=0.05", *overrides)
    backend = LocalBackend()
    collector = CalibrationCollector()
    campaign.learner = Handle(backend, GateLearner(), "learner")
    campaign.collectors = [Handle(backend, collector, "collector-0")]
    campaign.scheduler = Scheduler(backend, campaign.collectors, max_in_flight=1)
    campaign._state = {}  # no policy published (set by _start_actors in a real campaign)
    return campaign, collector


def test_a_calibrating_rule_gets_its_threshold_from_the_successful_rollouts_scores(tmp_path):
    campaign, collector = _gate_campaign(
        tmp_path, "acquisition.rule=diff_dagger", "acquisition.quantile=0.5", "fta.enabled=false"
    )
    campaign.construct_gate(0)
    assert all(k == {"with_bridge": True, "with_scores": True} for k in collector.kwargs)
    # the successful rollouts (seed offsets 0, 1, 3) give 0.1 0.7 0.3 0.2 0.4 0.6; the failed one's 5, 9 are left out
    expected = float(np.quantile([0.1, 0.7, 0.3, 0.2, 0.4, 0.6], 0.5, method="higher"))
    assert expected == 0.4
    record = campaign.run_dir.done(Phase.GATE, 0)
    assert record["rule_threshold"] == expected and record["calibration_successes"] == 3
    assert float(np.load(campaign.run_dir.gate(0))["rule_threshold"]) == expected
    assert collector.gates == [(None, expected)]
    campaign._reinstall(0)  # a restarted collector gets the same threshold, as a new incarnation, in one call
    assert collector.gates[-1] == (None, expected)
    assert collector.states[-1]["incarnation"] == 0  # the first start recorded in this run dir
    assert sorted(collector.states[-1]) == ["agreement_tolerance", "gate", "incarnation", "profile", "rule_threshold"]
    again, collector2 = _gate_campaign(
        tmp_path, "acquisition.rule=diff_dagger", "acquisition.quantile=0.5", "fta.enabled=false"
    )
    again.construct_gate(0)  # resume: read back from the gate file, no rollouts
    assert collector2.kwargs == [] and collector2.gates == [(None, expected)]


def test_a_rule_that_calibrates_nothing_requests_no_scores(tmp_path):
    campaign, collector = _gate_campaign(tmp_path)
    campaign.construct_gate(0)
    assert all(k == {"with_bridge": True, "with_scores": False} for k in collector.kwargs)
    assert "rule_threshold" not in campaign.run_dir.done(Phase.GATE, 0)
    assert "rule_threshold" not in np.load(campaign.run_dir.gate(0))
    assert collector.gates == [(None, None)]


def test_a_second_campaign_is_refused_before_it_touches_the_run_dir(tmp_path):
    from tdagger_dist.storage.run_dir import RunDir, RunDirLockedError

    config = load_config(Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml", ["resources.backend=local"])
    with RunDir(tmp_path / "run").lock(), pytest.raises(RunDirLockedError, match="in use by another campaign"):
        Campaign(config, tmp_path / "run").run()
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["run.lock"]  # no config, no store, no demos


class _CountingBackend(LocalBackend):
    def __init__(self):
        super().__init__()
        self.started = []

    def spawn(self, cls, *args, **kwargs):
        self.started.append(cls.__name__)
        return super().spawn(cls, *args, **kwargs)


def test_a_store_of_another_task_is_refused_before_any_actor_starts(tmp_path):
    from tdagger_dist.storage import EpisodeStore, StoreTaskError

    config = load_config(Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml", ["resources.backend=local"])
    run = tmp_path / "run"
    run.mkdir()
    EpisodeStore.create(
        run / "store", obs_dim=3, act_dim=2, state_dim=1, task="PickCube-Yaw", family="pick_cube"
    ).close()
    backend = _CountingBackend()
    with pytest.raises(StoreTaskError, match=f"holds episodes of task 'PickCube-Yaw', not task='{config.task}'"):
        Campaign(config, run, backend=backend).run()
    assert backend.started == []


def test_every_gate_phase_calibrates_the_time_indexed_threshold_and_timely_t_starts_from_it(tmp_path):
    from tdagger_dist.core.bridge_pca import upper_quantile

    campaign, collector = _gate_campaign(tmp_path, "acquisition.rule=timely_t", "gate.alpha=0.4")
    gamma_b = campaign.construct_gate(0)
    record = campaign.run_dir.done(Phase.GATE, 0)
    gate = BridgePCA.from_state_dict(collector.states[0]["gate"])
    profile = np.array([1.0, 2.0, 4.0])
    # the successful rollouts (offsets 0, 1, 3): their per-query scores over the profile, maximum per rollout
    maxima = []
    for k in (0, 1, 3):
        s = gate.score_batch(np.random.default_rng(k).normal(size=(len(CalibrationCollector.SCORES[k]), 4)))
        maxima.append(float(np.max(s / profile[: s.size])))
    assert record["profile"] == [1.0, 2.0, 4.0]
    assert gamma_b == record["gamma_B_t"] == upper_quantile(np.array(maxima), 0.4)
    assert record["gamma_B"] == gate.threshold_ != gamma_b  # the global gamma_B stays what it was
    saved = campaign.run_dir.load_gate(0)
    assert np.array_equal(saved.profile, profile) and saved.profile_gamma_b == gamma_b
    assert np.array_equal(collector.states[0]["profile"]["profile"], profile)
    timely, _ = _gate_campaign(tmp_path, "acquisition.rule=timely")
    assert timely.construct_gate(0) == record["gamma_B"]  # the same gate file; the global rule reads gamma_B
