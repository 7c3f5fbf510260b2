"""The campaign report on a synthetic run directory: table numbers, plots, torn and corrupt phase lines, reruns."""

import json
import shutil

import numpy as np
import pytest

from tdagger_dist.actors.threshold_server import LOG_NAME, ThresholdServer
from tdagger_dist.core.episode import Episode, EpisodeId
from tdagger_dist.core.fta import TimingFeedback
from tdagger_dist.evaluation.report import PHASES_NAME, read_phases, write_report
from tdagger_dist.storage import EpisodeStore

pytestmark = pytest.mark.xdist_group("test_report")  # one xdist worker: module fixtures built once

TASK = "StackCube-Green"
OBS_DIM, ACT_DIM, STATE_DIM = 3, 2, 2
LENGTH, DELTA = 40, 5
ADVANCE, POSTPONE = TimingFeedback(1, True, False), TimingFeedback(-1, False, True)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PLOTS = ("gamma", "scores", "budget", "success")


def _correction(rnd, seq, *, takeover, gamma, success=True):
    """A correction of LENGTH steps: the policy until ``takeover`` (a query every DELTA steps), then the expert."""
    expert = np.arange(LENGTH) >= takeover
    score = np.full(LENGTH, np.nan, dtype=np.float32)
    queries = np.arange(0, takeover + 1, DELTA)
    score[queries] = np.linspace(0.2 * gamma, 0.9 * gamma, queries.size)
    score[takeover] = 1.5 * gamma  # the score that fired, stamped on the first expert row
    return Episode.from_arrays(
        episode_id=EpisodeId("camp", rnd, 0, 0, seq),
        source="correction",
        task=TASK,
        condition="ood",
        seed=seq,
        obs=np.zeros((LENGTH, OBS_DIM)),
        action=np.zeros((LENGTH, ACT_DIM)),
        expert=expert,
        gate_score=score,
        phase=np.full(LENGTH, -1),
        env_state=np.zeros((LENGTH, STATE_DIM)),
        takeover_step=takeover,
        policy_version=rnd,
        success=success,
        threshold=gamma,
        threshold_version=0,
    )


# Round 0 (budget 100, each takeover at 20 spends 20): failed, 4 committed, one of 30 truncated to 20.
# Round 1 (each takeover at 15 spends 25): 4 committed fill B; a 5th is rejected as budget_full.
ROUND_EPISODES = {
    0: [(20, False), (20, True), (20, True), (20, True), (20, True), (10, True)],
    1: [(15, True), (15, True), (15, True), (15, True), (15, True)],
}
GAMMA_B = {0: 2.0, 1: 1.5}
CUES = {0: [ADVANCE, ADVANCE, POSTPONE, ADVANCE, ADVANCE, ADVANCE], 1: [POSTPONE, POSTPONE, ADVANCE, POSTPONE, ADVANCE]}
GATE = {"rank": 2, "alpha": 0.05}
# Round 0 calibrated FTA's tolerance on ID-demo blocks; round 1 used a fixed one (no distances recorded).
AGREEMENT = {
    0: {"fta_tolerance": 0.25, "agreement": {"blocks": 80, "median": 0.12, "q90": 0.25, "below_0.05": 0.1}},
    1: {"fta_tolerance": 0.05},
}
SUCCESS = {None: {"id": 0.98, "ood": 0.4}, 0: {"id": 1.0, "ood": 0.7}, 1: {"id": 1.0, "ood": 0.9}}


def _phase(kind, rnd, **fields):
    return {"phase": kind, "round": rnd, **fields}


def _base_phases():
    return [
        _phase("demos", None, episodes=150, steps=4751, seconds=40.1),
        _phase("base", None, policy_version=0, train_steps=1500, final_loss=0.12, seconds=100.0),
        _phase("evaluate", None, policy_version=0, success=SUCCESS[None], episodes=30, extra_key="ignored"),
    ]


def _write_phases(run_dir, phases):
    stamped = [{**p, "at": f"2025-01-01T00:{i:02d}:00+00:00"} for i, p in enumerate(phases)]
    (run_dir / PHASES_NAME).write_text("".join(json.dumps(p) + "\n" for p in stamped))


