"""The ``tdagger`` command: the only place that prints and exits."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tdagger_dist.policy.model import PolicyRunner
    from tdagger_dist.sim.registry import VariantSpec

os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
if not os.environ.get("WANDB_API_KEY"):  # W&B goes online only when a key is configured
    os.environ.setdefault("WANDB_MODE", "offline")


def _console():  # rich is imported lazily so `tdagger --help` stays fast
    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 140)


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
        console=_console(),
    )


def cmd_tasks(args: argparse.Namespace) -> int:
    """List the suite."""
    from rich.table import Table

    from tdagger_dist.sim import get_task, task_names

    table = Table(title="ID -> OOD task suite")
    for col in ("task", "kind", "OOD change", "affected phases", "horizon", "milestone"):
        table.add_column(col)
    for name in task_names():
        spec = get_task(name)
        m = spec.milestone
        table.add_row(
            name,
            spec.kind,
            spec.change,
            ", ".join(spec.affected_phases),
            str(spec.max_episode_steps),
            f"{m.stage} by {m.by_step}" if m else "-",
        )
    _console().print(table)
    return 0


def cmd_oracle(args: argparse.Namespace) -> int:
    """Run the scripted oracle and print success rate and episode lengths."""
    from rich.table import Table

    from tdagger_dist.sim import get_task, task_names
    from tdagger_dist.sim.factory import evaluate_oracle

    tasks = task_names() if args.all else [get_task(args.task).name]
    if args.episodes < 1:
        raise ValueError(f"--episodes={args.episodes} must be >= 1")
    conditions = ["id", "ood"] if args.all or args.condition == "both" else [args.condition]
    jobs = [(t, c) for t in tasks for c in conditions]
    results = []
    with _progress() as progress:
        overall = progress.add_task("all", total=len(jobs) * args.episodes, info="") if len(jobs) > 1 else None
        for task, condition in jobs:
            bar = progress.add_task(f"{task} ({condition})", total=args.episodes, info="")

            def tick(_ep: object, bar: int = bar) -> None:
                progress.advance(bar)
                if overall is not None:
                    progress.advance(overall)

            results.append(
                evaluate_oracle(
                    task,
                    condition,
                    args.episodes,
                    seed=args.seed,
                    random_prefix=args.random_prefix,
                    on_episode=tick,
                )
            )
    table = Table(
        title=f"Oracle success ({args.episodes} seeds from {args.seed}"
        + (f", {args.random_prefix} random actions first" if args.random_prefix else "")
        + ")"
    )
    for col in ("task", "condition", "success", "length mean", "length max", "steps/s"):
        table.add_column(col, justify="right" if col not in ("task", "condition") else "left")
    for r in results:
        d = r.as_dict()
        table.add_row(
            r.task,
            r.condition,
            f"{r.successes}/{r.episodes} ({100 * r.success_rate:.0f}%)",
            f"{d['length_mean']:.1f}",
            str(d["length_max"]),
            f"{sum(r.lengths) / r.seconds:.0f}",
        )
    _console().print(table)
    if args.run_dir:
        out = Path(args.run_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "oracle.json").write_text(json.dumps([r.as_dict() for r in results], indent=2))
        _console().print(f"wrote {out / 'oracle.json'}")
    return 0


def cmd_demos(args: argparse.Namespace) -> int:
    """Collect oracle ID demonstrations into a store (created when absent)."""
    from tdagger_dist.sim import get_task
    from tdagger_dist.sim.demos import DEMO_SEED_BASE, collect_oracle_demos
    from tdagger_dist.sim.factory import task_dims
    from tdagger_dist.storage import EpisodeStore

    spec = get_task(args.task)
    if args.episodes < 1:
        raise ValueError(f"--episodes={args.episodes} must be >= 1")
    out = Path(args.out)
    if out.exists() and not (out / "zarr.json").is_file():
        raise ValueError(f"--out={str(out)!r} exists and is not an episode store: choose a new path or a store")
    if (out / "zarr.json").exists():
        store = EpisodeStore.open(out, mode="a")
        try:
            store.check_task(spec.name, spec.family)
        except BaseException:
            store.close()
            raise
    else:
        dims = task_dims(spec.name, args.condition)
        store = EpisodeStore.create(out, **dims, task=spec.name, family=spec.family)
    source = "id_demo" if args.condition == "id" else "offline_bc"
    stored = duplicates = 0
    with store, _progress() as progress:
        bar = progress.add_task(f"{spec.name} ({args.condition}) demos", total=args.episodes, info="")
        demos = collect_oracle_demos(
            spec.name,
            args.condition,
            args.episodes,
            campaign_id=f"demos-{args.condition}",
            seed=DEMO_SEED_BASE + args.seed,
            source=source,
        )
        for episode in demos:
            result = store.add_episode(episode)
            stored += result.stored
            duplicates += result.status == "duplicate"
            progress.advance(bar)
        n_steps, n_episodes = store.n_steps, store.n_episodes
    _console().print(
        f"{stored} new {source} episodes ({duplicates} already stored) -> {out}: "
        f"{n_episodes} episodes, {n_steps} steps in the store"
    )
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Behaviour cloning on the store's ID demos (or fine-tuning with corrections) -> a checkpoint."""
    from tdagger_dist.learner import TrainConfig, TrainProgress, train_policy
    from tdagger_dist.policy import PolicyConfig, load_checkpoint, save_checkpoint
    from tdagger_dist.sim import get_task
    from tdagger_dist.storage import EpisodeStore

    spec = get_task(args.task)
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise ValueError(f"--out={args.out!r} is a file; a checkpoint is a directory")
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    with EpisodeStore.open(args.store, mode="r") as store:
        store.check_task(spec.name, spec.family)
        init, normalizer, version = None, None, 0
        if args.init:
            base, policy_config, normalizer, meta = load_checkpoint(args.init, obs_dim=store.dims["obs_dim"])
            init, version = base.state_dict(), int(meta["version"]) + 1
        else:
            policy_config = PolicyConfig(obs_dim=store.dims["obs_dim"], act_dim=store.dims["act_dim"])
        ratio = (1, 1) if args.init and args.with_corrections else (1, 0)
        with _progress() as progress:
            bar = progress.add_task("train", total=config.steps, info="")

            def tick(p: TrainProgress) -> None:
                progress.update(bar, completed=p.step, info=f"loss {p.loss:.4f}  {p.samples_per_s:.0f} samples/s")

            result = train_policy(
                store, policy_config, config, ratio=ratio, init_weights=init, normalizer=normalizer, on_progress=tick
            )
    out = save_checkpoint(
        args.out,
        result.policy,
        policy_config,
        result.normalizer,
        version=version,
        extra={
            "task": args.task,
            "store": str(args.store),
            "steps": config.steps,
            "ratio": list(ratio),
            "final_loss": result.losses[-1],
        },
    )
    _console().print(
        f"trained {config.steps} steps ({result.samples_per_s:.0f} samples/s, {result.seconds:.0f} s), "
        f"final loss {result.losses[-1]:.4f} -> {out}"
    )
    return 0


