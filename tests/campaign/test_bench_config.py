"""The bench's grid, its config errors, the fine-tune scaling and the Table I budget (no simulator)."""

import pytest
import yaml

from tdagger_dist.campaign.bench import DEFAULT_RULES, Bench, Cell, FinetuneScaling, cell_config, load_bench_config


def test_default_grid_is_the_sweep_the_timing_study_and_the_table():
    config = load_bench_config("configs/bench.yaml")
    bench = Bench(config, "/nonexistent")
    sweep = bench.sweep_cells()
    assert len(sweep) == 3 * 3 * len(DEFAULT_RULES) * 2 + 3 * 3 * 3
    assert {c.budget for c in sweep if c.part == "timing"} == {400}
    assert len(bench.table_cells(400)) == 3 * 3 * len(DEFAULT_RULES)
    assert bench.planned() == len(sweep) == 135  # the table point is the sweep's B = 400 cells
    first = sweep[: len(DEFAULT_RULES) * 2 + 3]  # setting by setting: its sweep cells, then its timing cells
    assert {(c.task, c.seed) for c in first} == {("StackCube-Green", 0)}
    assert [c.part for c in first][-3:] == ["timing"] * 3


def test_full_grid_extends_the_default_one(tmp_path):
    default, full = load_bench_config("configs/bench.yaml"), load_bench_config("configs/bench_full.yaml")
    Bench(default, tmp_path).save_config()
    Bench(full, tmp_path).save_config()  # the same cells where they overlap: one run dir grows into the other
    bench = Bench(full, tmp_path)
    assert len(bench.table_cells(100)) == 11 * 3 * len(DEFAULT_RULES)
    full_keys = {c.key for c in [*bench.sweep_cells(), *bench.table_cells(400)]}
    assert {c.key for c in Bench(default, tmp_path).sweep_cells()} <= full_keys  # every default cell is reused


def test_every_default_rule_builds_a_valid_one_round_campaign():
    config = load_bench_config("configs/bench.yaml")
    bench = Bench(config, "/nonexistent")
    for cell in bench.sweep_cells()[:: len(config.budgets)]:
        c = cell_config(config, cell)
        assert c.rounds == 1 and c.collection.budget == cell.budget and c.wandb.mode == "disabled"
        assert c.finetune.steps == config.finetune.steps(cell.budget)
    assert cell_config(config, bench.sweep_cells()[-1]).acquisition.rule == "fixed_step"


def test_finetune_steps_scale_with_the_budget_within_bounds():
    s = FinetuneScaling(steps_per_action=2.5, min_steps=250, max_steps=1000)
    assert [s.steps(b) for b in (50, 100, 200, 400, 1000)] == [250, 250, 500, 1000, 1000]


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("budgets=[0,100]", r"budgets=\[0, 100\] must be positive"),
        ("timing_steps=[-1]", r"timing_steps=\[-1\]"),
        ("sweep_tasks=[Nope]", r"unknown task 'Nope'"),
        ("seeds=[]", r"seeds"),
        ("rules={fixed_k3: {}}", r"'fixed_k\*' are the timing study's"),
        ("rules={mine: {acquisition: {rule: offline_bc}}}", r"(?s)bench rule 'mine' .* does not use FTA"),
        ("campaign.nope=1", r"(?s)bench rule .*\bnope"),
        ("colour=red", r"colour"),
    ],
)
def test_bad_bench_configs_are_refused_with_the_value(override, match):
    with pytest.raises(ValueError, match=match):
        load_bench_config(None, [override])


def test_table_budget_is_the_largest_sweep_budget_with_no_rule_above_the_threshold():
    config = load_bench_config(None, ["budgets=[50,100,200,400]", "rules={a: {}, b: {}}"])
    bench = Bench(config, "/nonexistent")
    success = {("a", 50): 0.2, ("b", 50): 0.3, ("a", 100): 0.5, ("b", 100): 0.9, ("a", 200): 0.6, ("b", 200): 0.95}
    success |= {("a", 400): 0.8, ("b", 400): 0.85}  # not monotone: 400 is under the threshold again
    rows = [{"rule": r, "budget": b, "success_ood": s, "part": "sweep"} for (r, b), s in success.items()]
    assert bench.table_budget(rows) == 400
    rows = [r for r in rows if r["budget"] != 400]
    assert bench.table_budget(rows) == 100  # 0.9 is not *above* 0.9; 200 has b at 0.95
    fixed = Bench(load_bench_config(None, ["table_budget=123"]), "/nonexistent")
    assert fixed.table_budget(rows) == 123


def test_a_run_dir_keeps_its_bench_config(tmp_path):
    config = load_bench_config(None, ["budgets=[50]"])
    Bench(config, tmp_path).save_config()
    Bench(config, tmp_path).save_config()  # the same config resumes
    grown = load_bench_config(None, ["budgets=[50, 60]", "seeds=[0, 1, 2, 3]", "timing_steps=[5]"])
    Bench(grown, tmp_path).save_config()  # the grid may grow: new cells, the old ones kept
    assert yaml.safe_load((tmp_path / "bench.yaml").read_text())["budgets"] == [50, 60]
    where = ["budgets=[50]", "campaign.resources.collectors=5", "campaign.resources.learner_threads=1"]
    Bench(load_bench_config(None, where), tmp_path).save_config()  # where cells run is not what they are
    with pytest.raises(ValueError, match=r"differ in campaign"):
        Bench(load_bench_config(None, ["budgets=[50]", "campaign.evaluation.episodes=7"]), tmp_path).save_config()
    with pytest.raises(ValueError, match=r"differ in rules\.timely"):
        Bench(load_bench_config(None, ["rules.timely.fta.enabled=false"]), tmp_path).save_config()


