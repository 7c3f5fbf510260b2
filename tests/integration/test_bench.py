"""`tdagger bench` end to end on the local backend: a tiny grid, shared preparation, exact budgets, a resume."""

import hashlib

import numpy as np
import pytest

from tdagger_dist.campaign.bench import Bench, adopt, load_bench_config
from tdagger_dist.evaluation.bench_report import read_rows
from tdagger_dist.sim import get_task
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import BenchDir, Phase, RunDir

# minutes: `make test-all` (the fast tier has tests/integration/test_smoke.py); one xdist worker builds the smoke bench
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("test_bench")]

SMOKE = [
    "name=smoke",
    "sweep_tasks=[PickCube-Goal]",
    "table_tasks=[PickCube-Yaw]",
    "seeds=[0]",
    "budgets=[30]",
    "timing_steps=[5]",
    "finetune.min_steps=10",
    "finetune.max_steps=10",
    "campaign.demos.episodes=20",
    "campaign.base.steps=300",
    "campaign.gate.rank=8",
    "campaign.gate.calibration_rollouts=6",
    "campaign.collection.max_episodes=40",
    "campaign.evaluation.episodes=2",
    "campaign.evaluation.id_episodes=1",
    "campaign.resources.backend=local",
    "campaign.resources.collectors=1",
    "campaign.wandb.mode=disabled",
    "quality.rollouts=2",
    "quality.samples=2",
    "quality.references=2",
    "quality.monitors=[bridge_pca,diff_dagger,stac,acc]",
    "quality.resamples=20",
]
RULES = {
    "offline_bc": {"acquisition": {"rule": "offline_bc"}, "fta": {"enabled": False}},
    "hg_dagger": {"acquisition": {"rule": "milestone"}, "fta": {"enabled": False}},
    "timely": {"acquisition": {"rule": "timely"}},
}