def _task_runner(ckpt: str, spec: VariantSpec) -> tuple[PolicyRunner, dict[str, object]]:
    """The checkpoint's runner for ``spec``'s env, checked against that env's dimensions.

    The env is the checkpoint's kind: a camera policy's renders frames of its size (and has a camera policy's
    ``obs_dim``), a state policy's none.
    """
    from tdagger_dist.policy import load_runner
    from tdagger_dist.policy.checkpoint import checkpoint_config
    from tdagger_dist.sim.factory import camera_kwargs, task_dims

    config, _ = checkpoint_config(ckpt)
    dims = task_dims(spec.name, **camera_kwargs(config.image_size))
    return load_runner(ckpt, spec.instruction, obs_dim=dims["obs_dim"], act_dim=dims["act_dim"])


def cmd_rollout(args: argparse.Namespace) -> int:
    """Autonomous success of a checkpoint on held-out seeds."""
    from tdagger_dist.evaluation import evaluate_success
    from tdagger_dist.sim import get_task

    spec = get_task(args.task)
    runner, meta = _task_runner(args.ckpt, spec)
    conditions = ["id", "ood"] if args.condition == "both" else [args.condition]
    results = []
    with _progress() as progress:
        for condition in conditions:
            bar = progress.add_task(f"{spec.name} ({condition})", total=args.episodes, info="")
            wins = [0]

            def tick(r, bar: int = bar, wins: list[int] = wins) -> None:
                wins[0] += r.success
                progress.update(bar, advance=1, info=f"{wins[0]} successes")

            results.append(
                evaluate_success(
                    runner,
                    spec.name,
                    condition,
                    args.episodes,
                    execute=runner.config.execute,
                    seed=args.seed,
                    on_episode=tick,
                )
            )
    for r in results:
        _console().print(
            f"{r.task} ({r.condition}): {r.successes}/{r.episodes} = {100 * r.success_rate:.0f}% success "
            f"(policy version {meta['version']}, mean length {r.mean_length:.1f}, {r.seconds:.0f} s)"
        )
    return 0