def test_the_v3_grid_names_its_rules_and_has_240_cells_on_independent_seeds():
    config = load_bench_config("configs/bench_v3.yaml")
    assert list(config.rules) == ["offline_bc", "hg_dagger", "timely_no_fta", "timely", "timely_t"]
    assert config.rules["timely_t"] == {"acquisition": {"rule": "timely_t"},
                                        "fta": {"enabled": True, "tolerance": "calibrated"}}  # fmt: skip
    assert len(Bench(config, "/nonexistent/bench").sweep_cells()) == 3 * 8 * 5 * 2
    seeds = {cell_config(config, Cell("StackCube-Green", s, "timely", 100, "sweep")).seed for s in config.seeds}
    assert seeds == set(range(8))
    with pytest.raises(ValueError, match=r"rules \['timely_x'\] are not known; name them from \["):
        load_bench_config(None, ["rules=[offline_bc,timely_x]"])


def test_base_checkpoints_adopt_a_trained_pi0_per_family_in_its_preparations(tmp_path):
    from tdagger_dist.campaign.bench import _prep_config

    ckpt = tmp_path / "stack_pi0"
    ckpt.mkdir()
    (ckpt / "meta.json").write_text("{}")
    tasks = "sweep_tasks=[StackCube-Green, PickCube-Yaw]"
    with pytest.raises(ValueError, match=r"needs meta.json and weights.safetensors \(missing: weights.safetensors\)"):
        load_bench_config(None, [tasks, f"base_checkpoints={{stack_cube: {ckpt}}}"])  # the adoption would fail
    (ckpt / "weights.safetensors").write_bytes(b"")
    config = load_bench_config(None, [tasks, f"base_checkpoints={{stack_cube: {ckpt}}}"])
    assert _prep_config(config, "StackCube-Green", 0).base.checkpoint == str(ckpt)
    assert _prep_config(config, "PickCube-Yaw", 0).base.checkpoint is None  # trained on its D_ID as before
    with pytest.raises(ValueError, match="family 'stackcube', which no task has"):  # a typo
        load_bench_config(None, [tasks, f"base_checkpoints={{stackcube: {ckpt}}}"])
    narrowed = load_bench_config(None, ["sweep_tasks=[PickCube-Yaw]", f"base_checkpoints={{stack_cube: {ckpt}}}"])
    assert _prep_config(narrowed, "PickCube-Yaw", 0).base.checkpoint is None  # a grid narrowed by --set still loads
    with pytest.raises(ValueError, match=r"base_checkpoints.stack_cube=.* is not a checkpoint directory"):
        load_bench_config(None, [tasks, f"base_checkpoints={{stack_cube: {tmp_path / 'none'}}}"])
    with pytest.raises(ValueError, match="keep one"):
        load_bench_config(None, [tasks, f"base_checkpoints={{stack_cube: {ckpt}}}", f"campaign.base.checkpoint={ckpt}"])


def test_a_task_with_its_own_budgets_sweeps_them_and_has_no_table_cells():
    grid = ["sweep_tasks=[PickCube-Yaw, StackCube-Green-Late]", "budgets=[100, 200]", "timing_steps=[0]"]
    config = load_bench_config(None, [*grid, "task_budgets={StackCube-Green-Late: [400, 800]}"])
    bench = Bench(config, "/nonexistent")
    sweep = {(c.task, c.budget, c.part) for c in bench.sweep_cells()}
    assert {b for t, b, p in sweep if t == "PickCube-Yaw" and p == "sweep"} == {100, 200}
    assert {b for t, b, p in sweep if t == "StackCube-Green-Late" and p == "sweep"} == {400, 800}
    assert {(t, b) for t, b, p in sweep if p == "timing"} == {("PickCube-Yaw", 200), ("StackCube-Green-Late", 800)}
    assert {c.task for c in bench.table_cells(200)} == {"PickCube-Yaw"}
    # the Table I budget is read off the shared budgets' tasks alone
    rows = [{"task": "StackCube-Green-Late", "rule": r, "budget": 200, "success_ood": 0.99} for r in config.rules]
    rows += [{"task": "PickCube-Yaw", "rule": r, "budget": b, "success_ood": 0.5}
             for r in config.rules for b in (100, 200)]  # fmt: skip
    assert bench.table_budget(rows) == 200


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("task_budgets={PickCube-Goal: [400]}", r"task_budgets names 'PickCube-Goal': it must be one of sweep_tasks"),
        ("task_budgets={StackCube-Green: [0]}", r"task_budgets\.StackCube-Green=\[0\] must be a non-empty list"),
        ("task_budgets={StackCube-Green: []}", r"task_budgets\.StackCube-Green=\[\] must be a non-empty list"),
    ],
)
def test_bad_task_budgets_are_refused_with_the_value(override, match):
    with pytest.raises(ValueError, match=match):
        load_bench_config(None, ["sweep_tasks=[StackCube-Green]", override])


def test_the_camera_grid_sweeps_stackcube_late_at_its_own_budgets(tmp_path):
    config = load_bench_config("configs/bench_cam.yaml")
    bench = Bench(config, tmp_path)
    cells = {c.key for c in bench.sweep_cells()}
    assert len(cells) == 2 * 5 * 4 * 2
    late = set(config.task_budgets["StackCube-Green-Late"])
    assert {b for t, _, _, b in cells if t == "StackCube-Green-Late"} == late == {400, 800}
    assert {b for t, _, _, b in cells if t == "PickCube-Yaw"} == {100, 200}
    assert bench.planned() == len(cells)  # no Table I cell beyond the sweep's
    assert bench.table_tasks() == ["PickCube-Yaw"]  # StackCube-Green-Late sweeps its own budgets
