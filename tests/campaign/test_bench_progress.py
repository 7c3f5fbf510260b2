"""The bench's progress line: how long the cells and the preparations still to come will take."""

from tdagger_dist.campaign.bench import FIELDS, Bench, load_bench_config
from tdagger_dist.cli import _time_left
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.storage.run_dir import Phase

GRID = ["sweep_tasks=[StackCube-Green, PickCube-Goal-Late]", "seeds=[0, 1, 2]", "budgets=[100, 200]",
        "timing_steps=[]", "rules=[offline_bc, timely]", "campaign.resources.backend=local"]  # fmt: skip


def _row(task, seed, rule, budget):
    return {f: "" for f in FIELDS} | {"task": task, "seed": seed, "rule": rule, "budget": budget, "part": "sweep"}


def test_a_setting_counts_as_to_prepare_until_its_gate_and_detection_are_written_and_not_once_its_cells_are_done(
    tmp_path,
):
    bench = Bench(load_bench_config(None, GRID), tmp_path / "run", archive=tmp_path / "archive", shard=(0, 2))
    assert bench.settings_to_prepare() == 3  # StackCube-Green s0, s2, PickCube-Goal-Late s1
    finished = [_row("StackCube-Green", 0, r, b) for r in ("offline_bc", "timely") for b in (100, 200)]
    write_rows(bench.dir.acquisition, FIELDS, finished)
    assert bench.settings_to_prepare() == 2  # every cell of s0 ran: nothing of it is to come
    prep = bench.dir.prep(bench.dir.setting("StackCube-Green", 2))
    prep.make()
    prep.record(Phase.GATE, 0, {})
    assert not bench.prepared("StackCube-Green", 2)  # the gate, but not yet the detection tables
    table = bench.dir.detection(bench.dir.setting("StackCube-Green", 2))
    table.mkdir(parents=True)
    (table / "detection.csv").write_text("task\n")
    assert bench.prepared("StackCube-Green", 2) and bench.settings_to_prepare() == 1
    write_rows(bench.dir.acquisition, FIELDS, finished[:3])  # a cell of s0 left again: its preparation counts
    assert bench.settings_to_prepare() == 2


def test_the_time_left_adds_the_preparations_at_their_mean_and_says_when_none_was_timed():
    assert _time_left(10, [300.0, 420.0], 2, [900.0]) == "about 1.5 h left (10 cells, 2 settings to prepare)"
    assert _time_left(4, [900.0], 0, []) == "about 1.0 h left (4 cells)"
    assert (
        _time_left(1, [3600.0], 1, []) == "about 1.0 h left (1 cell, 1 setting to prepare, preparation not yet timed)"
    )


def test_finished_counts_the_planned_cells_and_not_a_cell_the_grid_dropped(tmp_path):
    bench = Bench(load_bench_config(None, GRID), tmp_path / "run")
    rows = [_row("StackCube-Green", 0, r, b) for r in ("offline_bc", "timely") for b in (100, 200)]
    rows.append(_row("StackCube-Green", 0, "offline_bc", 50))  # a budget the grid no longer has
    write_rows(bench.dir.acquisition, FIELDS, rows)
    assert bench.planned() == 2 * 3 * 2 * 2 and bench.finished() == 4