def cmd_rollouts(args: argparse.Namespace) -> int:
    """Detection rollouts of a checkpoint: N ID and N OOD to the horizon, every query recorded -> a rollout set."""
    from tdagger_dist.rollouts.recorded import record_rollouts
    from tdagger_dist.sim import get_task
    from tdagger_dist.storage.rollout_set import write_rollout_set

    spec = get_task(args.task)
    if args.episodes < 1:
        raise ValueError(f"--episodes={args.episodes} must be >= 1")
    if args.samples < 0 or args.samples == 1:
        raise ValueError(f"--samples={args.samples} must be 0 or >= 2 (STAC compares sample sets)")
    out = Path(args.out)
    if out.exists():
        raise ValueError(f"--out={str(out)!r} already exists: a rollout set is written once (choose a new path)")
    runner, meta = _task_runner(args.ckpt, spec)
    conditions = ("id", "ood") if args.condition == "both" else (args.condition,)
    with _progress() as progress:
        bar = progress.add_task(f"{spec.name} rollouts", total=args.episodes * len(conditions), info="")
        wins = {c: 0 for c in conditions}

        def tick(r) -> None:
            wins[r.condition] += r.success
            progress.update(bar, advance=1, info=", ".join(f"{c} {n} ok" for c, n in wins.items()))

        rollouts = record_rollouts(
            runner, spec.name, args.episodes, conditions=conditions, seed=args.seed, samples=args.samples,
            on_rollout=tick,
        )  # fmt: skip
    written = write_rollout_set(
        out, rollouts, task=spec.name, family=spec.family, checkpoint=str(args.ckpt),
        policy_version=int(meta["version"]), execute=runner.config.execute, samples=args.samples,
    )  # fmt: skip
    for c in conditions:
        rs = [r for r in rollouts if r.condition == c]
        first = [r.success_step for r in rs if r.success]
        earliest = f", earliest success at step {min(first)}" if first else ""
        _console().print(f"{spec.name} ({c}): {wins[c]}/{len(rs)} succeeded{earliest}")
    queries = sum(len(r.query_steps) for r in rollouts)
    _console().print(f"{len(written)} rollouts, {queries} queries -> {out}")
    return 0


def cmd_detect(args: argparse.Namespace) -> int:
    """Every failure monitor on one rollout set -> detection.csv, scores.csv, auprc_vs_window.csv."""
    import csv

    from tdagger_dist.evaluation.detect import DETECTION_FIELDS, SCORE_FIELDS, detect, policy_reference
    from tdagger_dist.evaluation.monitors import monitor_names
    from tdagger_dist.policy import load_runner
    from tdagger_dist.sim import get_task
    from tdagger_dist.storage import EpisodeStore
    from tdagger_dist.storage.rollout_set import RolloutSet

    rollout_set = RolloutSet(args.rollouts)
    spec = get_task(rollout_set.task)
    unknown = sorted(set(args.monitors or []) - set(monitor_names()))
    if unknown:
        raise ValueError(f"--monitors {unknown}: unknown; choose from {monitor_names()}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out={str(out)!r} is a file; it must be a directory")
    with EpisodeStore.open(args.store, mode="r") as store:
        store.check_task(spec.name, spec.family)
        runner, _ = load_runner(
            args.ckpt, spec.instruction, obs_dim=store.dims["obs_dim"], act_dim=store.dims["act_dim"]
        )
        reference = policy_reference(runner, store)
    result = detect(rollout_set, reference, monitors=args.monitors, window=args.window)
    out.mkdir(parents=True, exist_ok=True)
    tables = {
        "detection.csv": (DETECTION_FIELDS, result.rows),
        "scores.csv": (SCORE_FIELDS, result.scores),
        "auprc_vs_window.csv": (
            ("monitor", "window", "auprc"),
            [{"monitor": m, "window": w, "auprc": a} for m, curve in result.curves.items() for w, a in curve],
        ),
    }
    for name, (fields, rows) in tables.items():
        with (out / name).open("w", newline="") as f:
            w = csv.DictWriter(f, fields, extrasaction="ignore")
            w.writeheader()
            w.writerows({"task": spec.name, "seed": args.seed, **r} for r in rows)
    console = _console()
    console.print(
        f"{spec.name}: {len(rollout_set)} rollouts, {len(result.calibration)} successful ID ones held out to "
        f"calibrate (W = {result.window} queries and the thresholds), the rest scored"
    )
    for r in result.rows:
        ci = f"[{r['auprc_lo']}, {r['auprc_hi']}]" if r["auprc_lo"] != "" else ""
        within = f"  within OOD {r['auroc_ood']:.3f}" if r["auroc_ood"] != "" else ""
        console.print(
            f"  {r['monitor']:<12} AUPRC {r['auprc']:.3f} {ci}  AUROC {r['auroc']:.3f}{within}  ({r['kind']})"
        )
    console.print(f"  chance (share of failures) {result.rows[0]['chance']:.3f}")
    for name, why in result.skipped.items():
        console.print(f"  {name} skipped: {why}")
    console.print(f"-> {out}")
    return 0