def _build_run(run_dir, *, rounds=(0, 1)):
    """Phases, threshold log and store of a campaign that completed ``rounds``; returns the phase entries."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(f"name: camp\ntask: {TASK}\nrounds: 2\nseed: 0\n")
    server = ThresholdServer(run_dir, beta=0.05)
    store = EpisodeStore.create(run_dir / "store", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    phases = _base_phases()
    for rnd in rounds:
        server.reset(TASK, GAMMA_B[rnd], round=rnd)
        phases.append(
            _phase(
                "gate",
                rnd,
                gamma_B=GAMMA_B[rnd],
                calibration_successes=29,
                calibration_rollouts=30,
                **GATE,
                **AGREEMENT[rnd],
            )
        )
        store.set_round_budget(rnd, 100)
        for seq, ((takeover, success), fb) in enumerate(zip(ROUND_EPISODES[rnd], CUES[rnd], strict=True)):
            gamma = server.get(TASK).gamma
            store.commit(_correction(rnd, seq, takeover=takeover, gamma=gamma, success=success))
            server.report(TASK, round=rnd, actor_id=0, episode_id=f"camp/r{rnd}/a0/i0/e{seq}", feedback=fb)
        n = len(ROUND_EPISODES[rnd])
        ledger = store.ledger(rnd).summary()
        collect = {"ledger": ledger, "episodes": n, "takeovers": n, "env_steps": n * LENGTH, "seconds": 3.5}
        phases.append(_phase("collect", rnd, **collect, gamma_final=server.get(TASK).gamma))
        phases.append(_phase("finetune", rnd, policy_version=rnd + 1, train_steps=50, final_loss=0.1, seconds=9.0))
        phases.append(_phase("evaluate", rnd, policy_version=rnd + 1, success=SUCCESS[rnd], episodes=30))
    store.close()
    _write_phases(run_dir, phases)
    return phases


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A two-round run directory with its report written once (tests that only read it share it)."""
    run_dir = tmp_path_factory.mktemp("template") / "run"
    _build_run(run_dir)
    write_report(run_dir)
    return run_dir


@pytest.fixture
def report_text(template):
    return (template / "report.md").read_text()


@pytest.fixture
def run_dir(template, tmp_path):
    """A private copy of the template (its report included) for tests that change or rewrite it."""
    return shutil.copytree(template, tmp_path / "run")


def _section(text, title):
    return text.split(f"## {title}\n")[1].split("\n## ")[0]


def _row(text, first_cell):
    """The cells of the one row of the Rounds table whose first cell is ``first_cell``."""
    rows = [line for line in _section(text, "Rounds").splitlines() if line.startswith(f"| {first_cell} |")]
    assert len(rows) == 1, f"expected one table row starting with {first_cell!r}, got {rows}"
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def test_table_has_the_numbers_of_each_round(report_text):
    text = report_text
    assert text.startswith("# Campaign report: camp\n")
    assert f"- task: `{TASK}`" in text and "- rounds completed (evaluated): 2 of 2" in text
    base = _row(text, "base")
    assert base == ["base", "0", *["—"] * 7, "98.0%", "40.0%"]
    r0 = _row(text, "0")
    gamma0 = 2.0 * np.exp(-0.05 * 4)  # cues of round 0 sum to +4
    assert r0[:6] == ["0", "1", "2", f"{gamma0:.4g}", "6", "6"]
    # 20 of round 0's 100 retained actions are the cut suffix of e5 (30 spent: the first 20 retained).
    assert r0[6:] == ["100 / 100 (truncated 20)", "130", "30 (failed 20, truncated_tail 10)", "100.0%", "70.0%"]
    r1 = _row(text, "1")
    gamma1 = 1.5 * np.exp(-0.05 * -1)  # cues of round 1 sum to -1
    assert r1 == [
        "1",
        "2",
        "1.5",
        f"{gamma1:.4g}",
        "5",
        "5",
        "100 / 100",
        "125",
        "25 (budget_full 25)",
        "100.0%",
        "90.0%",
    ]


