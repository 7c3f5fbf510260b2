"""The campaign config tree: YAML + dotted overrides, validation with clear errors, the run dir's saved copy."""

from pathlib import Path

import pytest
import yaml

from tdagger_dist.campaign.config import CampaignConfig, config_to_yaml, load_config, save_config
from tdagger_dist.rollouts.acquisition import acquisition_names, get_acquisition
from tdagger_dist.sim import get_task, task_names

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("name", ["quickstart.yaml", "tiny.yaml"])
def test_shipped_configs_load(name):
    """Every shipped config is valid and names its campaign."""
    cfg = load_config(CONFIGS / name)
    assert cfg.name == name.removesuffix(".yaml")
    assert cfg.resources.collectors == 2 and cfg.rounds == 2


def test_overrides_are_parsed_as_yaml_scalars_and_applied_in_order():
    """``--set`` values become ints, bools, lists; the later assignment of a key wins."""
    cfg = load_config(
        CONFIGS / "quickstart.yaml",
        ["rounds=3", "fta.enabled=false", "finetune.ratio=[1, 3]", "collection.budget=10", "collection.budget=20"],
    )
    assert cfg.rounds == 3 and cfg.fta.enabled is False and cfg.finetune.ratio == (1, 3)
    assert cfg.collection.budget == 20
    assert load_config(None).task == "StackCube-Green"  # no file: every default


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("task=NoSuchTask", "not a registered task"),
        ("collection.budget=0", "budget"),
        ("collection.bugdet=10", "bugdet"),  # a typo is an error, not a silent default
        ("collection.max_in_flight=3", "max_in_flight"),
        ("name=a/b", "name"),
        ("finetune.ratio=[1, 0]", "corrections a share"),
        ("rounds", "key.sub=value"),
        ("rounds.x=1", "is a value, not a section"),
        ("policy.name=nope", "not a registered policy"),
        ("policy.execute=11", r"policy: execute=11 must be <= chunk=10"),
        ("fta.block_length=5", "block_length"),  # FTA's block is policy.execute
        ("fta.tolerance=-0.1", "fta.tolerance"),
        ("fta.tolerance=loose", "fta.tolerance"),
        ("fta.tolerance_quantile=1.0", "tolerance_quantile"),
        ("acquisition.rule=oracle", r"acquisition\.rule='oracle' is not registered; choose one of \['timely'"),
        ("acquisition.rule=never", "never takes over"),
        ("acquisition.patience=0", r"acquisition\.patience: .*greater than or equal to 1 \(got 0\)"),
        ("acquisition.takeover_step=-2", r"acquisition\.takeover_step: .*greater than or equal to 0 \(got -2\)"),
        ("acquisition.takover_step=3", r"acquisition\.takover_step: Extra inputs are not permitted"),
        ("acquisition.quantile=1.0", r"acquisition\.quantile: .*less than 1 \(got 1\.0\)"),
        ("acquisition.quantile=0", "quantile"),
        ("acquisition.milestone_step=-1", r"acquisition\.milestone_step: .*greater than or equal to 0 \(got -1\)"),
        ("acquisition.milestone_stage=", "milestone_stage"),
        ("resources.backend=spark", "backend"),
        ("collection.aggregate=some", "aggregate"),
        ("resources.central=head", r"central='head' must be 'driver', 'any' or 'resource:NAME'"),
        ("resources.central='resource: '", "resource:NAME"),
        ("experts.time_budget_s=30", r"experts\.time_budget_s=30\.0 needs an expert pool"),
        ("experts.time_budget_s=0", r"experts\.time_budget_s: .*greater than 0"),
    ],
)
def test_bad_values_raise_naming_the_value(override, message):
    """Bad input gets a ValueError that names the key or value and the rule."""
    with pytest.raises(ValueError, match=message):
        load_config(CONFIGS / "tiny.yaml", [override])