def _digest(path):
    return hashlib.sha256((path / "weights.safetensors").read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def archive_dir(tmp_path_factory):
    """Where the smoke bench keeps its results outside its run dir (``--archive``)."""
    return tmp_path_factory.mktemp("archive")


@pytest.fixture(scope="module")
def smoke_bench(tmp_path_factory, tiny_base, archive_dir):
    """The grid on the session's tiny base (the family's D_ID and pi_0 adopted, as the bench's own prep would)."""
    config = load_bench_config(None, SMOKE).model_copy(update={"rules": RULES})
    root = tmp_path_factory.mktemp("bench")
    adopt(tiny_base, RunDir(root / "prep" / "pick_cube-s0"), [(Phase.DEMOS, None), (Phase.BASE, None)])
    rows = Bench(config, root, archive=archive_dir).run()
    return config, root, rows


def test_bench_runs_every_cell_once_on_shared_preparation(smoke_bench):
    config, root, rows = smoke_bench
    keys = [(r["task"], r["rule"], int(r["budget"]), r["part"]) for r in rows]
    assert len(keys) == len(set(keys))
    sweep = {(t, r, b) for t, r, b, p in keys if p == "sweep"}
    assert sweep == {("PickCube-Goal", rule, 30) for rule in RULES}
    assert {(t, r, b) for t, r, b, p in keys if p == "timing"} == {("PickCube-Goal", "fixed_k5", 30)}
    assert {b for _, _, b, p in keys if p == "table"} == {30}
    # the table point on the sweep task is the sweep's cell (not rerun); the table task runs every rule
    assert {(t, r) for t, r, _, p in keys if p == "table"} == {("PickCube-Yaw", rule) for rule in RULES}
    # one base policy for the family, adopted by both variants' preparations and by every cell
    base = _digest(RunDir(root / "prep" / "pick_cube-s0").checkpoint(0))
    for row in rows:
        cell = RunDir(root / "cells" / row["task"] / "s0" / row["rule"] / f"B{row['budget']}")
        assert _digest(cell.checkpoint(0)) == base
        assert cell.done(Phase.DEMOS, None)["adopted_from"].endswith(f"prep/{row['task']}-s0")
        assert cell.done(Phase.FINETUNE, 0)["train_steps"] == config.finetune.steps(int(row["budget"]))


def test_every_cell_retains_exactly_its_budget_and_rules_take_over_where_they_should(smoke_bench):
    config, root, rows = smoke_bench
    for row in read_rows(root / "results" / "acquisition.csv"):
        assert row["retained"] == row["budget"], row  # B filled exactly (truncate)
        steps = [int(s) for s in str(row["takeover_steps"]).split()]
        cell = RunDir(root / "cells" / row["task"] / "s0" / row["rule"] / f"B{row['budget']}")
        with EpisodeStore.open(cell.store) as store:
            records = store.metadata(source="correction", round=0)
            assert sum(m["decision"]["retain_steps"] for m in records) == row["budget"]
            assert sum(bool(m["truncated"]) for m in records) <= 1  # only the episode at the budget edge is cut
        if row["rule"] == "offline_bc":
            assert set(steps) == {0}  # whole OOD oracle demos
        if row["rule"] == "fixed_k5":
            assert steps and min(steps) >= 5
        if row["rule"] == "hg_dagger":
            assert steps and min(steps) >= get_task(row["task"]).milestone.by_step  # never before the milestone
        assert 0 <= row["success_ood"] <= 1 and row["ood_episodes"] == 2


def test_bench_writes_its_report_and_resumes_without_rerunning(smoke_bench):
    config, root, rows = smoke_bench
    text = (root / "results" / "results.md").read_text()
    for section in ("## Table I", "## Success against budget", "## Timing study", "## Takeover step per rule"):
        assert section in text
    assert (root / "results" / "success_vs_budget.png").stat().st_size > 1000
    assert "## Gate score traces" in text
    assert (root / "results" / "score_traces_PickCube-Goal.png").stat().st_size > 1000
    csv_before = (root / "results" / "acquisition.csv").read_bytes()
    phases = {p: p.read_bytes() for p in root.glob("**/" + RunDir.PHASES)}
    again = Bench(config, root).run()
    assert again == rows
    assert (root / "results" / "acquisition.csv").read_bytes() == csv_before  # no cell rerun or appended twice
    assert {p: p.read_bytes() for p in root.glob("**/" + RunDir.PHASES)} == phases  # no phase redone anywhere


def test_detection_runs_once_per_setting_and_every_cell_has_its_tasr(smoke_bench):
    import csv

    from tdagger_dist.storage.rollout_set import RolloutSet

    config, root, rows = smoke_bench
    for task in ("PickCube-Goal", "PickCube-Yaw"):
        prep = root / "prep" / f"{task}-s0"
        rollouts = RolloutSet(prep / "rollouts")
        assert len(rollouts) == 4 and {r["condition"] for r in rollouts.records} == {"id", "ood"}
        assert (prep / "detection" / "detection.csv").is_file()
    with (root / "results" / "scores.csv").open() as f:
        scores = list(csv.DictReader(f))
    with (root / "results" / "detection.csv").open() as f:
        detection = list(csv.DictReader(f))
    assert {r["task"] for r in detection} == {"PickCube-Goal", "PickCube-Yaw"}
    with_both = {r["task"] for r in detection if r["kind"] != "skipped"}  # rollouts holding both outcomes
    assert with_both == {"PickCube-Goal", "PickCube-Yaw"}  # measured: 2 and 1 failures in 4 rollouts
    for task in with_both:
        mine = [r for r in detection if r["task"] == task]
        assert {r["monitor"] for r in mine} == {"bridge_pca", "diff_dagger", "stac", "acc", "length_only", "is_ood",
                                                "random", "gate_bridge_pca", "gate_bridge_pca_t"}  # fmt: skip
        gates = {r["monitor"]: r for r in mine if r["kind"] == "gate"}  # the campaign's own gates at their gamma_B
        assert float(gates["gate_bridge_pca"]["threshold"]) > 0 and "gamma_B" in gates["gate_bridge_pca"]["note"]
        assert (
            float(gates["gate_bridge_pca_t"]["threshold"]) > 0 and "time-indexed" in gates["gate_bridge_pca_t"]["note"]
        )
        # one of the (2) successful ID rollouts calibrates, the other 3 rollouts are scored, by every row alike
        assert {int(r["n_calibration"]) for r in mine} == {1}
        failed = {r["rollout"]: r["success"] == "False" for r in scores if r["task"] == task}
        assert len(failed) == 3 and all(int(r["failures"]) == sum(failed.values()) for r in mine)
        assert all(float(r["chance"]) == sum(failed.values()) / 3 for r in mine)  # chance AUPRC: the failure rate
        auprc = {r["monitor"]: float(r["auprc"]) for r in mine}
        assert auprc["bridge_pca"] > auprc["random"], auprc
        assert all(0 <= float(r["auprc_lo"]) <= float(r["auprc_hi"]) <= 1 for r in mine), mine  # 20 resamples
        assert len([r for r in scores if r["task"] == task]) == 3 * len(mine)  # every scored rollout, every row
    for row in read_rows(root / "results" / "acquisition.csv"):
        assert 0 <= float(row["tasr"]) <= 1 and float(row["tasr_tolerance"]) > 0, row
    for r in detection:
        if r["kind"] == "skipped":  # every monitor skipped: all 4 rollouts had the same outcome
            assert r["monitor"] == "every monitor" and "AUPRC needs both" in r["note"]


def test_the_detection_rollouts_run_on_the_collectors_are_the_ones_the_driver_would_record(smoke_bench):
    import numpy as np

    from tdagger_dist.policy import load_runner
    from tdagger_dist.rollouts.recorded import record_rollouts
    from tdagger_dist.sim import get_task
    from tdagger_dist.storage.rollout_set import RolloutSet

    config, root, _ = smoke_bench
    prep = BenchDir(root).prep("PickCube-Goal-s0")
    with EpisodeStore.open(prep.store) as store:
        dims = store.dims
    runner, _ = load_runner(prep.checkpoint(0), get_task("PickCube-Goal").instruction, obs_dim=dims["obs_dim"],
                            act_dim=dims["act_dim"])  # fmt: skip
    here = record_rollouts(runner, "PickCube-Goal", config.quality.rollouts, samples=config.quality.samples)
    stored = RolloutSet(BenchDir(root).rollouts("PickCube-Goal-s0")).rollouts()
    assert [(r.condition, r.seed) for r in stored] == [(r.condition, r.seed) for r in here]
    for s, h in zip(stored, here, strict=True):
        assert (s.success, s.success_step, s.length, s.phase) == (h.success, h.success_step, h.length, h.phase)
        for name, a in s.arrays.items():
            want = np.asarray(getattr(h, name))
            assert np.array_equal(a, want.astype(a.dtype)), name


def test_publish_puts_the_acquisition_and_detection_tables_in_the_benchs_wandb_run(smoke_bench, tmp_path):
    pytest.importorskip("wandb")
    import shutil

    from tdagger_dist.actors.backend import LocalBackend

    config, root, _ = smoke_bench
    shutil.copytree(root, tmp_path / "bench")
    offline = config.model_copy(update={"campaign": {**config.campaign, "wandb": {"mode": "offline"}}})
    Bench(offline, tmp_path / "bench", backend=LocalBackend()).publish()
    media = tmp_path / "bench" / "wandb"
    tables = sorted(p.name.split("_")[0] for p in media.rglob("*.table.json"))  # files/media/table/bench/<key>_..
    images = sorted(p.name for p in media.rglob("*.png"))
    assert tables == ["acquisition", "auprc", "detection"], tables
    assert any(name.startswith("success_vs_budget") for name in images), images


def test_an_archive_lets_a_fresh_run_dir_skip_every_archived_cell(smoke_bench, archive_dir, tiny_base, tmp_path):
    import json

    from tdagger_dist.campaign.archive import prep_fingerprint

    config, root, rows = smoke_bench
    assert read_rows(archive_dir / "results" / "acquisition.csv") == read_rows(root / "results" / "acquisition.csv")
    prints = json.loads((archive_dir / "fingerprints.json").read_text())
    for task in ("PickCube-Goal", "PickCube-Yaw"):
        assert prints[f"{task}-s0"] == prep_fingerprint(RunDir(root / "prep" / f"{task}-s0"))
        assert set(prints[f"{task}-tasr"]) == {"references"}
        assert (archive_dir / "prep" / f"{task}-s0" / "detection" / "detection.csv").is_file()
    fresh = tmp_path / "fresh"
    again = Bench(config, fresh, archive=archive_dir).run()
    assert again == rows
    assert not (fresh / "cells").exists()  # every cell restored, none rerun
    assert not (fresh / "prep" / "PickCube-Goal-s0" / "rollouts").exists()  # nor the detection rollouts
    assert (fresh / "results" / "detection.csv").read_bytes() == (root / "results" / "detection.csv").read_bytes()
    assert "## Table I" in (fresh / "results" / "results.md").read_text()


def test_a_recomputed_preparation_is_checked_against_the_archive(smoke_bench, archive_dir, tiny_base, tmp_path):
    import json
    import shutil

    from tdagger_dist.actors.backend import LocalBackend
    from tdagger_dist.campaign.archive import Archive

    config, root, rows = smoke_bench
    fresh = tmp_path / "fresh"
    adopt(tiny_base, RunDir(fresh / "prep" / "pick_cube-s0"), [(Phase.DEMOS, None), (Phase.BASE, None)])
    before = (archive_dir / "results" / "acquisition.csv").read_bytes()
    Bench(config, fresh, archive=archive_dir, backend=LocalBackend())._prepare("PickCube-Goal", 0)
    assert (archive_dir / "results" / "acquisition.csv").read_bytes() == before  # the same gate: nothing moved
    other = tmp_path / "other_archive"
    shutil.copytree(archive_dir, other)
    prints = json.loads((other / "fingerprints.json").read_text())
    prints["PickCube-Goal-s0"]["gate"] = "0" * 16  # as if another install had prepared the archived cells ...
    (other / "fingerprints.json").write_text(json.dumps(prints))
    gate_file = other / "prep" / "PickCube-Goal-s0" / "gate.npz"
    with np.load(gate_file) as held:  # ... with another calibration outcome, not the same gate rounded otherwise
        arrays = {k: held[k] * (1 + 1e-3) if held[k].dtype.kind == "f" else held[k] for k in held.files}
    np.savez(gate_file, **arrays)
    second = tmp_path / "second"
    shutil.copytree(fresh, second)
    bench = Bench(config, second, archive=other, backend=LocalBackend())
    bench.archive.restore(BenchDir(second), list(rows[0]))
    bench._prepare("PickCube-Goal", 0)  # superseded, not refused: the setting's cells are rerun
    kept = read_rows(other / "results" / "acquisition.csv")
    assert kept and {r["task"] for r in kept} == {"PickCube-Yaw"}
    assert {r["task"] for r in read_rows(second / "results" / "acquisition.csv")} == {"PickCube-Yaw"}
    moved = read_rows(other / "superseded" / "acquisition.csv")
    assert {r["task"] for r in moved} == {"PickCube-Goal"} and '"gate": "0000000000000000"' in moved[0][
        "superseded_fingerprint"
    ]
    assert (other / "superseded" / "prep" / "PickCube-Goal-s0" / "detection" / "detection.csv").is_file()
    assert not (other / "prep" / "PickCube-Goal-s0" / "detection").exists()
    assert json.loads((other / "fingerprints.json").read_text())["PickCube-Goal-s0"]["gate"] != "0" * 16
    with pytest.raises(ValueError, match="PickCube-Goal-tasr differs .* cannot be recomputed"):
        Archive(other).check("PickCube-Goal-tasr", {"references": "x"})
    changed = config.model_copy(update={"finetune": config.finetune.model_copy(update={"max_steps": 11})})
    with pytest.raises(ValueError, match="holds a bench whose cells differ in finetune: use a new --archive"):
        Bench(changed, tmp_path / "third", archive=archive_dir).preflight()


def test_a_detection_only_bench_runs_no_cell_and_reports_detection_alone(smoke_bench, tmp_path):
    import csv
    import shutil

    config, root, _ = smoke_bench
    only = config.model_copy(update={"detection_only": True})
    fresh = tmp_path / "detect"
    shutil.copytree(root / "prep", fresh / "prep")
    for name in ("detection", "rollouts"):  # PickCube-Goal's detection runs again; PickCube-Yaw's is kept
        shutil.rmtree(fresh / "prep" / "PickCube-Goal-s0" / name)
    kept = (fresh / "prep" / "PickCube-Yaw-s0" / "detection" / "detection.csv").read_bytes()
    bench = Bench(only, fresh)
    assert bench.planned() == 0 and bench.settings() == [("PickCube-Goal", 0), ("PickCube-Yaw", 0)]
    assert bench.run() == []
    assert not (fresh / "cells").exists() and not (fresh / "results" / "acquisition.csv").exists()
    assert (fresh / "prep" / "PickCube-Yaw-s0" / "detection" / "detection.csv").read_bytes() == kept
    with (fresh / "results" / "detection.csv").open(newline="") as f:
        det = list(csv.DictReader(f))
    assert {r["task"] for r in det} == {"PickCube-Goal", "PickCube-Yaw"}
    assert {r["monitor"] for r in det if r["task"] == "PickCube-Goal"} >= {"bridge_pca", "stac"}
    report = (fresh / "results" / "results.md").read_text()
    assert report.startswith("# Failure detection (no acquisition cells)") and "| bridge_pca |" in report
    with pytest.raises(ValueError, match="detection_only=true needs quality.detection=true"):
        load_bench_config(None, [*SMOKE, "detection_only=true", "quality.detection=false"])


def test_a_shard_runs_only_its_settings_and_leaves_the_others_to_the_archive(smoke_bench, archive_dir, tmp_path):
    import shutil

    from tdagger_dist.core.csv_file import write_rows

    config, root, rows = smoke_bench
    shared = tmp_path / "shared"
    shutil.copytree(archive_dir, shared)
    kept = [r for r in read_rows(shared / "results" / "acquisition.csv") if r["task"] == "PickCube-Goal"]
    write_rows(shared / "results" / "acquisition.csv", list(rows[0]), kept)  # PickCube-Yaw's cells not yet run
    sharded = config.model_copy(update={"table_budget": 30})  # every shard runs the same Table I point
    bench = Bench(sharded, tmp_path / "s0", archive=shared, shard=(0, 2))
    assert [s for s in bench.settings() if bench.mine(*s)] == [("PickCube-Goal", 0)]
    assert bench.planned() == len({(r["rule"], r["budget"]) for r in kept}) == bench.finished()
    got = bench.run()
    assert not (tmp_path / "s0" / "cells").exists()  # its own cells all archived; PickCube-Yaw's are not its to run
    assert (
        {r["task"] for r in got}
        == {"PickCube-Goal"}
        == {r["task"] for r in read_rows(shared / "results" / "acquisition.csv")}
    )
    assert "PickCube-Goal" in (shared / "results" / "results.md").read_text()
