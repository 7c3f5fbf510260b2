"""``tdagger bench``: acquisition rules compared at a matched retained expert-action budget (docs/design.md §6).

The grid is (variant, seed) x rule x budget; every *cell* is one campaign round (:class:`Campaign`, ``rounds=1``)
in its own run directory. What a cell does not change is done once and adopted by every cell:

* per family and seed, D_ID and the base policy pi_0 (every variant of a family shares its ID distribution);
* per variant and seed, pi_0's ID/OOD evaluation and round 0's gate (Bridge-PCA, gamma_B, FTA's calibrated
  tolerance and Diff-DAgger's threshold: one set of calibration rollouts serves every rule).

So cells differ only in the acquisition rule (``rules``: campaign-config overrides per rule name) and the budget
B; fine-tuning depends on B alone (``finetune``) and every cell is evaluated on the same held-out seeds. The
*sweep* runs every rule at every budget on ``sweep_tasks`` plus the timing study (``fixed_step`` at
``timing_steps``); the *table* runs every rule on ``sweep_tasks + table_tasks`` at the Table I point: the largest
budget of the sweep at which no rule is above ``table_threshold`` OOD success (or ``table_budget`` when given).
``detection_only`` runs no cell: each setting's preparation and failure-detection tables, and their report.

The bench's run directory is a :class:`~tdagger_dist.storage.run_dir.BenchDir` (its tree is drawn there). A rerun
resumes cell by cell (a cell that was interrupted resumes inside, like any campaign). Cells run setting by setting
(every sweep and timing cell of a (task, seed) before the next), so a setting's preparation is needed by as few
sessions as possible; ``archive`` (``campaign.archive``) keeps the results outside the run directory, so a grid
longer than a machine's session resumes in a fresh run directory.
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tdagger_dist.actors.backend import Backend, make_backend
from tdagger_dist.campaign.archive import Archive, npz_hash, prep_fingerprint
from tdagger_dist.campaign.config import CampaignConfig, describe_errors, read_config_tree
from tdagger_dist.campaign.driver import Campaign, Progress
from tdagger_dist.campaign.quality import QualityConfig, detect_setting, gather_detection, tasr_of_cell, tasr_references
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.core.fta import DEFAULT_AGREEMENT_TOLERANCE
from tdagger_dist.core.yaml_file import load_yaml
from tdagger_dist.evaluation.bench_report import cell_key
from tdagger_dist.policy.checkpoint import META_FILE, WEIGHTS_FILE
from tdagger_dist.sim import get_task, register_variants, task_names
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import BenchDir, Phase, RunDir

logger = logging.getLogger(__name__)

#: The paper's baselines and ablations, as campaign-config overrides (docs/design.md §6).
DEFAULT_RULES: dict[str, dict[str, Any]] = {
    "offline_bc": {"acquisition": {"rule": "offline_bc"}, "fta": {"enabled": False}},
    "hg_dagger": {"acquisition": {"rule": "milestone"}, "fta": {"enabled": False}},
    "diff_dagger": {"acquisition": {"rule": "diff_dagger"}, "fta": {"enabled": False}},
    "timely_no_fta": {"acquisition": {"rule": "timely"}, "fta": {"enabled": False}},
    "timely": {"acquisition": {"rule": "timely"}, "fta": {"enabled": True, "tolerance": "calibrated"}},
    "timely_ref_tol": {
        "acquisition": {"rule": "timely"},
        "fta": {"enabled": True, "tolerance": DEFAULT_AGREEMENT_TOLERANCE},
    },
}
#: Every rule a bench may name (``rules: [name, ...]``): the defaults and the rules beyond the paper.
KNOWN_RULES: dict[str, dict[str, Any]] = {
    **DEFAULT_RULES,
    # a threshold per query index (rollouts.acquisition, core.time_threshold), with FTA as ``timely``
    "timely_t": {"acquisition": {"rule": "timely_t"}, "fta": {"enabled": True, "tolerance": "calibrated"}},
}
FIELDS = [
    "task", "kind", "seed", "rule", "budget", "part", "retained", "wasted", "episodes", "takeovers",
    "mean_takeover_step", "success_ood", "ood_successes", "ood_episodes", "ci_low", "ci_high", "success_id",
    "base_success_ood", "filled", "seconds", "takeover_steps", "tasr", "tasr_tolerance",
]  # fmt: skip


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class FinetuneScaling(_Frozen):
    """Fine-tune steps from the budget: ``clip(steps_per_action * B, min_steps, max_steps)`` (this project's)."""

    steps_per_action: float = Field(default=2.5, gt=0)
    min_steps: int = Field(default=250, ge=1)
    max_steps: int = Field(default=1000, ge=1)

    def steps(self, budget: int) -> int:
        """Fine-tune steps at budget ``budget``."""
        return int(np.clip(round(self.steps_per_action * budget), self.min_steps, self.max_steps))


class BenchConfig(_Frozen):
    """The grid (see the module docstring); ``campaign`` holds the settings every cell shares."""

    name: str = "bench"
    variants: list[dict[str, Any]] = Field(default_factory=list)
    campaign: dict[str, Any] = Field(default_factory=dict)
    sweep_tasks: list[str] = Field(
        default_factory=lambda: ["StackCube-Green", "PickCube-Yaw", "StackPyramid-Blue", "StackCube-Green-Late"]
    )
    table_tasks: list[str] = Field(default_factory=list)
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], min_length=1)
    budgets: list[int] = Field(default_factory=lambda: [50, 100, 200, 400], min_length=1)
    #: Sweep budgets of named sweep tasks in place of ``budgets`` (a variant whose base needs more supervision to
    #: move off the floor); such a task has no Table I cells (Table I's budget is one of ``budgets``).
    task_budgets: dict[str, list[int]] = Field(default_factory=dict)
    table_budget: int | None = Field(default=None, ge=1)
    table_threshold: float = Field(default=0.9, gt=0, le=1)
    rules: dict[str, dict[str, Any]] = Field(default_factory=lambda: copy.deepcopy(DEFAULT_RULES), min_length=1)
    timing_steps: list[int] = Field(default_factory=lambda: [0, 10, 20, 30])
    timing_budget: int | None = Field(default=None, ge=1)
    finetune: FinetuneScaling = FinetuneScaling()
    quality: QualityConfig = QualityConfig()
    concurrent_cells: int = Field(default=1, ge=1)
    #: The report's expert effort charges this many expert actions per intervention (``evaluation.seed_report``).
    switch_cost: float = Field(default=10.0, ge=0)
    #: Only each setting's preparation and failure-detection tables (``quality``): no cell runs.
    detection_only: bool = False
    #: A trained pi_0 to adopt per family (family -> checkpoint directory, e.g. an archived camera policy), instead
    #: of behaviour cloning on each seed's D_ID; ``campaign.base.checkpoint`` adopts one for every family.
    base_checkpoints: dict[str, str] = Field(default_factory=dict)

    @field_validator("rules", mode="before")
    @classmethod
    def _named_rules(cls, value: Any) -> Any:
        """``rules`` as a list of names picks them from :data:`KNOWN_RULES`; a mapping gives the overrides."""
        if isinstance(value, list):
            unknown = [n for n in value if n not in KNOWN_RULES]
            if unknown:
                raise ValueError(f"rules {unknown} are not known; name them from {list(KNOWN_RULES)} or give overrides")
            return {n: copy.deepcopy(KNOWN_RULES[n]) for n in value}
        return value

    @model_validator(mode="after")
    def _check(self) -> BenchConfig:
        if self.detection_only and not self.quality.detection:
            raise ValueError("detection_only=true needs quality.detection=true (it runs nothing else)")
        for b in self.budgets:
            if b < 1:
                raise ValueError(f"budgets={self.budgets} must be positive integers")
        for task, budgets in self.task_budgets.items():
            if task not in self.sweep_tasks or task in self.table_tasks:
                raise ValueError(
                    f"task_budgets names {task!r}: it must be one of sweep_tasks {self.sweep_tasks} and not of "
                    f"table_tasks (a task with its own budgets has no Table I cells)"
                )
            if not budgets or any(b < 1 for b in budgets):
                raise ValueError(f"task_budgets.{task}={budgets} must be a non-empty list of positive integers")
        for k in self.timing_steps:
            if k < 0:
                raise ValueError(f"timing_steps={self.timing_steps} must be integers >= 0")
        if any(r.startswith("fixed_k") for r in self.rules):
            raise ValueError("rule names 'fixed_k*' are the timing study's: rename the rule")
        if not self.sweep_tasks:
            raise ValueError("sweep_tasks must name at least one task")
        if self.base_checkpoints and (self.campaign.get("base") or {}).get("checkpoint") is not None:
            raise ValueError("base_checkpoints and campaign.base.checkpoint both name pi_0: keep one")
        return self

    def budgets_of(self, task: str) -> list[int]:
        """The sweep budgets of ``task``: its ``task_budgets`` entry, else ``budgets``."""
        return self.task_budgets.get(task, self.budgets)

    def timing_budget_of(self, task: str) -> int:
        """The budget of ``task``'s timing study (default: its sweep's largest)."""
        return self.timing_budget or max(self.budgets_of(task))