def _phase_label(name: str, round: int | None) -> str:
    """``demos``, ``train base``, ``evaluate base``, ``round 0 collect``, ..."""
    if round is not None:
        return f"round {round} {name}"
    return name if name in ("demos", "detection rollouts") else f"{'train' if name == 'base' else name} base"


class _RichProgress:
    """The campaign's progress on a rich console: one bar per phase, one line per resumed phase and round."""

    def __init__(self, console) -> None:
        self.console = console

    def phase(self, name: str, round: int | None, total: int | None):
        from contextlib import contextmanager

        label = _phase_label(name, round)

        @contextmanager
        def running():
            with _progress() as bars:
                bar = bars.add_task(label, total=total, info="")

                def advance(n: int = 1, **fields) -> None:
                    info = "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())
                    bars.update(bar, advance=n, info=info)

                yield advance
                if total is None:
                    bars.update(bar, total=1, completed=1)

        return running()

    def skipped(self, name: str, round: int | None, record: dict) -> None:
        self.console.print(f"[dim]{_phase_label(name, round)}: done at {record.get('at', '?')} (resumed)[/dim]")

    def note(self, text: str) -> None:
        self.console.print(text, highlight=False)

    def round_done(self, s: dict) -> None:
        success = s["success"] or {}
        base = s["base_success"] or {}
        cells = "  ".join(
            f"{c.upper()} {100 * base.get(c, float('nan')):.0f}% -> {100 * v:.0f}%" for c, v in success.items()
        )
        tol = s.get("fta_tolerance")
        tol_text = f", FTA tolerance {tol:.3g}" if isinstance(tol, float) else ""
        if s.get("filled", True):
            short = ""
        elif s.get("stopped_by_expert_time"):
            short = ", ended short: the expert-time budget was spent"
        else:
            short = f", ended short at max_episodes={s.get('max_episodes')}"
        self.console.print(
            f"[bold]round {s['round']}[/bold]: gamma_B {s['gamma_B']:.3g} -> {s['gamma_final']:.3g}{tol_text}, "
            f"{s['takeovers']} takeovers in {s['episodes']} episodes, retained {s['retained']}/{s['budget']}{short} "
            f"(wasted {s['wasted']}); success (base -> now) {cells}"
        )


def cmd_campaign(args: argparse.Namespace) -> int:
    """Run (or resume) a multi-round campaign (Ray or in-process, per ``resources.backend``) and write its report."""
    from tdagger_dist.actors.backend import make_backend
    from tdagger_dist.campaign.config import load_config
    from tdagger_dist.campaign.driver import Campaign
    from tdagger_dist.evaluation.report import write_report

    config = load_config(args.config, args.set or [], variant_files=args.variants or [])
    run_dir = Path(args.run_dir or Path("runs") / config.name).resolve()
    console = _console()
    kind = config.resources.backend
    if args.address and kind != "ray":
        raise ValueError(f"--address={args.address!r} needs resources.backend=ray (the config says {kind!r})")
    # Ray workers get this process's settings, except inside a Ray job, whose runtime env already carries them (Ray
    # refuses to merge two runtime envs that set the same variable).
    in_job = "RAY_JOB_CONFIG_JSON_ENV_VAR" in os.environ
    runtime_env = None if in_job else {"env_vars": {k: os.environ[k] for k in _FORWARDED_ENV if k in os.environ}}
    Campaign(config, run_dir).preflight()  # run dir, saved config, store: refused before Ray starts
    backend = make_backend(kind, address=args.address, runtime_env=runtime_env, dashboard_host=args.dashboard_host)
    console.print(
        f"campaign {config.name!r} on {config.task}, {config.rounds} rounds, backend {kind}, run dir {run_dir}"
    )
    if backend.dashboard_url:
        console.print(f"Ray dashboard: http://{backend.dashboard_url}")
    try:
        Campaign(config, run_dir, progress=_RichProgress(console), backend=backend).run()
    finally:
        backend.shutdown()
    report = write_report(run_dir)
    console.print(f"report: {report}")
    return 0


def _shard(text: str) -> tuple[int, int]:
    """``--shard K/N`` as ``(K, N)``; the range is the bench's to check (``Bench``)."""
    k, sep, n = text.partition("/")
    try:
        if not sep:
            raise ValueError
        return int(k), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not K/N (two integers, e.g. 0/2)") from None


