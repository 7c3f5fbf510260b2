"""Multi-round campaigns end to end on both backends: exact budgets, unique ids, replayable gamma, resume, and the
Ray backend with one collector reproducing the local backend.

All use ``configs/tiny.yaml`` (PickCube-Goal, 2 rounds, B = 60): the numbers are bookkeeping, not quality. Where Ray
adds nothing to what a test proves (resume after an interruption or a kill), it runs on the local backend.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from tdagger_dist.actors.threshold_server import read_log, replay  # noqa: E402
from tdagger_dist.campaign.bench import adopt  # noqa: E402
from tdagger_dist.campaign.config import load_config  # noqa: E402
from tdagger_dist.campaign.driver import Campaign, Progress  # noqa: E402
from tdagger_dist.campaign.verify import verify_run_dir  # noqa: E402
from tdagger_dist.core.budget import DecisionStatus  # noqa: E402
from tdagger_dist.storage import EpisodeStore  # noqa: E402
from tdagger_dist.storage.run_dir import Phase, RunDir  # noqa: E402

pytestmark = pytest.mark.slow  # minutes: `make test-all` (the fast tier has tests/integration/test_smoke.py)

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "configs" / "tiny.yaml"
OVERRIDES = ["demos.episodes=20", "evaluation.episodes=2"]
LOCAL = [*OVERRIDES, "resources.backend=local"]
# One collector (the local backend is sequential anyway); a larger budget keeps round 1's collection going long
# enough to be killed in the middle of it even on a loaded machine.
ONE_COLLECTOR = ["resources.collectors=1", "collection.budget=150"]


@pytest.fixture
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def check_campaign(run_dir: Path, config, *, killed: bool = False) -> None:
    """What every finished campaign must satisfy, however it got there.

    Unless the campaign was killed (an episode whose feedback was applied may then have died before its commit),
    every intervention the threshold server applied has exactly one store record, rejected or not.
    """
    phases = RunDir(run_dir).phases
    kinds = Counter((e["phase"], e["round"]) for e in phases)
    expected = {("demos", None), ("base", None), ("evaluate", None)}
    for r in range(config.rounds):
        expected |= {("gate", r), ("collect", r), ("finetune", r), ("evaluate", r)}
    assert set(kinds) == expected and set(kinds.values()) == {1}, kinds  # every phase exactly once
    b = config.collection.budget
    with EpisodeStore.open(run_dir / "store") as store:
        for r in range(config.rounds):
            ledger = store.ledger(r)
            assert ledger.retained == b and ledger.is_full  # exactly B retained expert actions per round
            corrections = store.episode_indices(source=["correction"], round=r)
            assert sum(store.episode(int(i)).n_expert_actions for i in corrections) == b
            versions = {store.episode(int(i)).policy_version for i in corrections}
            assert versions == {r}  # round r collected with pi_r: round 1 ran on the second policy version
        records = [x for x in store.records() if x["status"] != DecisionStatus.DUPLICATE.value]
        keys = [x["key"] for x in records]
        assert len(keys) == len(set(keys))  # every episode id once
        demos = store.episode_indices(source=["id_demo"])
        assert len(demos) == config.demos.episodes
    log = read_log(run_dir / "threshold_log.jsonl")
    final = replay(log, beta=config.fta.beta)[config.task]
    assert final == pytest.approx(log[-1]["gamma_after"], rel=1e-12)
    last_collect = next(e for e in phases if e["phase"] == "collect" and e["round"] == config.rounds - 1)
    assert last_collect["gamma_final"] == pytest.approx(final, rel=1e-12)
    resets = [e for e in log if e["kind"] == "reset"]
    assert [e["round"] for e in resets] == list(range(config.rounds))  # one reset per round, never repeated
    feedback_ids = [e["episode_id"] for e in log if e["kind"] == "feedback"]
    assert len(feedback_ids) == len(set(feedback_ids))
    correction_keys = {x["key"] for x in records if x["source"] == "correction"}
    if killed:
        assert correction_keys <= set(feedback_ids)
    else:
        assert correction_keys == set(feedback_ids)  # no intervention lost silently (e.g. as a "duplicate")
    for v in range(config.rounds + 1):
        assert (run_dir / "checkpoints" / f"v{v}" / "meta.json").is_file()
    result = verify_run_dir(run_dir)  # `tdagger verify` agrees with every check above
    assert result.ok, result.violations


@pytest.mark.timeout(600)
def test_two_round_campaign_has_exact_budgets_unique_ids_and_a_replayable_gamma(local_ray, tmp_path, adopt_tiny_base):
    """Integration: 2 collectors, 2 rounds, tiny budget (on the session's shared base policy)."""
    config = load_config(TINY, OVERRIDES)
    adopt_tiny_base(tmp_path / "run")
    Campaign(config, tmp_path / "run").run()
    check_campaign(tmp_path / "run", config)
    log = read_log(tmp_path / "run" / "threshold_log.jsonl")
    actors = {e["actor_id"] for e in log if e["kind"] == "feedback"}
    assert actors == {0, 1}  # both collectors intervened


class _StopAt(Progress):
    """Raises when a given phase starts: an interruption between two phases."""

    def __init__(self, name: str, round: int) -> None:
        self.at = (name, round)
        self.skips: list[tuple[str, int | None]] = []

    def phase(self, name, round, total):
        if (name, round) == self.at:
            raise KeyboardInterrupt(f"stop before {name} of round {round}")
        return super().phase(name, round, total)

    def skipped(self, name, round, record):
        self.skips.append((name, round))


@pytest.mark.timeout(600)
def test_campaign_interrupted_between_phases_resumes_to_the_same_result(tmp_path, adopt_tiny_base):
    """Stop before round 0's fine-tune, rerun: the recorded phases are skipped, the rest runs once (local backend)."""
    config = load_config(TINY, [*LOCAL, "rounds=1"])
    adopt_tiny_base(tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        Campaign(config, tmp_path / "run", progress=_StopAt("finetune", 0)).run()
    before = RunDir(tmp_path / "run").phases
    assert [(e["phase"], e["round"]) for e in before][-2:] == [("gate", 0), ("collect", 0)]
    resumed = _StopAt("never", -1)
    Campaign(config, tmp_path / "run", progress=resumed).run()
    assert resumed.skips[:5] == [("demos", None), ("base", None), ("evaluate", None), ("gate", 0), ("collect", 0)]
    check_campaign(tmp_path / "run", config)
    with pytest.raises(ValueError, match="another config"):  # the run dir belongs to this config
        Campaign(load_config(TINY, [*LOCAL, "rounds=1", "collection.budget=61"]), tmp_path / "run").run()


def _feedback_lines(run_dir: Path, round: int) -> int:
    path = run_dir / "threshold_log.jsonl"
    if not path.exists():
        return 0
    return sum(1 for e in read_log(path) if e["kind"] == "feedback" and e["round"] == round)


CANARY = "tdagger-canary-5b8e1f0c2d7a9e64"
NO_RAY = """
import sys
from tdagger_dist.cli import main
rc = main(sys.argv[1:])
print("ray imported:", "ray" in sys.modules)
sys.exit(rc)
"""


@pytest.fixture(scope="module")
def killed_local_campaign(tmp_path_factory, tiny_base):
    """``tdagger campaign`` (local backend, one collector) SIGKILLed during round 1's collection, then rerun.

    The run dir starts from the session's D_ID and pi_0 (``conftest.tiny_base``). Both runs go through ``NO_RAY``:
    the CLI in a fresh interpreter that reports whether ``ray`` was imported. Returns (run dir, the rerun's completed
    process).
    """
    run_dir = tmp_path_factory.mktemp("killed") / "run"
    adopt(tiny_base, RunDir(run_dir), [(Phase.DEMOS, None), (Phase.BASE, None), (Phase.EVALUATE, None)])
    cmd = [sys.executable, "-c", NO_RAY, "campaign", "--config", str(TINY), "--run-dir", str(run_dir)]
    for o in [*LOCAL, *ONE_COLLECTOR]:
        cmd += ["--set", o]
    # secrets in the environment (a W&B key, a Ray token): none may reach the run dir or the output
    env = {**os.environ, "WANDB_MODE": "disabled", "RAY_ADDRESS": "", "WANDB_API_KEY": CANARY, "RAY_AUTH_TOKEN": CANARY}
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600
        while _feedback_lines(run_dir, 1) < 1:  # round 1's collection is under way
            assert proc.poll() is None, "the campaign ended before it could be killed"
            assert time.monotonic() < deadline, "round 1's collection never started"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    phases = [(e["phase"], e["round"]) for e in RunDir(run_dir).phases]
    assert ("collect", 1) not in phases  # killed mid-collection
    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=800)
    assert done.returncode == 0, done.stderr[-3000:]
    return run_dir, done


@pytest.mark.timeout(1200)
def test_campaign_killed_mid_collection_resumes_with_exact_budgets_and_never_imports_ray(killed_local_campaign):
    run_dir, done = killed_local_campaign
    assert "(resumed)" in done.stdout and "report:" in done.stdout and "backend local" in done.stdout
    assert "ray imported: False" in done.stdout
    config = load_config(TINY, [*LOCAL, *ONE_COLLECTOR])
    check_campaign(run_dir, config, killed=True)
    report = (run_dir / "report.md").read_text()
    assert "150 / 150" in report
    collect = RunDir(run_dir).done("collect", 1)  # killed mid-round: its summary counts both halves
    with EpisodeStore.open(run_dir / "store") as store:
        decided = sum(1 for x in store.records() if x["round"] == 1)
    assert collect["episodes_before_resume"] >= 1 and collect["takeovers"] == decided
    assert collect["episodes"] >= collect["takeovers"]
    assert load_config(run_dir / "config.yaml") == config
    leaked = [str(p) for p in run_dir.rglob("*") if p.is_file() and CANARY.encode() in p.read_bytes()]
    assert leaked == [] and CANARY not in done.stdout + done.stderr  # no secret in config, log, report or store


# ----------------------------------------------------------------------------------- injected faults
@pytest.mark.timeout(900)
def test_collectors_killed_and_a_crashing_simulator_are_survived_with_exact_budgets(
    local_ray, tmp_path, adopt_tiny_base
):
    """Chaos, small: each collector SIGKILLs itself at its episode 1 and at random (p = 0.1 per episode), the
    threshold server after appending its third log entry (before replying), the store writer after writing the data
    of record 21 (before its record line and index) and after indexing record 22 (before replying), and the simulator
    raises now and then, and the learner dies at step 30 of its fine-tune; the round still retains exactly B, every
    id once, one reset, gamma replays, and the fine-tuned checkpoint exists.
    (The adopted base store holds 20 demos: records 0-19; the round's commits start at record 20.)"""
    faults = ["faults.collector_kill_at=[1]", "faults.collector_kill_p=0.1", "faults.sim_error_p=0.003",
              "faults.server_kill_after_seq=[2]", "faults.writer_kill_at={data: 21, index: 22}", "faults.seed=3",
              "faults.learner_kill_at_step=30", "resources.collector_max_restarts=40", "rounds=1"]  # fmt: skip
    config = load_config(TINY, [*OVERRIDES, *faults])
    adopt_tiny_base(tmp_path / "run")
    Campaign(config, tmp_path / "run").run()
    check_campaign(tmp_path / "run", config, killed=True)  # includes tdagger verify
    collect = RunDir(tmp_path / "run").done("collect", 0)
    assert collect["lost"] >= 2  # both collectors' episode 1 at least; each loss ran again after the restart
    incarnations = RunDir(tmp_path / "run").incarnations.read_text().splitlines()
    assert len(incarnations) >= 2 + 2  # the first start of both collectors and at least one restart each
    restarts = {}
    for actor in ray._private.state.actors().values():  # the kills happened: Ray restarted the actors
        restarts[actor["ActorClassName"]] = restarts.get(actor["ActorClassName"], 0) + actor["NumRestarts"]
    assert restarts["ThresholdServer"] == 1 and restarts["Collector"] >= 2, restarts
    assert restarts["StoreWriter"] == 2 and restarts["Learner"] == 1, restarts
    assert (tmp_path / "run" / "fault_learner_v1_step_30.done").is_file()  # killed mid fine-tune, then done again
    assert sorted(p.name for p in (tmp_path / "run").glob("fault_writer_*")) == [
        "fault_writer_data_21.done", "fault_writer_index_22.done"
    ]  # fmt: skip


@pytest.mark.timeout(1200)
def test_a_driver_that_kills_itself_at_seeded_points_of_every_phase_resumes_to_a_complete_campaign(
    tmp_path, adopt_tiny_base
):
    """``faults.driver_kill_*`` on the local backend: the command is rerun after every SIGKILL, as a user would.

    Seed 31 at p = 0.06 draws gate/0/1, collect/0/23 and evaluate/0/4 of this campaign's kill points; collect/0/3 is
    listed. Each kill happens once; the campaign then completes with exact budgets and `tdagger verify` clean.
    """
    run_dir = tmp_path / "run"
    sets = [*LOCAL, "rounds=1", "faults.driver_kill_p=0.06", "faults.seed=31", "faults.driver_kill_at=[collect/0/3]"]
    adopt_tiny_base(run_dir)
    cmd = [sys.executable, "-m", "tdagger_dist.cli", "campaign", "--config", str(TINY), "--run-dir", str(run_dir)]
    for o in sets:
        cmd += ["--set", o]
    env = {**os.environ, "WANDB_MODE": "disabled", "RAY_ADDRESS": ""}
    codes = []
    while not codes or codes[-1] != 0:
        assert len(codes) < 10, f"still failing after {len(codes)} runs: {codes}"
        done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert done.returncode in (0, -signal.SIGKILL), done.stderr[-3000:]
        codes.append(done.returncode)
    kills = sorted(p.name for p in run_dir.glob("fault_driver_*.done"))
    assert codes.count(-signal.SIGKILL) == len(kills) >= 3, (codes, kills)  # one run ended per kill point
    drawn = {"fault_driver_gate_0_1.done", "fault_driver_collect_0_3.done", "fault_driver_evaluate_0_4.done"}
    assert drawn <= set(kills)
    check_campaign(run_dir, load_config(TINY, sets), killed=True)  # includes tdagger verify


# ----------------------------------------------------------------------------------- `tdagger verify` finds damage
def _rewrite_jsonl(path: Path, change) -> None:
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    path.write_text("".join(json.dumps(x) + "\n" for x in change(lines)))


def _ledger_off_by_one(run: Path) -> None:
    def change(lines):
        collect = next(x for x in lines if x["phase"] == "collect" and x["round"] == 0)
        collect["ledger"]["retained"] += 1
        return lines

    _rewrite_jsonl(run / "phases.jsonl", change)


def _gamma_edited(run: Path) -> None:
    def change(lines):
        fb = next(x for x in lines if x["kind"] == "feedback" and x["round"] == 0)
        fb["gamma_after"] *= 1.01
        return lines

    _rewrite_jsonl(run / "threshold_log.jsonl", change)


def _feedback_dropped(run: Path) -> None:
    with EpisodeStore.open(run / "store") as store:
        key = next(x["key"] for x in store.records() if x["source"] == "correction" and x["round"] == 0)
    _rewrite_jsonl(run / "threshold_log.jsonl", lambda lines: [x for x in lines if x.get("episode_id") != key])


def _checkpoint_missing(run: Path) -> None:
    shutil.rmtree(run / "checkpoints" / "v1")


def _record_garbled(run: Path) -> None:
    path = run / "store" / "meta" / "records.jsonl"
    data = bytearray(path.read_bytes())
    i = data.index(b'"round": 0')  # the first correction's record, far from the last line
    data[i + 9] = ord("7")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("damage", "check", "detail"),
    [
        (_ledger_off_by_one, "round 0 ledger", "collect record vs store"),
        (_gamma_edited, "threshold replay", "gamma_after"),
        (_feedback_dropped, "round 0 feedback", "corrections without exactly one feedback"),
        (_checkpoint_missing, "finetune round 0 files", "is missing"),
        (_record_garbled, "store", "records.jsonl"),
    ],
    ids=["ledger", "gamma", "feedback", "checkpoint", "record"],
)
def test_verify_names_each_kind_of_damage_and_exits_1(killed_local_campaign, tmp_path, capsys, damage, check, detail):
    from tdagger_dist.cli import main

    run = tmp_path / "run"
    shutil.copytree(killed_local_campaign[0], run)
    damage(run)
    violated = {f.check: f.detail for f in verify_run_dir(run).violations}
    assert check in violated and detail in violated[check], violated
    assert main(["verify", str(run)]) == 1
    out = capsys.readouterr().out
    assert f"violated {check}:" in out and "1 run dirs checked, 1 with violations" in out