@dataclass(frozen=True)
class Cell:
    """One grid point: a campaign round of ``rule`` at ``budget`` on ``task`` with ``seed``; ``part``: its study."""

    task: str
    seed: int
    rule: str
    budget: int
    part: str  # "sweep", "timing" or "table"

    @property
    def key(self) -> tuple[str, int, str, int]:
        """What identifies the cell's result (the same cell may belong to two parts)."""
        return (self.task, self.seed, self.rule, self.budget)


def load_bench_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> BenchConfig:
    """Read a bench YAML (None: defaults) with ``key.sub=value`` overrides; variant files are read here."""
    tree = read_config_tree(path, overrides, kind="bench config")
    try:
        config = BenchConfig.model_validate(tree)
    except ValidationError as err:
        raise ValueError(f"invalid bench config ({path or 'defaults'}):\n  {describe_errors(err)}") from None
    register_variants(config.variants)
    for task in [*config.sweep_tasks, *config.table_tasks]:
        get_task(task)  # unknown names raise
    # a family no task of this grid has is kept (a grid narrowed with --set keeps its config), a name no task has is not
    known = {get_task(task).family for task in task_names()}
    for family, path in config.base_checkpoints.items():
        if family not in known:
            raise ValueError(f"base_checkpoints names family {family!r}, which no task has: {sorted(known)}")
        missing = [name for name in (META_FILE, WEIGHTS_FILE) if not (Path(path) / name).is_file()]
        if missing:  # what the campaign's adoption needs (Campaign._check_base_checkpoint), refused before any cell
            raise ValueError(
                f"base_checkpoints.{family}={path!r} is not a checkpoint directory: it needs {META_FILE} and "
                f"{WEIGHTS_FILE} (missing: {', '.join(missing)})"
            )
    for rule in [*config.rules, *(f"fixed_k{k}" for k in config.timing_steps)]:  # every rule's campaign, now
        cell_config(config, Cell(config.sweep_tasks[0], config.seeds[0], rule, min(config.budgets), "sweep"))
    return config


