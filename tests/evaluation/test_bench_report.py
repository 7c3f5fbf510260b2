"""The bench report from a hand-made acquisition.csv: pooled intervals, curve areas, every section."""

import csv
import math

import numpy as np
import pytest

from tdagger_dist.campaign.bench import FIELDS
from tdagger_dist.evaluation.bench_report import curve_area, pooled, write_bench_report


def test_curve_area_is_the_mean_success_over_log2_budget():
    # log2 B = 5.64, 6.64, 7.64: two unit steps; trapezoids (0.2+0.4)/2 + (0.4+1.0)/2 = 1.0 over a range of 2
    assert curve_area([50, 100, 200], [0.2, 0.4, 1.0]) == pytest.approx(0.5)
    assert curve_area([100], [0.7]) == 0.7


def test_pooled_success_sums_seeds_and_gives_a_wilson_interval():
    s, lo, hi, n = pooled([{"ood_successes": 30, "ood_episodes": 100}, {"ood_successes": 50, "ood_episodes": 100}])
    assert (s, n) == (0.4, 2)
    # Wilson by hand, p = 0.4, n = 200, z = 1.96: centre 0.40189, half-width 0.06728
    assert lo == pytest.approx(0.3346, abs=1e-3) and hi == pytest.approx(0.4692, abs=1e-3)


def _row(task, rule, budget, part, k, steps="3 4", seed=0):
    row = dict.fromkeys(FIELDS, "")
    row.update(task=task, kind="static", seed=seed, rule=rule, budget=budget, part=part, retained=budget, wasted=1,
               episodes=5, takeovers=2, mean_takeover_step=3.5 if steps else "", success_ood=k / 10,
               ood_successes=k, ood_episodes=10, ci_low=0, ci_high=1, success_id=1.0, base_success_ood=0.1,
               filled=True, seconds=1.0, takeover_steps=steps)  # fmt: skip
    return row