def test_missing_or_non_mapping_file_raises(tmp_path):
    """A missing file and a YAML list are both clear errors."""
    with pytest.raises(ValueError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must be a YAML mapping"):
        load_config(tmp_path / "list.yaml")


def test_saved_tree_is_complete_and_guards_the_run_dir(tmp_path):
    """The run dir keeps the resolved tree; the same config resumes, another one is refused with the difference."""
    cfg = load_config(CONFIGS / "tiny.yaml")
    path = save_config(cfg, tmp_path)
    saved = yaml.safe_load(path.read_text())
    assert saved["gate"]["alpha"] == cfg.gate.alpha  # defaults are written out, not only the file's keys
    assert CampaignConfig.model_validate(saved) == cfg
    assert save_config(cfg, tmp_path) == path  # same config: fine (resume)
    other = load_config(CONFIGS / "tiny.yaml", ["collection.budget=61"])
    with pytest.raises(ValueError, match=r"collection\.budget: saved 60, given 61"):
        save_config(other, tmp_path)
    assert yaml.safe_load(config_to_yaml(cfg)) == saved


def test_where_a_campaign_runs_may_change_on_resume(tmp_path):
    """Resources and W&B settings are not the experiment: a resume may change them, and the tree records the new."""
    save_config(load_config(CONFIGS / "tiny.yaml"), tmp_path)
    moved = load_config(CONFIGS / "tiny.yaml", ["resources.collectors=4", "resources.learner_threads=1"])
    path = save_config(moved, tmp_path)
    assert yaml.safe_load(path.read_text())["resources"]["collectors"] == 4
    with pytest.raises(ValueError, match=r"collection\.budget"):  # with anything else changed, still refused
        save_config(load_config(CONFIGS / "tiny.yaml", ["resources.collectors=3", "collection.budget=61"]), tmp_path)
    faulty = load_config(CONFIGS / "tiny.yaml", ["faults.sim_error_p=0.01", "faults.writer_kill_at={data: 30}"])
    path = save_config(faulty, tmp_path)  # injected faults are how it runs, not what it is
    assert yaml.safe_load(path.read_text())["faults"]["writer_kill_at"] == {"data": [30]}  # one index: a list
    check_only = load_config(CONFIGS / "tiny.yaml", ["collection.budget=61"])
    with pytest.raises(ValueError, match=r"collection\.budget"):
        save_config(check_only, tmp_path, check_only=True)
    with pytest.raises(ValueError, match="need resources.backend=ray"):
        load_config(CONFIGS / "tiny.yaml", ["resources.backend=local", "faults.learner_kill_at_step=5"])


def test_rounds_may_grow_on_resume_but_not_shrink(tmp_path):
    """Extending a campaign with more rounds rewrites the saved tree; fewer rounds is another campaign."""
    save_config(load_config(CONFIGS / "tiny.yaml"), tmp_path)
    more = load_config(CONFIGS / "tiny.yaml", ["rounds=3"])
    save_config(more, tmp_path)
    assert load_config(tmp_path / "config.yaml") == more
    with pytest.raises(ValueError, match="rounds: saved 3, given 1"):
        save_config(load_config(CONFIGS / "tiny.yaml", ["rounds=1"]), tmp_path)
    with pytest.raises(ValueError, match="seed: saved 0, given 1"):  # growing rounds does not excuse another change
        save_config(load_config(CONFIGS / "tiny.yaml", ["rounds=4", "seed=1"]), tmp_path)


def test_every_knob_has_a_section_and_fta_block_is_the_policys_execute():
    """policy, acquisition and the FTA knobs are config values."""
    cfg = load_config(
        CONFIGS / "tiny.yaml",
        [
            "policy.execute=4",
            "policy.chunk=8",
            "fta.tolerance=0.05",
            "fta.reversal_cosine=-0.7",
            "acquisition.rule=fixed_step",
            "acquisition.takeover_step=15",
            "fta.enabled=false",
            "collection.aggregate=round",
            "resources.backend=local",
        ],
    )
    assert cfg.policy.execute == 4 and cfg.policy.shape()["chunk"] == 8 and "name" not in cfg.policy.shape()
    assert cfg.fta.tolerance == 0.05 and cfg.fta.reversal_cosine == -0.7
    assert cfg.acquisition.params()["takeover_step"] == 15 and cfg.collection.aggregate == "round"
    assert cfg.resources.backend == "local"
    default = load_config(None)
    assert default.fta.tolerance == "calibrated" and default.fta.tolerance_quantile == 0.9
    assert default.acquisition.rule == "timely" and default.collection.aggregate == "all"
    assert default.resources.backend == "ray"


def test_acquisition_baseline_fields_and_their_params():
    """patience, quantile and the milestone overrides are config values the collectors receive as params."""
    default = load_config(None).acquisition
    assert (default.patience, default.quantile, default.milestone_stage, default.milestone_step) == (
        2,
        0.95,
        None,
        None,
    )
    assert default.params() == {
        "takeover_step": 0,
        "patience": 2,
        "quantile": 0.95,
        "milestone_stage": None,
        "milestone_step": None,
    }
    cfg = load_config(
        CONFIGS / "tiny.yaml",
        [
            "acquisition.rule=diff_dagger",
            "acquisition.patience=3",
            "acquisition.quantile=0.9",
            "fta.enabled=false",
        ],
    )
    assert cfg.acquisition.params()["patience"] == 3 and cfg.acquisition.params()["quantile"] == 0.9
    for rule in ("offline_bc", "fixed_step"):
        assert (
            load_config(CONFIGS / "tiny.yaml", [f"acquisition.rule={rule}", "fta.enabled=false"]).fta.enabled is False
        )
    explicit = ["acquisition.rule=milestone", "acquisition.milestone_stage=grasp", "acquisition.milestone_step=40"]
    cfg = load_config(CONFIGS / "tiny.yaml", [*explicit, "fta.enabled=false"])  # any task, with both overrides
    assert (cfg.acquisition.params()["milestone_stage"], cfg.acquisition.params()["milestone_step"]) == ("grasp", 40)


@pytest.mark.parametrize(
    "rule", [n for n in acquisition_names() if get_acquisition(n).can_take_over and not get_acquisition(n).uses_fta]
)
def test_a_rule_without_fta_refuses_fta_enabled(rule):
    """Every rule but timely ignores gamma's adaptation, so fta.enabled=true (the default) is an error."""
    with pytest.raises(ValueError, match=rf"acquisition\.rule='{rule}' does not use FTA .*set fta\.enabled=false"):
        load_config(
            CONFIGS / "tiny.yaml",
            [f"acquisition.rule={rule}", "acquisition.milestone_stage=grasp", "acquisition.milestone_step=40"],
        )
    assert load_config(CONFIGS / "tiny.yaml", ["fta.enabled=true"]).acquisition.rule == "timely"


def test_the_milestone_rule_reads_the_tasks_milestone():
    """A task with a milestone needs no overrides (the milestone rule works on it as configured)."""
    with_one = [n for n in task_names() if getattr(get_task(n), "milestone", None) is not None]
    if not with_one:
        pytest.skip("no registered task defines a milestone yet")
    cfg = load_config(None, [f"task={with_one[0]}", "acquisition.rule=milestone", "fta.enabled=false"])
    assert cfg.acquisition.rule == "milestone" and cfg.acquisition.milestone_stage is None


def test_the_milestone_rule_on_a_task_without_one_needs_both_overrides(tmp_path):
    """Without a task milestone both overrides are required; the error names the task and the missing value."""
    variant = tmp_path / "v.yaml"
    variant.write_text(
        "- {name: No-Milestone, family: pick_cube, change: goal further, affected_phases: [transport], horizon: 80,\n"
        "   ood: {goal_site: {region: [[-0.05, 0.2], [0.05, 0.3]]}}}\n"
    )
    overrides = ["task=No-Milestone", "acquisition.rule=milestone", "fta.enabled=false"]
    with pytest.raises(ValueError, match=r"task='No-Milestone': acquisition rule 'milestone' needs a milestone"):
        load_config(CONFIGS / "tiny.yaml", overrides, variant_files=[str(variant)])
    with pytest.raises(ValueError, match=r"milestone_stage='grasp', milestone_step=None"):
        load_config(CONFIGS / "tiny.yaml", [*overrides, "acquisition.milestone_stage=grasp"], [str(variant)])
    with pytest.raises(ValueError, match=r"milestone_stage='pair' is not a stage of No-Milestone"):
        load_config(CONFIGS / "tiny.yaml", [*overrides, "acquisition.milestone_stage=pair"], [str(variant)])
    both = [*overrides, "acquisition.milestone_stage=grasp", "acquisition.milestone_step=40"]
    config = load_config(CONFIGS / "tiny.yaml", both, [str(variant)])
    assert config.acquisition.milestone_step == 40 and config.variants[0].name == "No-Milestone"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    """Every campaign and bench config in configs/ is valid (a bench's every rule builds its campaign)."""
    from tdagger_dist.campaign.bench import load_bench_config

    tree = yaml.safe_load(path.read_text())
    if "campaign" in tree or "sweep_tasks" in tree:
        assert load_bench_config(path).sweep_tasks  # (bench_full grows bench's run dir: it keeps its name)
    else:
        assert load_config(path).name == path.stem
