"""Shards of one bench (``tdagger bench --shard K/N``): disjoint settings, one archive, nothing another saved lost."""

import csv
import subprocess
import sys

import pytest

from tdagger_dist.campaign.archive import Archive
from tdagger_dist.campaign.bench import FIELDS, Bench, load_bench_config
from tdagger_dist.core.csv_file import write_rows

GRID = ["sweep_tasks=[StackCube-Green, PickCube-Goal-Late]", "seeds=[0, 1, 2]", "budgets=[100, 200]",
        "timing_steps=[]", "rules=[offline_bc, timely]", "campaign.resources.backend=local"]  # fmt: skip


def _row(task, seed, rule="timely", budget=100, success=0.5):
    return {f: "" for f in FIELDS} | {"task": task, "seed": seed, "rule": rule, "budget": budget, "part": "sweep",
                                      "success_ood": success}  # fmt: skip


def _keys(path):
    with path.open(newline="") as f:
        return sorted((r["task"], int(r["seed"]), r["success_ood"]) for r in csv.DictReader(f))


def test_shards_split_the_settings_of_the_grid_between_them_by_the_config_alone(tmp_path):
    config = load_bench_config(None, GRID)
    shards = [Bench(config, tmp_path / f"s{k}", archive=tmp_path / "archive", shard=(k, 2)) for k in (0, 1)]
    settings = shards[0].settings()
    assert len(settings) == 6
    mine = [[s for s in settings if b.mine(*s)] for b in shards]
    assert mine[0] == [("StackCube-Green", 0), ("StackCube-Green", 2), ("PickCube-Goal-Late", 1)]
    assert sorted(mine[0] + mine[1]) == sorted(settings) and not set(mine[0]) & set(mine[1])
    whole = Bench(config, tmp_path / "whole").planned()
    assert whole == 6 * 2 * 2 and [b.planned() for b in shards] == [12, 12]
    # what a shard counts as finished is its own settings' cells, wherever they are kept
    dropped = _row("StackCube-Green", 9)  # a seed the grid's lists no longer have: no shard's
    rows = [_row("StackCube-Green", 0), _row("StackCube-Green", 1), dropped]
    write_rows(shards[0].archive.dir.acquisition, FIELDS, rows)
    assert [b.finished() for b in shards] == [1, 1]


@pytest.mark.parametrize(
    ("shard", "update", "match"),
    [
        ((2, 2), {}, r"shard 2/2: want K/N with N >= 1 and 0 <= K < N"),
        ((0, 0), {}, r"shard 0/0: want K/N"),
        ((0, 2), {"archive": None}, r"shard 0/2: shards meet in one archive \(--archive DIR\)"),
        ((1, 2), {"table_tasks": ["PickCube-Yaw"]}, r"table_tasks \['PickCube-Yaw'\] with table_budget unset"),
    ],
)
def test_shards_that_would_clash_are_refused_with_the_rule(tmp_path, shard, update, match):
    archive = update.pop("archive", tmp_path / "archive")
    config = load_bench_config(None, GRID).model_copy(update=update)
    with pytest.raises(ValueError, match=match):
        Bench(config, tmp_path / "run", archive=archive, shard=shard)


def test_a_shards_save_keeps_what_the_other_shard_saved_and_drops_what_it_superseded(tmp_path):
    config = load_bench_config(None, GRID)
    one, two = (Bench(config, tmp_path / f"s{k}", archive=tmp_path / "archive", shard=(k, 2)) for k in (0, 1))
    archive = one.archive
    # both started from the same archive (restored): s0 of StackCube-Green (shard 0's), s1 (shard 1's)
    start = [_row("StackCube-Green", 0), _row("StackCube-Green", 1)]
    write_rows(archive.dir.acquisition, FIELDS, start)
    for bench in (one, two):
        archive.restore(bench.dir, FIELDS)
    # shard 1 finishes a cell, saves; then supersedes its s1 (another preparation) and reruns it at 0.9
    write_rows(two.dir.acquisition, FIELDS, [*start, _row("StackCube-Green", 1, budget=200)])
    with archive.locked():
        two._pull_archive()
        archive.save(two.dir)
    rows = [_row("StackCube-Green", 0), _row("StackCube-Green", 1, success=0.9)]
    write_rows(archive.dir.acquisition, FIELDS, rows)
    # shard 0 finishes one of its own cells and saves: shard 1's rows as the archive holds them, its own as it has
    write_rows(one.dir.acquisition, FIELDS, [*start, _row("StackCube-Green", 2)])
    with archive.locked():
        one._pull_archive()
        archive.save(one.dir)
    want = [("StackCube-Green", 0, "0.5"), ("StackCube-Green", 1, "0.9"), ("StackCube-Green", 2, "0.5")]
    assert _keys(archive.dir.acquisition) == _keys(one.dir.acquisition) == want