# ----------------------------------------------------------------------------------- the two backends agree
@pytest.mark.timeout(1200)
def test_ray_with_one_collector_reproduces_the_local_backend(killed_local_campaign, local_ray, tmp_path):
    """Round 0 of the same campaign on Ray with one collector: the same threshold log, store and success numbers.

    The local campaign was killed in round 1, after every phase of round 0 had completed, so its round 0 is an
    uninterrupted one; the Ray run stops after round 0 (``rounds=1``). Fine-tuning may differ in the last bits
    between the two processes (torch), so losses are not compared (and a second round, collected with those
    weights, could diverge); the threshold log, every committed episode and the evaluation of both policy versions
    are.
    """
    local_dir, _ = killed_local_campaign
    config = load_config(TINY, [*OVERRIDES, *ONE_COLLECTOR, "rounds=1"])
    Campaign(config, tmp_path / "ray").run()
    local, remote = RunDir(local_dir), RunDir(tmp_path / "ray")
    remote_log = remote.read_threshold_log()
    assert len(remote_log) >= 2 and remote_log == [e for e in local.read_threshold_log() if e["round"] == 0]
    with EpisodeStore.open(local.store) as a, EpisodeStore.open(remote.store) as b:
        records = b.records()
        assert len(records) > config.demos.episodes and a.records()[: len(records)] == records
        for i in range(b.n_episodes):
            assert a.episode(i).equals(b.episode(i)), f"episode {i} differs"
    for phase, r in (("evaluate", None), ("gate", 0), ("evaluate", 0)):
        mine, theirs = local.done(phase, r), remote.done(phase, r)
        keys = ("success", "policy_version") if phase == "evaluate" else ("gamma_B", "fta_tolerance", "agreement")
        assert {k: mine[k] for k in keys} == {k: theirs[k] for k in keys}, (phase, r)