def cmd_bench(args: argparse.Namespace) -> int:
    """Run (or resume) the acquisition benchmark grid and write results/results.md."""
    from tdagger_dist.actors.backend import make_backend
    from tdagger_dist.campaign.bench import Bench, load_bench_config

    config = load_bench_config(args.config, args.set or [])
    if args.variants:
        from tdagger_dist.sim import load_variants

        extra = [v.model_dump(mode="json") for v in load_variants(args.variants)]
        config = config.model_copy(update={"variants": [*config.variants, *extra]})
    run_dir = Path(args.run_dir or Path("runs") / config.name).resolve()
    console = _console()
    kind = config.campaign.get("resources", {}).get("backend", "ray")
    in_job = "RAY_JOB_CONFIG_JSON_ENV_VAR" in os.environ
    runtime_env = None if in_job else {"env_vars": {k: os.environ[k] for k in _FORWARDED_ENV if k in os.environ}}
    archive = Path(args.archive).resolve() if args.archive else None
    Bench(config, run_dir, archive=archive, shard=args.shard).preflight()  # refused before Ray starts
    backend = make_backend(kind, address=args.address, runtime_env=runtime_env, dashboard_host=args.dashboard_host)
    bench = Bench(
        config, run_dir, backend=backend, progress=_QuietProgress(console), archive=archive,
        replace_tasr_references=args.replace_tasr_references, shard=args.shard,
    )  # fmt: skip
    sweep = bench.sweep_cells()
    if config.detection_only:
        console.print(
            f"bench {config.name!r}: failure detection only, on {len(bench.settings())} settings (tasks x seeds), "
            f"no cells; backend {kind}, run dir {run_dir}"
        )
    else:
        table = len(bench.table_tasks())
        console.print(
            f"bench {config.name!r}: {len(sweep)} sweep/timing cells on {len(config.sweep_tasks)} tasks x "
            f"{len(config.seeds)} seeds, then "
            + (f"the Table I point on {table} tasks" if table else "no Table I point")
            + f"; backend {kind}, run dir {run_dir}"
        )
    if backend.dashboard_url:
        console.print(f"Ray dashboard: http://{backend.dashboard_url}")
    planned, done, spent = bench.planned(), [bench.finished()], []
    if args.shard is not None:
        mine = [f"{t} s{s}" for t, s in bench.settings() if bench.mine(t, s)]
        console.print(f"shard {args.shard[0]}/{args.shard[1]}: {len(mine)} settings ({', '.join(mine)})")
    if not config.detection_only:
        console.print(f"{planned} cells, {done[0]} already finished" + (f"; archive {archive}" if archive else ""))
    elif archive:
        console.print(f"archive {archive}")

    def on_cell(cell, row) -> None:
        done[0] += 1
        spent.append(float(row["seconds"]))
        left = _time_left(max(planned - done[0], 0), spent, bench.settings_to_prepare(), bench.prep_seconds)
        console.print(
            f"[{done[0]}/{planned}] {cell.task} s{cell.seed} {cell.rule} B={cell.budget} ({cell.part}): OOD "
            f"{row['ood_successes']}/{row['ood_episodes']} (base {row['base_success_ood']}), "
            f"{row['takeovers']} takeovers in {row['episodes']} episodes, retained {row['retained']}, "
            f"{row['seconds']:.0f} s; {left}"
        )

    bench.on_cell = on_cell
    try:
        bench.run()
    finally:
        backend.shutdown()
    table = "detection.csv" if config.detection_only else "acquisition.csv"
    console.print(f"results: {run_dir / 'results' / table}, {run_dir / 'results' / 'results.md'}")
    return 0


def _time_left(cells: int, cell_seconds: list[float], settings: int, prep_seconds: list[float]) -> str:
    """``about 2.9 h left (41 cells, 3 settings to prepare)``: the cells and the preparations still to come.

    Each at the mean of those this process ran; a preparation not yet timed here is counted, not estimated.
    """

    def mean(xs: list[float]) -> float:
        return sum(xs) / len(xs) if xs else 0.0

    def count(n: int, what: str) -> str:
        return f"{n} {what}" if n == 1 else f"{n} {what}s"

    hours = (cells * mean(cell_seconds) + settings * mean(prep_seconds)) / 3600
    what = count(cells, "cell") + (f", {count(settings, 'setting')} to prepare" if settings else "")
    untimed = ", preparation not yet timed" if settings and not prep_seconds else ""
    return f"about {hours:.1f} h left ({what}{untimed})"