def _write(root, rows, table=None):
    """A bench run dir's ``results/acquisition.csv`` (and ``table.json`` when given) from hand-made rows."""
    (root / "results").mkdir()
    if table is not None:
        (root / "results" / "table.json").write_text(table)
    with (root / "results" / "acquisition.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)


def test_report_has_every_section_and_the_pooled_numbers(tmp_path):
    rows = [
        _row("T", r, b, "sweep", k)
        for r, k0 in (("offline_bc", 2), ("timely", 4))
        for b, k in ((50, k0), (100, k0 + 2))
    ]
    rows += [_row("T", "timely_no_fta", b, "sweep", 3, steps="0 0") for b in (50, 100)]
    rows += [_row("T", f"fixed_k{k}", 100, "timing", k // 10 + 1) for k in (0, 10, 20)]
    rows += [_row("U", "timely", 100, "table", 7), _row("U", "offline_bc", 100, "table", 1, steps="0")]
    _write(tmp_path, rows, '{"budget": 100, "tasks": ["T", "U"]}')
    text = write_bench_report(tmp_path).read_text()
    assert "## Table I (B = 100" in text
    assert "| U | 10 | 10 [" in text  # base 10 %, offline_bc 1/10
    assert "| T | 10 | 40 [" in text  # a sweep task's Table I row is its sweep cells at the Table I budget
    assert "| T | timely | 40 [" in text and "60 [" in text
    area = 100 * np.mean([0.4, 0.6])  # two budgets one log2 unit apart
    assert f"| {area:.1f} |" in text
    assert "## Timing study (fixed takeover step k, B = 100)" in text
    assert "## FTA ablation" in text and "## Takeover step per rule" in text
    for png in ("success_vs_budget.png", "timing.png", "takeover_steps.png"):
        assert (tmp_path / "results" / png).stat().st_size > 1000
    assert math.isclose(pooled([{"ood_successes": 6, "ood_episodes": 10}])[0], 0.6)


def test_report_without_results_says_so(tmp_path):
    with pytest.raises(ValueError, match="no finished cell"):
        write_bench_report(tmp_path)


def test_timing_study_takes_offline_bc_as_k0_and_marks_missing_points(tmp_path):
    rows = [_row("T", "offline_bc", 100, "sweep", 2, steps="0"), _row("T", "fixed_k20", 100, "timing", 6)]
    rows += [_row("V", "fixed_k10", 100, "timing", 5), _row("V", "fixed_k20", 100, "timing", 7)]
    _write(tmp_path, rows)
    text = write_bench_report(tmp_path).read_text()
    assert "k = 0 is the Offline-BC cell" in text
    assert "| task | k=0 | k=10 | k=20 |" in text
    assert "| T | 20 [6, 51] (n=1) | – | 60 [" in text  # no k=10 cell on T
    assert "| V | – | 50 [" in text  # V has no Offline-BC cell


def test_claims_section_counts_wins_areas_timing_and_fta_shifts(tmp_path):
    rows = [_row("T", "offline_bc", b, "sweep", k, steps="0") for b, k in ((50, 1), (100, 2))]
    rows += [_row("T", "timely", b, "sweep", k) for b, k in ((50, 9), (100, 10))]
    rows += [_row("T", "timely_no_fta", b, "sweep", 5) for b in (50, 100)]
    for row in rows:
        row["ood_episodes"], row["ood_successes"] = 100, 10 * int(row["ood_successes"])
    rows[-1]["mean_takeover_step"] = rows[-2]["mean_takeover_step"] = 1.0  # gate alone earlier than timely's 3.5
    rows += [_row("T", "fixed_k10", 100, "timing", 6), _row("T", "fixed_k20", 100, "timing", 4)]
    _write(tmp_path, rows, '{"budget": 100, "tasks": ["T"]}')
    text = write_bench_report(tmp_path).read_text().split("## The paper's claims on these numbers")[1]
    assert "above offline_bc at B = 100: on 1 of 1 tasks, with intervals that do not overlap on 1 (T)" in text
    assert "hg_dagger" not in text  # no HG-DAgger cells: no claim made about it
    assert "Largest area under success-vs-budget on T: timely (95.0)" in text
    assert "best fixed takeover step k = 10 (k=0: 20, k=10: 60, k=20: 40)" in text
    assert "on 2 of 2 (task, budget) points; mean shift +2.5 steps" in text


def test_points_with_several_seeds_show_the_seed_spread_and_paired_wins(tmp_path):
    # seeds 0, 1, 2: timely 6/10, 8/10, 4/10 against offline_bc 5/10, 5/10, 5/10 -> higher on 2 of 3 seeds
    rows = [_row("T", "timely", 100, "table", k, seed=s) for s, k in enumerate((6, 8, 4))]
    rows += [_row("T", "offline_bc", 100, "table", 5, steps="0", seed=s) for s in range(3)]
    _write(tmp_path, rows, '{"budget": 100, "tasks": ["T"]}')
    text = write_bench_report(tmp_path).read_text()
    sd = 100 * np.std([0.6, 0.8, 0.4], ddof=1)  # 20 points
    assert "60 [" in text and f"] sd {sd:.0f} (n=3)" in text
    assert "] sd 0 (n=3)" in text  # the same success on every seed
    assert "higher on 2 of 3 (task, seed) pairs" in text


def test_a_single_seed_shows_no_spread(tmp_path):
    _write(tmp_path, [_row("T", "timely", 100, "table", 6)], '{"budget": 100, "tasks": ["T"]}')
    text = write_bench_report(tmp_path).read_text()
    assert "60 [" in text and " sd " not in text.split("## Table I")[1]


def test_detection_and_tasr_sections_from_hand_made_tables(tmp_path):
    from tdagger_dist.campaign.quality import CURVE_FIELDS
    from tdagger_dist.evaluation.detect import DETECTION_FIELDS, SCORE_FIELDS

    # three rules on one setting: TASR order equals success order -> Spearman rho = 1
    rows = [_row("T", r, 100, "table", k) for r, k in (("offline_bc", 2), ("hg_dagger", 5), ("timely", 8))]
    for row, tasr in zip(rows, (0.1, 0.3, 0.6), strict=True):
        row["tasr"], row["tasr_tolerance"] = tasr, 1.0
    _write(tmp_path, rows, '{"budget": 100, "tasks": ["T"]}')
    det = [
        {"task": "T", "seed": s, "monitor": m, "kind": k, "window": 6, "auprc": a, "auroc": 0.5, "chance": 0.4}
        for s in (0, 1)
        for m, k, a in (("bridge_pca", "monitor", 0.9 + 0.02 * s), ("acc", "monitor", 0.5), ("length_only",
                        "reference", 0.45), ("is_ood", "reference", 0.8))
    ]  # fmt: skip
    det.append({"task": "T", "seed": 1, "monitor": "stac", "kind": "skipped", "window": 6, "note": "no samples"})
    det.append({"task": "T", "seed": 0, "monitor": "gate_bridge_pca", "kind": "gate", "window": 6, "auprc": 0.7,
                "auroc": 0.6, "chance": 0.4, "threshold": 3.0, "id_false_alarms": 0.1, "onset_rollouts": 5,
                "detected_after_onset": 4, "mean_delay": 6.0, "false_alarms_before_onset": 0.2})  # fmt: skip
    for name, fields, table in (
        ("detection.csv", DETECTION_FIELDS, det),
        ("auprc_vs_window.csv", CURVE_FIELDS, [{"task": "T", "seed": 0, "monitor": "acc", "window": w,
                                                 "auprc": 0.5} for w in (1, 2, 3)]),
        ("scores.csv", SCORE_FIELDS, [{"task": "T", "seed": 0, "rollout": f"r{i}", "success": i % 2 == 0,
                                       "monitor": "acc", "score": i} for i in range(6)]),
    ):  # fmt: skip
        with (tmp_path / "results" / name).open("w", newline="") as f:
            w = csv.DictWriter(f, fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(table)
    text = write_bench_report(tmp_path).read_text()
    assert "| bridge_pca | 0.91 [0.90, 0.92] |" in text and "| length_only | 0.45 [0.45, 0.45] |" in text
    assert "- T: Bridge-PCA AUPRC 0.91 (>= 0.9), best or tied; reference rows length_only 0.45, is_ood 0.80." in text
    assert "- skipped on T s1: stac (no samples)" in text
    assert "| T | gate_bridge_pca | 0.10 | 5 | 4 | 6.00 | 0.20 |" in text and "| gate_bridge_pca | 0.70 [" in text
    assert (tmp_path / "results" / "auprc_vs_window.png").stat().st_size > 1000
    assert (tmp_path / "results" / "pr_curves.png").stat().st_size > 1000
    assert "| timely | 1 | 0.600 |" in text
    assert "| T | 0 | 100 | 3 | 1.00 |" in text and "positively rank-correlated with success in 1 of 1" in text
    assert "anchored at the trigger stage" not in text  # no onset columns: no section
    for s in (0, 1):  # the anchored window's columns on bridge_pca: the section appears, with the seeds' means
        det[s * 4].update(auprc_onset=0.8 + 0.1 * s, auroc_onset=0.9, n_onset=20 + s)
    with (tmp_path / "results" / "detection.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, DETECTION_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(det)
    text = write_bench_report(tmp_path).read_text()
    assert "the window anchored at the trigger stage" in text and "| bridge_pca | 0.91 | 0.85 | 0.90 | 20 |" in text


def _cell_store(path, gamma, takeovers):
    """A cell's store holding one committed correction per takeover step (a gate query every 5 steps before it)."""
    from tdagger_dist.core.episode import Episode, EpisodeId
    from tdagger_dist.storage import EpisodeStore

    with EpisodeStore.create(path, obs_dim=3, act_dim=2, state_dim=2) as store:
        store.set_round_budget(0, 1000)
        for seq, takeover in enumerate(takeovers):
            score = np.full(40, np.nan, dtype=np.float32)
            score[0 : takeover + 1 : 5] = np.linspace(0.1, 1.2, takeover // 5 + 1) * gamma  # fired at the takeover
            store.commit(
                Episode.from_arrays(
                    episode_id=EpisodeId("bench-cell", 0, 0, 0, seq), source="correction", task="T",
                    condition="ood", seed=seq, obs=np.zeros((40, 3)), action=np.zeros((40, 2)),
                    expert=np.arange(40) >= takeover, gate_score=score, phase=np.full(40, -1),
                    env_state=np.zeros((40, 2)), takeover_step=takeover, policy_version=0, success=True,
                    threshold=gamma, threshold_version=0,
                )
            )  # fmt: skip


def test_score_traces_are_kept_and_drawn_again_once_the_cells_stores_are_gone(tmp_path):
    """A report over cells restored from an archive (no stores) draws the traces the CSV kept, not none."""
    import shutil

    from tdagger_dist.evaluation.bench_report import TRACES_CSV, read_traces

    rows = [_row("T", r, b, "sweep", 5, seed=s) for r in ("offline_bc", "timely") for b in (50, 100) for s in (0, 1)]
    _write(tmp_path, rows)
    cells = tmp_path / "cells" / "T"
    _cell_store(cells / "s0" / "timely" / "B100" / "store", 2.0, (10, 20))  # the pick: largest B, lowest seed
    _cell_store(cells / "s1" / "timely" / "B100" / "store", 3.0, (15,))
    first = write_bench_report(tmp_path).read_text()
    assert "Committed corrections of T: timely, B = 100, seed 0" in first
    kept = read_traces(tmp_path / "results" / TRACES_CSV)
    assert list(kept) == [("T", 0, "timely", 100)]  # only the cell drawn
    traces = kept[("T", 0, "timely", 100)]
    assert [t.takeover_step for t in traces] == [10, 20] and [t.threshold for t in traces] == [2.0, 2.0]
    np.testing.assert_array_equal(traces[1].steps, [0, 5, 10, 15, 20])
    np.testing.assert_allclose(traces[1].scores, np.linspace(0.1, 1.2, 5) * 2.0, rtol=1e-6)

    shutil.rmtree(tmp_path / "cells" / "T" / "s0")  # the drawn cell's store is gone, another's is not
    (tmp_path / "results" / "score_traces_T.png").unlink()
    assert write_bench_report(tmp_path).read_text() == first  # the same cell, from the kept traces
    assert (tmp_path / "results" / "score_traces_T.png").stat().st_size > 1000
    assert list(read_traces(tmp_path / "results" / TRACES_CSV)) == [("T", 0, "timely", 100)]

    (tmp_path / "results" / TRACES_CSV).unlink()  # neither store nor kept traces: the cell that has its store
    assert "Committed corrections of T: timely, B = 100, seed 1" in write_bench_report(tmp_path).read_text()
    shutil.rmtree(tmp_path / "cells")
    (tmp_path / "results" / TRACES_CSV).unlink()
    assert "## Gate score traces" not in write_bench_report(tmp_path).read_text()


def test_a_trace_without_gamma_round_trips_through_the_csv(tmp_path):
    from tdagger_dist.evaluation.bench_report import read_traces, write_traces
    from tdagger_dist.evaluation.report import _ScoreTrace

    trace = _ScoreTrace("k/e0", 2, np.array([0, 5]), np.array([0.25, 1.5], dtype=np.float32), None, 5)
    write_traces(tmp_path / "t.csv", {("T", 1, "timely", 400): [trace]})
    (back,) = read_traces(tmp_path / "t.csv")[("T", 1, "timely", 400)]
    assert (back.key, back.round, back.threshold, back.takeover_step) == ("k/e0", 2, None, 5)
    np.testing.assert_array_equal(back.steps, trace.steps)
    np.testing.assert_array_equal(back.scores, trace.scores)


def test_the_report_command_rebuilds_a_bench_report_with_the_benchs_switch_cost(tmp_path, capsys):
    from tdagger_dist.cli import main

    rows = [_row("T", r, 100, "sweep", k, seed=s) for s in range(3) for r, k in (("offline_bc", 2 + s), ("timely", 5))]
    _write(tmp_path, rows)
    (tmp_path / "bench.yaml").write_text("name: b\nswitch_cost: 0.0\n")
    assert main(["report", str(tmp_path)]) == 0
    text = (tmp_path / "results" / "results.md").read_text()
    assert "c = 0 actions per intervention" in text  # the bench's cost, not the default 10
    assert "| T | 100 | timely | offline_bc | 3 |" in text and "q (BH)" in text
    assert main(["report", str(tmp_path), "--switch-cost", "5"]) == 0
    assert "c = 5 actions per intervention" in (tmp_path / "results" / "results.md").read_text()
    assert main(["report", str(tmp_path), "--switch-cost", "-1"]) == 2
    assert "--switch-cost=-1.0 must be >= 0" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "none")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "holds neither a bench's results" in capsys.readouterr().err
    assert not (tmp_path / "empty" / "report.md").exists()
