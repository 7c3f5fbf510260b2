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
    assert "- Win: timely beats offline_bc at B = 400 by 16.6 points, p < 0.001 (paired t, 8 seeds)." in text
    assert "- Tie: no difference between timely and offline_bc detectable at B = 400 with 8 seeds" in text
    assert "| Win | timely | 400 | s0 80 / s1 72 / s2 90 / s3 65 / s4 84 / s5 70 / s6 77 / s7 88 |" in text
    assert (tmp_path / "success_vs_effort.png").stat().st_size > 0


def test_rules_identical_on_every_seed_are_not_tested(tmp_path):
    rows = [_row("PickCube-Yaw", s, rule, 100, 0.3 + 0.1 * s) for s in range(3) for rule in ("offline_bc", "timely")]
    text = "\n".join(seed_sections(rows, tmp_path))
    assert "| PickCube-Yaw | 100 | timely | offline_bc | 3 | 0 | – | – | – | identical cells |" in text
    assert "- PickCube-Yaw: timely and offline_bc are the same cells at B = 100 (the gate fires at step 0)." in text
    assert "Identical cells: 3" in text