@pytest.mark.timeout(600)
def test_a_time_indexed_gate_calibrates_its_profile_and_feeds_fta(tmp_path, adopt_tiny_base):
    """timely_t on the local backend: gamma_B is the profile's scale, the gate file holds the profile, FTA applies."""
    import numpy as np

    config = load_config(
        TINY, [*LOCAL, "rounds=1", "acquisition.rule=timely_t", "gate.quantile=conformal", "gate.alpha=0.3"]
    )
    adopt_tiny_base(tmp_path / "run")
    Campaign(config, tmp_path / "run").run()
    check_campaign(tmp_path / "run", config)
    run = RunDir(tmp_path / "run")
    gate = run.done("gate", 0)
    saved = run.load_gate(0)
    assert saved.profile is not None and np.array_equal(np.round(saved.profile, 6), gate["profile"])
    assert np.all(saved.profile > 0) and saved.profile_gamma_b == gate["gamma_B_t"] and saved.gamma_b == gate["gamma_B"]
    log = read_log(run.threshold_log)
    assert log[0]["kind"] == "reset" and log[0]["gamma_after"] == gate["gamma_B_t"] != gate["gamma_B"]
    assert any(e["kind"] == "feedback" for e in log)  # FTA scales the time-indexed gamma as it does the global one
    assert replay(log)[config.task] == pytest.approx(log[-1]["gamma_after"])
    assert verify_run_dir(tmp_path / "run").ok