class _QuietProgress(_RichProgress):
    """A bench's cells: the phase bars, without a line per resumed phase (every cell adopts four)."""

    def skipped(self, name: str, round: int | None, record: dict) -> None:
        pass

    def round_done(self, s: dict) -> None:
        pass


def cmd_verify(args: argparse.Namespace) -> int:
    """Check run directories' invariants; exit 1 when any is violated."""
    from tdagger_dist.campaign.verify import run_dirs, verify_run_dir

    console = _console()
    bad = checked = 0
    for root in args.run_dir:
        for path in run_dirs(root):
            result = verify_run_dir(path)
            checked += 1
            violations = result.violations
            bad += bool(violations)
            status = "[green]ok[/green]" if not violations else f"[red]{len(violations)} violated[/red]"
            console.print(f"{path}: {status} ({len(result.findings)} checks)")
            for f in result.findings:
                if not f.ok:
                    console.print(f"  [red]violated[/red] {f.check}: {f.detail}", markup=True, highlight=False)
                elif f.note or args.all:
                    console.print(f"  {'note' if f.note else 'ok'} {f.check}: {f.detail}", highlight=False)
    console.print(f"{checked} run dirs checked, {bad} with violations")
    return 1 if bad else 0


def cmd_report(args: argparse.Namespace) -> int:
    """Rebuild a report from what a directory holds: a bench (run dir or archive) or a campaign run dir."""
    import yaml

    from tdagger_dist.campaign.archive import Archive
    from tdagger_dist.evaluation.bench_report import write_bench_report
    from tdagger_dist.evaluation.report import write_report
    from tdagger_dist.evaluation.seed_report import DEFAULT_SWITCH_COST
    from tdagger_dist.storage.run_dir import RunDir

    root = Path(args.dir)
    if not root.is_dir():
        raise ValueError(f"report: {str(root)!r} is not a directory")
    results = root / "results"
    if (results / "acquisition.csv").exists() or (results / "detection.csv").exists():
        cost = args.switch_cost
        if cost is None:  # the bench's own cost per intervention, as its report was written
            saved = root / "bench.yaml"
            tree = yaml.safe_load(saved.read_text()) if saved.is_file() else None
            cost = float((tree or {}).get("switch_cost", DEFAULT_SWITCH_COST))
        if cost < 0:
            raise ValueError(f"report: --switch-cost={cost} must be >= 0")
        with Archive(root).locked():  # a bench saving into it waits (and is waited for)
            path = write_bench_report(root, switch_cost=cost)
    elif args.switch_cost is not None:
        raise ValueError(f"report: --switch-cost is a bench report's, and {root} holds no bench results")
    elif not RunDir(root).config.is_file():
        raise ValueError(
            f"report: {root} holds neither a bench's results (results/acquisition.csv or results/detection.csv) nor "
            "a campaign (config.yaml)"
        )
    else:
        path = write_report(root)
    _console().print(f"report: {path}")
    return 0


def cmd_teleop(args: argparse.Namespace) -> int:
    """Join a running campaign's expert pool as a person: serve the teleoperation page, print its URL."""
    import json
    import time

    from tdagger_dist.storage.run_dir import RunDir

    path = RunDir(args.run_dir).teleop
    if not path.is_file():
        raise ValueError(
            f"no {path.name} in {args.run_dir}: start a campaign with experts.kind=human or mixed there first (it "
            "writes the file when its page is up)"
        )
    info = json.loads(path.read_text())
    console = _console()
    if info.get("backend") != "ray":
        console.print(f"the campaign (local backend) serves its own page: {info['url']}", highlight=False)
        return 0
    from tdagger_dist.actors.backend import make_backend
    from tdagger_dist.experts.teleop import TeleopServer, make_app, new_token

    backend = make_backend("ray", address=args.address or info.get("ray_address"))
    token = new_token()
    pool = backend.named_client(info["pool"], timeout_s=30.0, namespace=info.get("ray_namespace"))
    app = make_app(pool, token, rate_hz=float(info.get("rate_hz", 10.0)))
    server = TeleopServer(app, host=args.host, port=args.port).start()
    console.print(f"teleoperation page: {server.url(token)}  (Ctrl-C to leave)", highlight=False)
    try:
        while True:
            time.sleep(1.0)
    finally:
        server.stop()


