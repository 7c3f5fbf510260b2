from scipy import stats

from tdagger_dist.evaluation.seed_report import cells_by_point, effort, identical_cells, seed_sections


def _row(task, seed, rule, budget, success, *, wasted=10, takeovers=3, steps="0 5 9"):
    n = 100
    return {
        "task": task, "seed": seed, "rule": rule, "budget": budget, "part": "sweep", "retained": budget,
        "wasted": wasted, "episodes": 6, "takeovers": takeovers, "takeover_steps": steps,
        "ood_successes": round(success * n), "ood_episodes": n, "success_ood": round(success * n) / n,
        "success_id": 1.0, "tasr": 0.5, "seconds": 1.0 + seed,
    }  # fmt: skip


def test_effort_charges_spent_actions_and_a_switch_per_intervention():
    r = _row("T", 0, "timely", 100, 0.5, wasted=40, takeovers=7)
    assert effort(r) == 100 + 40 + 10 * 7
    assert effort(r, switch_cost=0) == 140


def test_cells_equal_in_every_outcome_but_the_time_are_one_result():
    rows = [
        _row("T", 0, "timely_no_fta", 100, 0.4),
        _row("T", 0, "timely", 100, 0.4),  # same outcome, other time: the same result
        _row("T", 1, "timely_no_fta", 100, 0.4),
        _row("T", 1, "timely", 100, 0.4, steps="0 5 8"),  # one takeover step differs: a result of its own
        _row("T", 0, "fixed_k10", 100, 0.4),  # the timing study is left out
    ]
    assert identical_cells(cells_by_point(rows)) == {("T", 0, "timely", 100): "timely_no_fta"}


def test_the_report_decides_with_a_paired_test_over_seeds(tmp_path):
    gate = [0.80, 0.72, 0.90, 0.65, 0.84, 0.70, 0.77, 0.88]
    bc = [0.60, 0.58, 0.71, 0.55, 0.66, 0.52, 0.61, 0.70]
    rows = [_row("Win", s, "timely", 400, g) for s, g in enumerate(gate)]
    rows += [_row("Win", s, "offline_bc", 400, b) for s, b in enumerate(bc)]
    # a variant where the two rules swap order from seed to seed: no difference detectable
    rows += [_row("Tie", s, "timely", 400, g) for s, g in enumerate(gate)]
    rows += [_row("Tie", s, "offline_bc", 400, g + (0.1 if s % 2 else -0.1)) for s, g in enumerate(gate)]
    text = "\n".join(seed_sections(rows, tmp_path))
    assert (
        "- Win: timely beats offline_bc at B = 400 by 16.6 points, p < 0.001 (paired t, 8 seeds; BH q < 0.001)." in text
    )
    assert "- Tie: no difference between timely and offline_bc detectable at B = 400 with 8 seeds" in text
    assert "| Win | timely | 400 | s0 80 / s1 72 / s2 90 / s3 65 / s4 84 / s5 70 / s6 77 / s7 88 |" in text
    assert (tmp_path / "success_vs_effort.png").stat().st_size > 0
    assert (tmp_path / "paired_differences.png").stat().st_size > 0


def test_rules_identical_on_every_seed_are_not_tested(tmp_path):
    rows = [_row("PickCube-Yaw", s, rule, 100, 0.3 + 0.1 * s) for s in range(3) for rule in ("offline_bc", "timely")]
    rows += [_row("PickCube-Yaw", 0, "timely_t", 100, 0.6)]  # one seed: no test, no interval
    text = "\n".join(seed_sections(rows, tmp_path))
    assert "| PickCube-Yaw | 100 | timely | offline_bc | 3 | 0 | – | – | – | – | identical cells |" in text
    assert "| PickCube-Yaw | 100 | timely_t | offline_bc | 1 | +30.0 | – | – | – | – | one seed: no test |" in text
    assert "- PickCube-Yaw: timely and offline_bc are the same cells at B = 100 (the gate fires at step 0)." in text
    assert "Identical cells: 3" in text