def test_feedback_counts_and_score_traces_of_the_last_round(report_text):
    fb0, fb1 = _section(report_text, "FTA feedback").splitlines()[3:5]
    assert fb0 == f"| 0 | 6 | 5 | 1 | 0 | 2 | {2.0 * np.exp(-0.05 * 4):.4g} |"
    assert fb1 == f"| 1 | 5 | 2 | 3 | 0 | 1.5 | {1.5 * np.exp(0.05):.4g} |"
    # Round 1's committed corrections are e0..e3 (e4 was rejected: no data); all four are drawn.
    shown = [line for line in report_text.splitlines() if line.startswith("| `camp/")]
    assert [line.split("`")[1] for line in shown] == [f"camp/r1/a0/i0/e{i}" for i in range(4)]
    gamma_e0 = 1.5  # read right after the reset
    assert shown[0] == f"| `camp/r1/a0/i0/e0` | {gamma_e0:.4g} | 15 | {1.5 * gamma_e0:.4g} |"


def test_agreement_tolerance_per_round_with_the_id_distances_and_agreements_at_takeover(report_text):
    rows = _section(report_text, "FTA feedback").split("### Agreement tolerance")[1].strip().splitlines()[2:]
    u0 = sum(c == POSTPONE for c in CUES[0])  # the fixture's feedback has u = True exactly on postpones
    u1 = sum(c == POSTPONE for c in CUES[1])
    assert rows == [f"| 0 | 0.25 | 80 | 0.12 | 0.25 | 10.0% | {u0} / 6 |", f"| 1 | 0.05 | — | — | — | — | {u1} / 5 |"]


def test_all_four_plots_are_valid_pngs_linked_from_the_report(template, report_text):
    for name in PLOTS:
        data = (template / "plots" / f"{name}.png").read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 1000, name
        assert f"](plots/{name}.png)" in report_text
    assert "No data yet" not in report_text
    assert not list((template / "plots").glob("*.tmp")) and not (template / "report.md.tmp").exists()


def test_phase_log_copies_times_and_details(report_text):
    log = _section(report_text, "Phase log").splitlines()
    assert log[3] == "| 0 | demos | — | 2025-01-01T00:00:00+00:00 | 40.1 | 150 episodes, 4751 steps |"
    assert log[6] == (
        "| 3 | gate | 0 | 2025-01-01T00:03:00+00:00 | — | "
        "γ_B 2 from 29/30 successful calibration rollouts, rank 2, α 0.05 |"
    )
    assert len(log) == 3 + 3 + 2 * 4


def test_rerun_gives_identical_markdown(run_dir, report_text):
    assert write_report(run_dir).read_text() == report_text  # the template's was the first run


def test_an_invalid_last_line_with_its_newline_is_corruption_not_a_torn_write(template, tmp_path):
    run_dir = _phases_only(template, tmp_path)
    with (run_dir / PHASES_NAME).open("a") as f:
        f.write('{"phase": "gate", "round": 2, "gamma_\n')
    with pytest.raises(ValueError, match="line 12 is not valid JSON"):
        read_phases(run_dir / PHASES_NAME)


def _phases_only(template, tmp_path, n_phases=None):
    """A run directory holding the template's config and its first ``n_phases`` phases (no log, no store)."""
    run_dir = tmp_path / "phases_only"
    run_dir.mkdir()
    shutil.copy(template / "config.yaml", run_dir)
    lines = (template / PHASES_NAME).read_text().splitlines(keepends=True)
    (run_dir / PHASES_NAME).write_text("".join(lines[:n_phases]))
    return run_dir


def test_torn_last_phase_line_is_ignored(template, tmp_path):
    run_dir = _phases_only(template, tmp_path)
    before = read_phases(run_dir / PHASES_NAME)
    assert len(before) == 3 + 2 * 4
    expected = write_report(run_dir).read_text()
    with (run_dir / PHASES_NAME).open("a") as f:
        f.write('{"phase": "gate", "round": 2, "gamma_')  # killed mid-write
    assert read_phases(run_dir / PHASES_NAME) == before
    assert write_report(run_dir).read_text() == expected