def cmd_export(args: argparse.Namespace) -> int:
    """Export a store (or a run dir's store) as an npz bundle or a LeRobotDataset v3.0."""
    from tdagger_dist.storage import EpisodeStore
    from tdagger_dist.storage.export import export_lerobot, export_npz

    path = Path(args.store)
    if (path / "store").is_dir() and not (path / "zarr.json").exists():
        path = path / "store"  # a run dir
    source = args.source or None
    with EpisodeStore.open(path, mode="r") as store:
        if args.format == "npz":
            out, n = export_npz(store, args.out), store.n_episodes
        else:
            try:
                dataset = export_lerobot(store, args.repo_id, args.out, fps=args.fps, source=source, round=args.round)
            except ImportError as err:
                raise ValueError(str(err)) from None
            out, n = Path(args.out), dataset.num_episodes
    print(f"exported {n} episodes of {path} to {out} ({args.format})")  # noqa: T201
    return 0


DASHBOARD_HELP = (
    "interface of an embedded Ray instance's dashboard (default 127.0.0.1: this machine only; 0.0.0.0 opens it to "
    "the network, with no authentication of its own)"
)
_FORWARDED_ENV = ("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "HF_HUB_OFFLINE", "WANDB_MODE", "WANDB_API_KEY", "VK_ICD_FILENAMES")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(
        prog="tdagger",
        description="Robot-gated DAgger with timing-aware expert takeover (TimelyDAgger) on ManiSkill3 tasks: collect "
        "demonstrations, train policies, run multi-round campaigns on Ray or in-process, compare acquisition rules "
        "(bench), score failure monitors and check run directories.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--variants",
        action="append",
        metavar="FILE",
        help="a YAML file of your own ID->OOD variants (see `tdagger tasks`); repeat for more",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("tasks", help="list the ID->OOD task suite").set_defaults(func=cmd_tasks)
    p = sub.add_parser("oracle", help="run the scripted oracle expert")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--task", help="task name (see `tdagger tasks`)")
    which.add_argument("--all", action="store_true", help="every task, ID and OOD")
    p.add_argument("--condition", choices=["id", "ood", "both"], default="both")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--random-prefix", type=int, default=0, help="random actions before a fresh oracle takes over")
    p.add_argument("--run-dir", help="write oracle.json here")
    p.set_defaults(func=cmd_oracle)
    p = sub.add_parser("demos", help="collect oracle demonstrations into an episode store")
    p.add_argument("--task", required=True, help="task name (see `tdagger tasks`)")
    p.add_argument(
        "--condition",
        choices=["id", "ood"],
        default="id",
        help="id: ID demos for behaviour cloning; ood: full OOD demos (the Offline BC baseline)",
    )
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="seed offset (demo seeds start at 1,000,000)")
    p.add_argument("--out", required=True, help="store directory (created when absent)")
    p.set_defaults(func=cmd_demos)
    p = sub.add_parser("train", help="behaviour cloning (or fine-tuning) from a store -> checkpoint")
    p.add_argument("--store", required=True)
    p.add_argument("--task", required=True, help="recorded in the checkpoint")
    p.add_argument("--out", required=True, help="checkpoint directory")
    p.add_argument("--init", help="checkpoint to fine-tune from (fresh optimiser)")
    p.add_argument("--with-corrections", action="store_true", help="with --init: mix corrections 1:1")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("rollout", help="autonomous success of a checkpoint")
    p.add_argument("--ckpt", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--condition", choices=["id", "ood", "both"], default="both")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="first evaluation seed")
    p.set_defaults(func=cmd_rollout)
    p = sub.add_parser("rollouts", help="detection rollouts of a checkpoint (every query recorded) -> a rollout set")
    p.add_argument("--ckpt", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=30, help="rollouts per condition")
    p.add_argument("--condition", choices=["id", "ood", "both"], default="both")
    p.add_argument("--samples", type=int, default=0, help="extra stochastic chunks per query (STAC: >= 2)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="campaign seed 0..199 (detection seeds start at 2,000,000 + 10,000,000 x seed)",
    )
    p.add_argument("--out", required=True, help="rollout set directory (must not exist)")
    p.set_defaults(func=cmd_rollouts)
    p = sub.add_parser("detect", help="score every failure monitor on a rollout set (AUPRC, AUROC, per-rollout)")
    p.add_argument("--rollouts", required=True, help="a rollout set (tdagger rollouts --out)")
    p.add_argument("--store", required=True, help="the store whose ID demos the monitors are fitted on")
    p.add_argument("--ckpt", required=True, help="the checkpoint the rollouts ran (its features at the demo states)")
    p.add_argument("--out", required=True, help="directory for detection.csv, scores.csv, auprc_vs_window.csv")
    p.add_argument("--monitors", nargs="+", help="default: every registered monitor")
    p.add_argument("--window", type=int, help="queries per rollout score (default: before the earliest ID success)")
    p.add_argument("--seed", type=int, default=0, help="the seed column of the CSVs (the base policy's seed)")
    p.set_defaults(func=cmd_detect)
    p = sub.add_parser("campaign", help="run or resume a multi-round TimelyDAgger campaign (Ray or local)")
    p.add_argument("--config", help="campaign YAML (configs/quickstart.yaml); omitted: all defaults")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. rounds=3")
    p.add_argument("--run-dir", help="where everything is written (default runs/<name>); rerun to resume")
    p.add_argument(
        "--address", help="Ray cluster address (backend ray; default $RAY_ADDRESS, else an embedded local instance)"
    )
    p.add_argument("--dashboard-host", default="127.0.0.1", help=DASHBOARD_HELP)
    p.set_defaults(func=cmd_campaign)
    p = sub.add_parser("bench", help="compare acquisition rules at matched budgets (sweep, timing study, Table I)")
    p.add_argument("--config", help="bench YAML (configs/bench.yaml); omitted: all defaults")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a bench config value")
    p.add_argument("--run-dir", help="where everything is written (default runs/<name>); rerun to resume")
    p.add_argument(
        "--archive",
        help="also keep the results here (e.g. under benchmarks/results/, committed as cells finish); a new run dir "
        "with the same archive skips its cells",
    )
    p.add_argument(
        "--replace-tasr-references",
        action="store_true",
        help="when a task's TASR reference demos differ from the archive's (another machine), set the archived TASR "
        "values aside (superseded/tasr.csv) instead of stopping",
    )
    p.add_argument(
        "--shard",
        type=_shard,
        metavar="K/N",
        help="run only every N-th setting (task x seed) from the K-th, e.g. 0/2 and 1/2 in two processes or on two "
        "machines, each with its own --run-dir and the same --archive (the shards' results meet there)",
    )
    p.add_argument("--address", help="Ray cluster address (campaign.resources.backend ray)")
    p.add_argument("--dashboard-host", default="127.0.0.1", help=DASHBOARD_HELP)
    p.set_defaults(func=cmd_bench)
    p = sub.add_parser("verify", help="check a run directory's invariants (budget, ids, threshold log, files)")
    p.add_argument("run_dir", nargs="+", help="campaign run dir, or a bench run dir (every cell under it)")
    p.add_argument("--all", action="store_true", help="print every check, not only violations and notes")
    p.set_defaults(func=cmd_verify)
    p = sub.add_parser("report", help="rebuild the report of a bench (run dir or archive) or a campaign run dir")
    p.add_argument("dir", help="a bench run dir or --archive directory (results/*.csv), or a campaign run dir")
    p.add_argument(
        "--switch-cost",
        type=float,
        help="a bench's effort per intervention, in expert actions (default: the bench's switch_cost)",
    )
    p.set_defaults(func=cmd_report)
    p = sub.add_parser("teleop", help="join a running campaign's expert pool as a person (a browser page)")
    p.add_argument("--run-dir", required=True, help="the run dir of a campaign with experts.kind human or mixed")
    p.add_argument("--address", help="the campaign's Ray cluster (default: the one in <run-dir>/teleop.json)")
    p.add_argument("--host", default="127.0.0.1", help="bind address of the page (default: this machine only)")
    p.add_argument("--port", type=int, default=0, help="port of the page (default 0: a free one)")
    p.set_defaults(func=cmd_teleop)
    p = sub.add_parser("export", help="export a store as an npz bundle or a LeRobotDataset v3.0 (lerobot route)")
    p.add_argument("store", help="an episode store, or a run dir holding one")
    p.add_argument("--out", required=True, help="directory to write (for lerobot: must not exist)")
    p.add_argument("--format", choices=["npz", "lerobot"], default="npz")
    p.add_argument("--repo-id", default="local/tdagger", help="the LeRobotDataset's repo id (nothing is uploaded)")
    p.add_argument("--fps", type=int, default=20, help="frames per second (pd_ee_delta_pose runs at 20 Hz)")
    p.add_argument("--source", action="append", help="only this source (id_demo, correction, ...); repeat for more")
    p.add_argument("--round", type=int, action="append", help="only this round; repeat for more")
    p.set_defaults(func=cmd_export)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, run, and turn library errors into a message and exit code 2."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        if args.variants:
            from tdagger_dist.sim import load_variants, register_variants

            register_variants(load_variants(args.variants))
        return int(args.func(args))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a path the user gave: missing, a file for a directory, not writable
        if args.verbose:
            raise
        where = f" ({err.filename})" if err.filename and str(err.filename) not in str(err) else ""
        print(f"error: {err.strerror or err}{where}" if err.strerror else f"error: {err}{where}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # a campaign that cannot go on (e.g. no successful calibration rollout)
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