def test_a_win_among_a_variants_comparisons_is_adjusted_by_benjamini_hochberg(tmp_path):
    gate = [0.50, 0.42, 0.60, 0.35, 0.54, 0.40, 0.47, 0.58]
    lead = [0.10, 0.01, 0.08, 0.00, 0.06, -0.02, 0.09, 0.03]  # timely ahead of offline_bc: p = 0.029 alone
    swing = [0.05, -0.04, 0.10, -0.10, 0.02, -0.02, 0.03, -0.03]  # timely against hg_dagger: no difference
    rows = [_row("Weak", s, "timely", 100, g) for s, g in enumerate(gate)]
    rows += [_row("Weak", s, "offline_bc", 100, g - d) for s, (g, d) in enumerate(zip(gate, lead, strict=True))]
    rows += [_row("Weak", s, "hg_dagger", 100, g + w) for s, (g, w) in enumerate(zip(gate, swing, strict=True))]
    text = "\n".join(seed_sections(rows, tmp_path))
    bc = [round(100 * (g - d)) / 100 for g, d in zip(gate, lead, strict=True)]
    hg = [round(100 * (g + w)) / 100 for g, w in zip(gate, swing, strict=True)]
    p_bc, p_hg = stats.ttest_rel(gate, bc).pvalue, stats.ttest_rel(gate, hg).pvalue
    assert p_bc < 0.05 < 2 * p_bc < p_hg  # by hand, m = 2: q of the smaller p is min(2 p_bc, p_hg) = 2 p_bc
    q = f"{2 * p_bc:.3f}"
    row = next(line for line in text.splitlines() if line.startswith("| Weak | 100 | timely | offline_bc | 8 | +4.4 ["))
    lo, hi = (float(x) for x in row.split("[")[1].split("]")[0].split(","))
    assert lo > 0 and round(lo + hi) == round(2 * 4.375)  # p < 0.05: the interval excludes 0, centred on the mean
    assert f"] | {p_bc:.3f} | {q} |" in row
    assert f"| {p_hg:.3f} | {p_hg:.3f} |" in text  # the largest p is its own q
    assert f"timely wins at p < 0.05, not after BH (q = {q}) |" in text
    assert (
        f"- Weak: timely beats offline_bc at B = 100 by 4.4 points, p = {p_bc:.3f} (paired t, 8 seeds; not after BH "
        f"over the variant's comparisons, q = {q})." in text
    )


def test_a_gate_rule_meets_offline_bc_at_equal_effort_or_at_more_and_not_where_bc_spent_less(tmp_path):
    gate, bc100, bc200 = [0.60, 0.72, 0.55, 0.80], [0.30, 0.35, 0.28, 0.41], [0.50, 0.61, 0.52, 0.66]
    cheap = [0.45, 0.50, 0.40, 0.61]
    rows = [_row("T", s, "timely", 100, g, wasted=90, takeovers=5) for s, g in enumerate(gate)]  # effort 240
    rows += [_row("T", s, "offline_bc", 100, v, wasted=10, takeovers=3) for s, v in enumerate(bc100)]  # 140
    rows += [_row("T", s, "offline_bc", 200, v, wasted=10, takeovers=3) for s, v in enumerate(bc200)]  # 240
    rows += [_row("T", s, "timely_t", 200, g, wasted=300, takeovers=9) for s, g in enumerate(gate)]  # 590: none
    rows += [_row("T", s, "timely_no_fta", 50, v, wasted=20, takeovers=1) for s, v in enumerate(cheap)]  # 80
    text = "\n".join(seed_sections(rows, tmp_path))
    matched = text.split("### At matched effort")[1]
    p = stats.ttest_rel(gate, bc200).pvalue
    assert "| T | timely | 100 | 240 | 200 | 240 | within 10 % | 4 | +9.5 [" in matched and f"| {p:.3f} |" in matched
    # 80 has no Offline BC cell within 10 %: the cheapest that spent more (140, 75 % more) is its comparator
    p_cheap = stats.ttest_rel(cheap, bc100).pvalue
    assert "| T | timely_no_fta | 50 | 80 | 100 | 140 | Offline BC 75 % more | 4 | +15.5 [" in matched
    assert f"| {p_cheap:.3f} |" in matched
    assert "| T | timely_t |" not in matched  # 590: every Offline BC cell spent less, none within 10 %