def cell_config(config: BenchConfig, cell: Cell) -> CampaignConfig:
    """The campaign config of one cell: the shared settings, the rule's overrides, B and its fine-tune steps."""
    tree = _merge(copy.deepcopy(config.campaign), _rule_overrides(config, cell.rule))
    tree = _merge(
        tree,
        {
            "name": f"{config.name}-{cell.task}-s{cell.seed}-{cell.rule}-B{cell.budget}",
            "task": cell.task,
            "seed": cell.seed,
            "rounds": 1,
            "variants": config.variants,
            "collection": {"budget": cell.budget},
            "finetune": {"steps": config.finetune.steps(cell.budget)},
            "wandb": {"mode": "disabled"},  # one W&B run for the bench, not one per cell
        },
    )
    try:
        return CampaignConfig.model_validate(tree)
    except ValidationError as err:
        raise ValueError(
            f"bench rule {cell.rule!r} on {cell.task}: invalid campaign config:\n  {describe_errors(err)}"
        ) from None


def _prep_config(config: BenchConfig, task: str, seed: int) -> CampaignConfig:
    """The preparation campaign of a variant: every rule's gate inputs in one gate phase (Diff-DAgger's scorer)."""
    adopted = config.base_checkpoints.get(get_task(task).family)
    tree = _merge(
        copy.deepcopy(config.campaign),
        {
            **({"base": {"checkpoint": adopted}} if adopted is not None else {}),
            "name": f"{config.name}-prep-{task}-s{seed}",
            "task": task,
            "seed": seed,
            "rounds": 1,
            "variants": config.variants,
            "acquisition": {"rule": "diff_dagger"},
            "fta": {"enabled": False, "tolerance": "calibrated"},
            "wandb": {"mode": "disabled"},
        },
    )
    return CampaignConfig.model_validate(tree)


def _rule_overrides(config: BenchConfig, rule: str) -> dict[str, Any]:
    if rule.startswith("fixed_k"):
        k = int(rule[len("fixed_k") :])
        return {"acquisition": {"rule": "fixed_step", "takeover_step": k}, "fta": {"enabled": False}}
    return config.rules[rule]


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    for k, v in b.items():
        a[k] = _merge(dict(a[k]), v) if isinstance(v, dict) and isinstance(a.get(k), dict) else copy.deepcopy(v)
    return a