@pytest.mark.parametrize(
    ("bad_line", "match"),
    [
        ("not json", "line 3 is not valid JSON"),
        ("[1, 2]", "line 3 is a JSON list, not an object"),
        ('{"round": 0}', "line 3 has phase=None"),
        ('{"phase": "gate", "round": -1}', r"line 3 has round=-1"),
    ],
)
def test_invalid_middle_phase_line_raises_naming_the_file_and_line(run_dir, bad_line, match):
    lines = (run_dir / PHASES_NAME).read_text().splitlines(keepends=True)
    lines.insert(2, bad_line + "\n")
    (run_dir / PHASES_NAME).write_text("".join(lines))
    with pytest.raises(ValueError, match=match) as err:
        read_phases(run_dir / PHASES_NAME)
    assert PHASES_NAME in str(err.value)
    with pytest.raises(ValueError, match=match):
        write_report(run_dir)


def test_base_only_run_says_no_collection_yet_and_skips_the_round_plots(tmp_path):
    run_dir = tmp_path / "base_only"
    (run_dir / "plots").mkdir(parents=True)
    (run_dir / "plots" / "gamma.png").write_bytes(PNG_MAGIC)  # stale, from an earlier report
    _write_phases(run_dir, _base_phases())
    text = write_report(run_dir).read_text()
    assert text.startswith("# Campaign report: base_only\n")  # no config: the directory names it
    assert "No collection round yet." in text and "No threshold log yet." in text
    assert _row(text, "base")[-2:] == ["98.0%", "40.0%"]
    assert text.count("_No data yet_") == 3
    assert sorted(p.name for p in (run_dir / "plots").iterdir()) == ["success.png"]
    assert "](plots/success.png)" in text


def test_incomplete_round_shows_what_exists(template, tmp_path):
    run_dir = _phases_only(template, tmp_path, n_phases=3 + 4 + 2)  # round 1 has only its gate and collect
    text = write_report(run_dir).read_text()
    gamma1 = f"{1.5 * np.exp(0.05):.4g}"  # no finetune or evaluate yet: no policy version, no success
    assert _row(text, "1") == ["1", "—", "1.5", gamma1, "5", "5", "100 / 100", "125", "25 (budget_full 25)", "—", "—"]
    assert "- rounds completed (evaluated): 1 of 2" in text
    assert (run_dir / "plots" / "budget.png").read_bytes()[:8] == PNG_MAGIC
    assert text.count("_No data yet_") == 2  # gamma and scores: no log, no store


def test_a_ledger_older_than_retained_truncated_shows_a_dash(template, tmp_path):
    run_dir = _phases_only(template, tmp_path)
    phases = read_phases(run_dir / PHASES_NAME)
    for phase in phases:
        if phase["phase"] == "collect":
            del phase["ledger"]["retained_truncated"], phase["ledger"]["retained_complete"]
    (run_dir / PHASES_NAME).write_text("".join(json.dumps(p) + "\n" for p in phases))
    text = write_report(run_dir).read_text()
    assert _row(text, "0")[6] == "100 / 100 (truncated —)"
    assert _row(text, "1")[6] == "100 / 100 (truncated —)"


def test_empty_run_dir_and_bad_arguments(tmp_path):
    assert read_phases(tmp_path / "absent.jsonl") == []
    text = write_report(tmp_path).read_text()
    assert text.count("No phase completed yet.") == 2 and text.count("_No data yet_") == 4
    with pytest.raises(ValueError, match="is not a directory"):
        write_report(tmp_path / "missing")
    (tmp_path / LOG_NAME).write_text("")  # an empty log is no data, not an error
    assert write_report(tmp_path).read_text() == text


def test_a_round_that_ended_short_of_its_budget_says_so():
    from tdagger_dist.evaluation.report import _round_row

    ledger = {"retained": 250, "budget": 1000, "retained_truncated": 0, "spent": 410, "wasted": 160}
    row = _round_row(1, {"collect": {"ledger": ledger, "filled": False, "max_episodes": 400}})
    assert "| 250 / 1000 (short: ended at 400 episodes) |" in row
    assert "short" not in _round_row(1, {"collect": {"ledger": ledger, "filled": True}})


def test_the_report_command_rebuilds_a_campaign_report_and_refuses_a_bench_flag_on_it(run_dir, report_text, capsys):
    from tdagger_dist.cli import main

    (run_dir / "report.md").unlink()
    assert main(["report", str(run_dir)]) == 0
    assert (run_dir / "report.md").read_text() == report_text
    assert main(["report", str(run_dir), "--switch-cost", "5"]) == 2
    assert "--switch-cost is a bench report's" in capsys.readouterr().err