def test_unsharded_benches_whose_lists_differ_share_an_archive_and_no_save_drops_the_others_rows(tmp_path):
    base = load_bench_config(None, GRID)
    two = base.model_copy(update={"seeds": [2]})  # another run dir: seed 2 alone
    late = base.model_copy(update={"seeds": [1], "rules": {"timely": base.rules["timely"]}})  # seed 1's timely only
    whole, alone, timely = (Bench(c, tmp_path / n, archive=tmp_path / "archive") for c, n in
                            ((base, "whole"), (two, "two"), (late, "late")))  # fmt: skip
    archive = whole.archive
    start = [_row("StackCube-Green", 0), _row("StackCube-Green", 1, rule="offline_bc")]
    write_rows(archive.dir.acquisition, FIELDS, start)
    for bench in (whole, alone, timely):  # all three restored the archive as it was
        archive.restore(bench.dir, FIELDS)
    assert [b.runs(_row("StackCube-Green", 1)) for b in (whole, alone, timely)] == [True, False, True]
    assert not timely.runs(_row("StackCube-Green", 1, rule="offline_bc"))  # a rule this bench does not run
    assert not whole.runs(_row("StackCube-Green", 9)) and not whole.runs(_row("StackCube-Green", 0, budget=300))
    # the whole grid's run dir finishes seed 0 at budget 200 and reruns seed 1's offline_bc at 0.7 (archived)
    write_rows(whole.dir.acquisition, FIELDS, [*start[:1], _row("StackCube-Green", 0, budget=200),
                                               _row("StackCube-Green", 1, rule="offline_bc", success=0.7)])  # fmt: skip
    for bench, row in ((whole, None), (alone, _row("StackCube-Green", 2)), (timely, _row("StackCube-Green", 1))):
        if row is not None:  # a cell of its own, beside the stale rows it restored
            write_rows(bench.dir.acquisition, FIELDS, [*bench.rows(), row])
        with archive.locked():
            bench._pull_archive()
            archive.save(bench.dir)
    got = sorted((r["task"], int(r["seed"]), r["rule"], int(r["budget"]), r["success_ood"]) for r in archive.rows())
    assert got == [
        ("StackCube-Green", 0, "timely", 100, "0.5"),
        ("StackCube-Green", 0, "timely", 200, "0.5"),
        ("StackCube-Green", 1, "offline_bc", 100, "0.7"),  # not the stale 0.5 the two other run dirs restored
        ("StackCube-Green", 1, "timely", 100, "0.5"),
        ("StackCube-Green", 2, "timely", 100, "0.5"),
    ]
    assert sorted(map(tuple, (r.values() for r in timely.rows()))) == sorted(
        map(tuple, (r.values() for r in archive.rows()))
    )


def test_the_archive_lock_holds_off_another_process_until_released_and_nests_within_one(tmp_path):
    archive = Archive(tmp_path / "archive")
    probe = (
        "import fcntl, os, sys\n"
        f"fd = os.open({str(archive.root / Archive.LOCK)!r}, os.O_RDWR | os.O_CREAT)\n"
        "try:\n    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n    sys.exit(3)\n"
    )

    def other_process_gets_it() -> bool:
        code = subprocess.run([sys.executable, "-c", probe], check=False).returncode
        assert code in (0, 3), code
        return code == 0

    with archive.locked():
        with archive.locked():  # re-entrant: a save inside a pull does not wait for itself
            assert not other_process_gets_it()
        assert not other_process_gets_it()  # the inner block did not release the outer one's lock
    assert other_process_gets_it()