class Bench:
    """Runs (or resumes) a bench in ``run_dir``; :meth:`run` returns the result rows."""

    def __init__(
        self,
        config: BenchConfig,
        run_dir: str | Path,
        *,
        backend: Backend | None = None,
        progress: Progress | None = None,
        on_cell: Callable[[Cell, dict[str, Any]], None] | None = None,
        archive: str | os.PathLike[str] | None = None,
        replace_tasr_references: bool = False,
        shard: tuple[int, int] | None = None,
    ) -> None:
        self.config, self.dir = config, BenchDir(run_dir)
        self.shard = _check_shard(config, shard, archive)
        if self.shard is not None:  # this shard's settings, fixed by the config alone (see mine)
            k, n = self.shard
            self._own = {st for i, st in enumerate(self.settings()) if i % n == k}
        self.replace_tasr_references = replace_tasr_references
        self.backend, self.progress, self.on_cell = backend, progress or Progress(), on_cell
        self.results_path = self.dir.acquisition
        self.archive = Archive(archive) if archive is not None else None
        self._results_lock = threading.Lock()  # concurrent cells append rows and save the archive
        #: Seconds each setting's preparation and detection took in this process (the progress line's estimate).
        self.prep_seconds: list[float] = []

    # -- the grid --------------------------------------------------------------------------------------
    def sweep_cells(self) -> list[Cell]:
        """Per sweep task and seed: every rule at every budget, then the timing study."""
        c = self.config
        cells = []
        for t in c.sweep_tasks:
            kb = c.timing_budget_of(t)
            for s in c.seeds:
                cells += [Cell(t, s, r, b, "sweep") for r in c.rules for b in c.budgets_of(t)]
                cells += [Cell(t, s, f"fixed_k{k}", kb, "timing") for k in c.timing_steps]
        return cells

    def table_tasks(self) -> list[str]:
        """The tasks of the Table I point: the sweep's and the table's, but those with their own sweep budgets."""
        c = self.config
        return [t for t in dict.fromkeys([*c.sweep_tasks, *c.table_tasks]) if t not in c.task_budgets]

    def table_cells(self, budget: int) -> list[Cell]:
        """Every rule on every task of :meth:`table_tasks` at the Table I budget."""
        c = self.config
        return [Cell(t, s, r, budget, "table") for t in self.table_tasks() for s in c.seeds for r in c.rules]

    def planned(self) -> int:
        """How many distinct cells the grid (or this shard) has; the Table I point at its most likely budget."""
        if self.config.detection_only:
            return 0
        return len({c.key for c in self._planned_cells()})

    def _planned_cells(self) -> list[Cell]:
        """The cells of this bench (or shard), the Table I point at its most likely budget (the largest unless set)."""
        budget = self.config.table_budget or max(self.config.budgets)
        return [c for c in [*self.sweep_cells(), *self.table_cells(budget)] if self.mine(c.task, c.seed)]

    def prepared(self, task: str, seed: int) -> bool:
        """The setting's preparation (its gate) and, when the bench has them, its detection tables are written."""
        name = self.dir.setting(task, seed)
        detected = not self.config.quality.detection or self.dir.detection_done(name)
        return detected and self.dir.prep(name).done(Phase.GATE, 0) is not None

    def settings_to_prepare(self) -> int:
        """How many of the settings with a cell to run have no preparation yet (Table I at its likeliest budget)."""
        if self.config.detection_only:
            return 0
        done = {cell_key(r) for r in self.rows()}
        waiting = {(c.task, c.seed) for c in self._planned_cells() if c.key not in done}
        return sum(not self.prepared(t, s) for t, s in waiting)

    def mine(self, task: str, seed: int) -> bool:
        """Whether this bench runs the setting (always, unless it is one shard of several).

        With ``shard = (k, n)``: when the setting's index in :meth:`settings` is ``k`` modulo ``n``, fixed by the
        config alone, so every shard and every resume agree. A setting no longer in the grid (its lists shrank) is
        no shard's: its archived rows stay as the archive holds them.
        """
        return self.shard is None or (task, int(seed)) in self._own

    def table_budget(self, rows: list[dict[str, Any]]) -> int:
        """The largest sweep budget at which no rule's mean OOD success (over seeds) is above the threshold."""
        if self.config.table_budget is not None:
            return self.config.table_budget
        ok = min(self.config.budgets)
        for b in sorted(self.config.budgets):
            means = []
            for rule in self.config.rules:
                vals = [
                    float(r["success_ood"])
                    for r in rows
                    if r["rule"] == rule and int(r["budget"]) == b and r.get("task") not in self.config.task_budgets
                ]
                means.append(np.mean(vals) if vals else np.nan)
            if all(np.isfinite(m) and m <= self.config.table_threshold for m in means):
                ok = b
        return ok

    # -- running ---------------------------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        """The sweep, then the table at its budget; finished cells are skipped (one bench per run dir at a time)."""
        with self.dir.lock():
            return self._run()

    def _run(self) -> list[dict[str, Any]]:
        self.save_config()
        if self.archive is not None:
            self._check_saved(self.archive.dir.config, what="archive")
            restored = self.archive.restore(self.dir, FIELDS)
            if restored:
                self.progress.note(f"restored {restored} finished cells from the archive {self.archive.root}")
        owns = self.backend is None
        if self.backend is None:
            self.backend = make_backend(self.config.campaign.get("resources", {}).get("backend", "ray"))
        try:
            if self.config.detection_only:
                self._run_detection_only()
                return self.rows()
            self._run_cells(self.sweep_cells())
            budget = self.table_budget(self.rows())
            tasks = list(dict.fromkeys(c.task for c in self.table_cells(budget)))
            self.dir.results.mkdir(parents=True, exist_ok=True)
            self.dir.table.write_text(json.dumps({"budget": budget, "tasks": tasks}))
            self._run_cells(self.table_cells(budget))
            for task, seed in dict.fromkeys((c.task, c.seed) for c in [*self.sweep_cells(), *self.table_cells(budget)]):
                if self.mine(task, seed):
                    self._detect(task, seed)  # settings whose cells had all finished before detection existed
            self._finish()
        finally:
            if owns:
                self.backend.shutdown()
        return self.rows()

    def settings(self) -> list[tuple[str, int]]:
        """Every (task, seed) of the grid: the sweep's and the table's tasks, each with every seed."""
        tasks = dict.fromkeys([*self.config.sweep_tasks, *self.config.table_tasks])
        return [(t, s) for t in tasks for s in self.config.seeds]

    def _run_detection_only(self) -> None:
        """Each setting's preparation and detection tables (a restored setting is skipped whole), then the report."""
        for task, seed in self.settings():
            if self.mine(task, seed) and not self.dir.detection_done(self.dir.setting(task, seed)):
                self._prepare(task, seed)
                self._detect(task, seed)
        self._finish()

    def _finish(self) -> None:
        """Every setting's detection tables gathered, the report published, then the results archived."""
        self._gather_detection()
        self._save_archive(publish=True)

    def runs(self, row: dict[str, Any]) -> bool:
        """Whether a result row is one of this bench's cells: a setting it runs, a rule and budget of its grid."""
        return cell_key(row) in self._own_keys()

    def _own_keys(self) -> set[tuple[str, int, str, int]]:
        """The keys of every cell this bench (shard) runs, the Table I point at each budget it may take."""
        c = self.config
        table = [c.table_budget] if c.table_budget is not None else c.budgets
        cells = [*self.sweep_cells(), *(cell for b in table for cell in self.table_cells(b))]
        return {cell.key for cell in cells if self.mine(cell.task, cell.seed)}

    def _pull_archive(self) -> None:
        """The archive's rows of the cells this bench does not hold, as the archive holds them now, into the run dir.

        Rows, traces and detection tables: so the report is the whole archive's and the save drops nothing another
        bench saved. Any number of benches may share an archive at once: shards of one grid, and run dirs whose grids
        differ in their lists (other seeds, rules, budgets). A row of a cell this bench runs is the run dir's; every
        other cell's is the archive's (a row it restored earlier that another bench has since superseded goes). Call
        with the archive locked.
        """
        if self.archive is None:
            return
        own = self._own_keys()
        ours = [r for r in self.rows() if cell_key(r) in own]
        held = {cell_key(r) for r in ours}
        theirs = [r for r in self.archive.rows() if cell_key(r) not in held]
        if ours or theirs:
            write_rows(self.results_path, FIELDS, [*ours, *theirs])
        self.archive.restore(self.dir, FIELDS)
        self._gather_detection()  # with the tables just restored

    def publish(self) -> Path:
        """``results/results.md`` and its figures from the CSV, and the same to the bench's W&B run."""
        from tdagger_dist.evaluation.bench_report import write_bench_report

        report = write_bench_report(self.dir.root, switch_cost=self.config.switch_cost)
        assert self.backend is not None
        wandb = self.config.campaign.get("wandb", {})
        log = self.backend.logger(
            str(self.dir.root),
            name=self.config.name,
            config=self.config.model_dump(mode="json"),
            project=wandb.get("project", "tdagger_dist"),
            mode=wandb.get("mode"),
            entity=wandb.get("entity"),
        )
        try:
            images = {f"bench/{p.stem}": str(p) for p in sorted(report.parent.glob("*.png"))}
            log.call("table", "bench/acquisition", self.rows(), images)
            for name in ("detection", "auprc_vs_window"):  # the failure-detection tables, when detection ran
                path = self.dir.result(f"{name}.csv")
                if path.is_file():
                    with path.open(newline="") as f:
                        log.call("table", f"bench/{name}", list(csv.DictReader(f)))
            log.call("finish")
        finally:
            self.backend.stop([log])
        return report

    def preflight(self) -> None:
        """Before a backend starts: the run dir (writable, no other bench in it), its saved bench, a Vulkan device."""
        from tdagger_dist.sim.factory import check_render_device

        self.dir.make()
        with self.dir.lock():
            self.save_config(check_only=True)
        check_render_device()  # every cell simulates

    def save_config(self, *, check_only: bool = False) -> Path:
        """Write ``bench.yaml``; a run dir holding a bench whose cells differ is refused (its cells would mix).

        The grid may grow or shrink (tasks, seeds, budgets, timing steps, rules added or dropped), but what a cell
        *is* (``name``, ``variants``, ``campaign``, ``finetune`` and the definition of every rule kept) may not;
        ``campaign.resources`` and ``campaign.wandb`` say where and how cells run, so they may change too.
        """
        path = self.dir.config
        self._check_saved(path, what="run dir")
        if self.archive is not None:
            self._check_saved(self.archive.dir.config, what="archive")
        if check_only:
            return path
        self.dir.root.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(self.config.model_dump(mode="json"), sort_keys=False))
        return path

    def _check_saved(self, path: Path, *, what: str) -> None:
        """Refuse a saved bench config (the run dir's or the archive's) whose cells differ from this config's."""
        if not path.exists():
            return
        mine = self.config.model_dump(mode="json")
        saved = load_yaml(path, what=f"saved bench config ({what})") or {}
        flag = "--" + what.replace(" ", "-")
        if not isinstance(saved, dict):
            raise ValueError(f"saved bench config {str(path)!r} is not a YAML mapping: use a new {flag}")
        changed = [k for k in CELL_FIELDS if _content(k, saved.get(k)) != _content(k, mine[k])]
        old_rules = saved.get("rules") or {}
        changed += [f"rules.{r}" for r in mine["rules"] if r in old_rules and old_rules[r] != mine["rules"][r]]
        if changed:
            raise ValueError(
                f"{path} holds a bench whose cells differ in {', '.join(changed)}: use a new {flag} "
                "(only the grid's lists may change on a resume)"
            )

    def rows(self) -> list[dict[str, Any]]:
        """Every finished cell's result row."""
        if not self.results_path.exists():
            return []
        with self.results_path.open(newline="") as f:
            return list(csv.DictReader(f))

    def finished(self) -> int:
        """How many of the planned cells (of this shard) are finished, in the run dir or (restored) in the archive.

        A sweep row of a cell the grid no longer has (its lists shrank) is not counted: it is not one of
        :meth:`planned`. Table I rows count (their budget is known only once the sweep is done).
        """
        rows = [*self.rows(), *(self.archive.rows() if self.archive is not None else [])]
        planned = {c.key for c in self._planned_cells()}
        return len(
            {
                cell_key(r)
                for r in rows
                if self.mine(r["task"], int(r["seed"])) and (cell_key(r) in planned or r.get("part") == "table")
            }
        )

    def _run_cells(self, cells: list[Cell]) -> None:
        def todo(subset: list[Cell]) -> list[Cell]:
            done = {cell_key(r) for r in self.rows()}
            return [c for c in subset if c.key not in done]

        cells = [c for c in cells if self.mine(c.task, c.seed)]
        settings = list(dict.fromkeys((c.task, c.seed) for c in todo(cells)))
        if self.config.concurrent_cells == 1:
            for task, seed in settings:  # setting by setting, each prepared when its first cell comes
                self._prepare_and_detect(task, seed)  # may supersede the setting's archived rows: todo comes after
                for cell in todo([c for c in cells if (c.task, c.seed) == (task, seed)]):
                    self._run_cell(cell)
        else:
            for task, seed in settings:  # before the threads share them
                self._prepare_and_detect(task, seed)
            with ThreadPoolExecutor(self.config.concurrent_cells) as pool:
                list(pool.map(self._run_cell, todo(cells)))

    def _prepare_and_detect(self, task: str, seed: int) -> None:
        """:meth:`_prepare` then :meth:`_detect`, timed into :attr:`prep_seconds` when there was anything to do."""
        start, fresh = time.perf_counter(), not self.prepared(task, seed)
        self._prepare(task, seed)
        self._detect(task, seed)
        if fresh:
            self.prep_seconds.append(time.perf_counter() - start)

    def _prepare(self, task: str, seed: int) -> RunDir:
        """prep/<family>-s<seed> (D_ID, pi_0) and prep/<task>-s<seed> (+ evaluation, gate), each once."""
        family, name = get_task(task).family, self.dir.setting(task, seed)
        fam_dir = self.dir.prep(self.dir.setting(family, seed))
        config = _prep_config(self.config, task, seed)
        if fam_dir.done(Phase.BASE, None) is None:
            how = (
                f"adopted from {config.base.checkpoint}"
                if config.base.checkpoint is not None
                else f"({config.base.steps} behaviour-cloning steps of batch {config.base.batch_size})"
            )
            self.progress.note(
                f"prepare {family} s{seed}: D_ID ({config.demos.episodes} oracle demos), then pi_0 {how}"
            )
            Campaign(config, fam_dir.root, progress=self.progress, backend=self.backend).prepare(
                evaluate=False, gate=False
            )
            fam_dir.reload()
        task_dir = self.dir.prep(name)
        if task_dir.done(Phase.GATE, 0) is None:
            ev = config.evaluation
            self.progress.note(
                f"prepare {task} s{seed}: pi_0's evaluation ({sum(map(ev.episodes_for, ev.conditions))} episodes), "
                f"then round 0's gate ({config.gate.calibration_rollouts} calibration rollouts)"
            )
            if task_dir.done(Phase.BASE, None) is None:
                adopt(fam_dir, task_dir, [(Phase.DEMOS, None), (Phase.BASE, None)], task=task)
            Campaign(config, task_dir.root, progress=self.progress, backend=self.backend).prepare(gate=True)
            task_dir.reload()
        if self.archive is not None:  # before any cell adopts it: the archived cells' setting, or superseded
            moved = self.archive.check(
                name, prep_fingerprint(task_dir), task=task, seed=seed, run=self.dir, gate=task_dir.gate(0)
            )
            if moved:
                logger.warning("bench %s: the archived preparation differs; %d archived cells superseded", name, moved)
                self.progress.note(f"{name}: preparation differs from the archive's, {moved} archived cells rerun")
        return task_dir

    def _detect(self, task: str, seed: int) -> None:
        """The setting's failure-detection tables (once per variant and seed; see ``campaign.quality``).

        The rollouts run on the collectors of a campaign on the setting's preparation (``record_rollouts``).
        """
        setting = self.dir.setting(task, seed)
        if not self.config.quality.detection or self.dir.detection_done(setting):
            return
        start = time.perf_counter()
        q = self.config.quality
        self.progress.note(f"detection {task} s{seed}: {2 * q.rollouts} ID/OOD rollouts to the horizon, every monitor")
        prep = Campaign(
            _prep_config(self.config, task, seed), self.dir.prep(setting).root, progress=self.progress,
            backend=self.backend,
        )  # fmt: skip
        summary = detect_setting(self.dir, task, seed, q, record=prep.record_rollouts)
        self._gather_detection()
        self._save_archive()
        best = summary["best"]
        line = f"best {best['monitor']} AUPRC {best['auprc']:.2f}" if best else "no AUPRC (see skipped)"
        logger.info("detection %s s%d: W = %d, %s (%.0f s)", task, seed, summary["window"], line,
                    time.perf_counter() - start)  # fmt: skip
        self.progress.note(f"detection {task} s{seed}: window {summary['window']}, {line}")

    def _gather_detection(self) -> None:
        gather_detection(self.dir)

    def _tasr(self, cell: Cell, run_dir: RunDir) -> dict[str, Any]:
        if not self.config.quality.tasr:
            return {"tasr": "", "tasr_tolerance": ""}
        if not self.dir.tasr_references(cell.task).is_file():
            self.progress.note(f"TASR {cell.task}: {self.config.quality.references} OOD oracle reference demos")
        references = tasr_references(self.dir, cell.task, self.config.quality.references)
        if self.archive is not None:
            path = self.dir.tasr_references(cell.task)
            moved = self.archive.check(
                f"{cell.task}-tasr", {"references": npz_hash(path)}, task=cell.task, run=self.dir,
                replace_tasr=self.replace_tasr_references,
            )  # fmt: skip
            if moved:
                self.progress.note(f"{cell.task}: new TASR references; {moved} archived TASR values set aside")
        value, tolerance = tasr_of_cell(run_dir, references)
        return {"tasr": round(value, 4), "tasr_tolerance": round(tolerance, 4)}

    def _run_cell(self, cell: Cell) -> dict[str, Any]:
        config = cell_config(self.config, cell)
        prep = self.dir.prep(self.dir.setting(cell.task, cell.seed))
        run_dir = self.dir.cell(*cell.key)
        start = time.perf_counter()
        ev = config.evaluation
        self.progress.note(
            f"cell {cell.task} s{cell.seed} {cell.rule} B={cell.budget}: collect to B, fine-tune "
            f"{config.finetune.steps} steps, evaluate {sum(map(ev.episodes_for, ev.conditions))} episodes"
        )
        if run_dir.done(Phase.GATE, 0) is None:
            shutil.rmtree(run_dir.root, ignore_errors=True)  # a half-adopted cell starts over
            adopt(prep, run_dir, ADOPTED, keep_tolerance=config.fta.tolerance == "calibrated")
        Campaign(config, run_dir.root, progress=self.progress, backend=self.backend).run()
        run_dir.reload()
        row = {**cell_row(cell, run_dir, time.perf_counter() - start), **self._tasr(cell, run_dir)}
        with self._results_lock:
            self._append(row)
            self._save_archive()
        if self.on_cell is not None:
            self.on_cell(cell, row)
        return row

    def _save_archive(self, *, publish: bool = False) -> None:
        """The report so far, then results and detection tables into the archive (no-op without one).

        ``publish``: the report through :meth:`publish` (to W&B too), with or without an archive.
        """
        if self.archive is None:
            if publish:
                self.publish()
            return
        from tdagger_dist.evaluation.bench_report import write_bench_report

        with self.archive.locked():  # another shard's save waits; ours waits for it
            self._pull_archive()
            if publish:
                self.publish()
            elif self.results_path.exists() or self.config.detection_only:  # detection may come before any cell
                write_bench_report(self.dir.root, switch_cost=self.config.switch_cost)
            self.archive.save(self.dir)

    def _append(self, row: dict[str, Any]) -> None:
        self.results_path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.results_path.exists()
        with self.results_path.open("a", newline="") as f:
            w = csv.DictWriter(f, FIELDS)
            if new:
                w.writeheader()
            w.writerow(row)


#: What defines a cell's content (see :meth:`Bench.save_config`); the other fields only choose which cells run.
CELL_FIELDS = ("name", "variants", "campaign", "finetune")


def _content(field: str, value: Any) -> Any:
    """What of a bench-config field defines cells: all of it, but for the campaign's resources and W&B settings."""
    if field == "campaign" and isinstance(value, dict):
        return {k: v for k, v in value.items() if k not in ("resources", "wandb")}
    return value


#: The phases a cell adopts from its variant's preparation.
ADOPTED = [(Phase.DEMOS, None), (Phase.BASE, None), (Phase.EVALUATE, None), (Phase.GATE, 0)]


def adopt(
    src: RunDir,
    dst: RunDir,
    phases: list[tuple[Phase, int | None]],
    *,
    keep_tolerance: bool = True,
    task: str | None = None,
) -> None:
    """Copy ``phases`` (records and their files: the store's D_ID, pi_0, round 0's gate) from ``src`` to ``dst``.

    ``keep_tolerance=False`` drops FTA's calibrated tolerance from the gate (a cell with a fixed tolerance).
    ``task`` makes the copied store a store of that task (a variant adopting its family's ID demos; the store
    refuses a task of another family).
    """
    dst.root.mkdir(parents=True, exist_ok=True)
    for phase, rnd in phases:
        record = src.done(phase, rnd)
        if record is None:
            raise ValueError(f"{src.root}: phase {phase.value} of round {rnd} is not done, nothing to adopt")
        payload = {k: v for k, v in record.items() if k not in ("phase", "round", "at")}
        if phase is Phase.DEMOS:
            shutil.copytree(src.store, dst.store)
            if task is not None:
                with EpisodeStore.open(dst.store, mode="a") as store:
                    store.retag(task, get_task(task).family)
        elif phase is Phase.BASE:
            shutil.copytree(src.checkpoint(0), dst.checkpoint(0))
        elif phase is Phase.GATE:
            gate = src.load_gate(rnd)
            if not keep_tolerance:
                gate = gate.without_tolerance()
                payload["fta_tolerance"] = None
            dst.save_gate(rnd, gate)
        dst.record(phase, rnd, {**payload, "adopted_from": str(src.root)})


def cell_row(cell: Cell, run_dir: RunDir, seconds: float) -> dict[str, Any]:
    """A finished cell's result row (ledger, takeovers, success with its 95 % Wilson interval)."""
    from scipy.stats import binomtest

    coll, ev, base = run_dir.done(Phase.COLLECT, 0), run_dir.done(Phase.EVALUATE, 0), run_dir.done(Phase.EVALUATE, None)
    steps = takeover_steps(run_dir)
    n = int(ev["episodes_per_condition"]["ood"])
    k = int(ev["successes"]["ood"])
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return {
        "task": cell.task,
        "kind": get_task(cell.task).kind,
        "seed": cell.seed,
        "rule": cell.rule,
        "budget": cell.budget,
        "part": cell.part,
        "retained": coll["ledger"]["retained"],
        "wasted": coll["ledger"]["wasted"],
        "episodes": coll["episodes"],
        "takeovers": coll["takeovers"],
        "mean_takeover_step": round(float(np.mean(steps)), 2) if steps else "",
        "success_ood": k / n,
        "ood_successes": k,
        "ood_episodes": n,
        "ci_low": round(float(ci.low), 4),
        "ci_high": round(float(ci.high), 4),
        "success_id": ev["success"].get("id", ""),
        "base_success_ood": base["success"].get("ood", "") if base else "",
        "filled": coll.get("filled", True),
        "seconds": round(seconds, 1),
        "takeover_steps": " ".join(str(s) for s in steps),
    }


def takeover_steps(run_dir: RunDir) -> list[int]:
    """Takeover steps of round 0's retained corrections."""
    with EpisodeStore.open(run_dir.store) as store:
        return [int(m["takeover_step"]) for m in store.metadata(source="correction", round=0)]


def _check_shard(
    config: BenchConfig, shard: tuple[int, int] | None, archive: str | os.PathLike[str] | None
) -> tuple[int, int] | None:
    """``shard = (k, n)``: every n-th setting from the k-th (``Bench.mine``); refused where shards would clash."""
    if shard is None:
        return None
    k, n = (int(v) for v in shard)
    if not 0 <= k < n:
        raise ValueError(f"shard {k}/{n}: want K/N with N >= 1 and 0 <= K < N (shard 0/2 and 1/2 split a grid in two)")
    if n > 1 and archive is None:
        raise ValueError(f"shard {k}/{n}: shards meet in one archive (--archive DIR), the same for every shard")
    if n > 1 and config.table_tasks and config.table_budget is None:
        raise ValueError(
            f"shard {k}/{n}: table_tasks {config.table_tasks} with table_budget unset: each shard would choose the "
            "Table I budget from the rows it has seen; set table_budget so every shard runs the same point"
        )
    return (k, n)
