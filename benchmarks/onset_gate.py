"""When does the gate fire after a stage-triggered shift? The global gamma_B against the time-indexed threshold of
``timely_t`` (``core.time_threshold``), as calibrated and at a matched out-of-sample ID false-alarm rate.

Per setting (a bench preparation: pi_0 and round 0's gate with its profile, ``prep/<task>-s<seed>``) it runs, on seeds
of their own (``core.seeds`` blocks 4,000,000 for ID, as ``gamma_spread.py``, and 4,100,000 for OOD), ``--id``
autonomous ID rollouts and ``--ood`` autonomous OOD rollouts of pi_0, each stopping at success as a gated episode's
calibration does, and scores every query with the gate. For each threshold kind:

- ``global``: alarm at the first query whose Bridge-PCA score exceeds gamma_B;
- ``time_indexed``: alarm at the first query k whose score exceeds gamma_B_t * profile[k].

Two operating points per kind: ``calibrated`` (the preparation's own gamma, fitted on its 30 calibration rollouts)
and ``matched`` (the gamma whose false-alarm rate on these held-out successful ID rollouts is ``--alpha``: the upper
quantile of their episode maxima, so both kinds run at the same ID false-alarm rate). Per kind and point: the
out-of-sample ID false-alarm rate, and over the OOD rollouts whose shift happened (onset step known) the share whose
first alarm comes at or after the onset (caught), before it (early: a takeover before the shift), or never (missed),
and the mean delay in env steps from onset to a caught alarm.

A variant with the same ID as another (StackCube-Green-Late and StackCube-Green share D_ID, pi_0 and, in the grids'
fingerprints, the same gate) can borrow that one's preparation: ``--setting StackCube-Green-Late=StackCube-Green``.

    .venv/bin/python benchmarks/onset_gate.py --bench-dir runs/bench_v3 \\
        --setting StackCube-Green-Late=StackCube-Green --setting PickCube-Goal-Late \\
        --seeds 0 1 2 3 4 --out benchmarks/results/onset_gate

Writes ``rows.csv`` (one row per task, seed, kind and point), ``delays.csv`` (one row per OOD rollout and kind) and
``summary.md`` (means over seeds, and paired tests over seeds of caught share, time-indexed vs global, at the
matched point). Rollout scores are cached under ``--cache`` (default ``--out/cache``; rerunning resumes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tdagger_dist.core.bridge_pca import upper_quantile
from tdagger_dist.core.csv_file import write_rows
from tdagger_dist.core.seeds import seed_block
from tdagger_dist.core.time_threshold import TimeIndexedThreshold
from tdagger_dist.policy import load_runner
from tdagger_dist.rollouts.autonomous import image_size_of, run_rollout
from tdagger_dist.sim import get_task
from tdagger_dist.sim.factory import camera_kwargs, make_env
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import BenchDir

ID_BASE, OOD_BASE = 4_000_000, 4_100_000
ROWS = ("task", "prep", "seed", "kind", "point", "gamma", "id_rollouts", "id_false_alarms", "ood_rollouts",
        "onset_rollouts", "caught", "early", "missed", "mean_delay", "alpha")  # fmt: skip
DELAYS = ("task", "seed", "rollout", "kind", "point", "onset", "first_alarm", "outcome", "delay")


def scored_rollouts(bench: BenchDir, prep_task: str, task: str, condition: str, seed: int, count: int,
                    cache: Path) -> dict[str, np.ndarray]:  # fmt: skip
    """``count`` rollouts of the preparation's pi_0 on ``task``'s ``condition``: per-query scores, steps, outcome.

    Cached as ``cache/<task>-s<seed>-<condition>.npz`` (scores and query steps concatenated, ``lengths`` splits
    them); a cache of at least ``count`` rollouts answers with its first ``count``, a shorter one is extended.
    """
    path = cache / f"{task}-s{seed}-{condition}.npz"
    have: dict[str, np.ndarray] = {}
    if path.is_file():
        with np.load(path) as z:
            have = dict(z)
        if have["lengths"].size >= count:  # the first ``count`` of a longer run are the same rollouts
            rows = int(have["lengths"][:count].sum())
            return {"scores": have["scores"][:rows], "steps": have["steps"][:rows],
                    **{k: have[k][:count] for k in ("lengths", "success", "onset")}}  # fmt: skip
    done = int(have["lengths"].size) if have else 0  # a shorter cache is extended with the next seeds
    prep = bench.prep(bench.setting(prep_task, seed))
    with EpisodeStore.open(prep.store) as store:
        dims = store.dims
    runner, _ = load_runner(prep.checkpoint(0), get_task(task).instruction, obs_dim=dims["obs_dim"],
                            act_dim=dims["act_dim"])  # fmt: skip
    gate = prep.load_gate(0).bridge_pca()
    env = make_env(task, condition, fresh_scene_each_reset=True, **camera_kwargs(image_size_of(runner)))
    base = ID_BASE if condition == "id" else OOD_BASE
    scores, steps, lengths, success, onset = [], [], [], [], []
    try:
        for i in range(done, count):
            r = run_rollout(env, runner, seed_block(base, seed) + i, execute=runner.config.execute)
            s = gate.score_batch(r.bridge)
            scores.append(s)
            steps.append(r.query_steps)
            lengths.append(s.size)
            success.append(r.success)
            onset.append(int(getattr(env.raw, "shift_step", -1)))
    finally:
        env.close()
    new = {"scores": np.concatenate(scores), "steps": np.concatenate(steps), "lengths": np.array(lengths),
           "success": np.array(success), "onset": np.array(onset)}  # fmt: skip
    out = {k: np.concatenate([have[k], v]) for k, v in new.items()} if have else new
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, **out)
    return out


def split(data: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per rollout: (scores, query steps)."""
    cuts = np.cumsum(data["lengths"])[:-1]
    return list(zip(np.split(data["scores"], cuts), np.split(data["steps"], cuts), strict=True))


def first_alarm(scores: np.ndarray, steps: np.ndarray, gamma: float) -> int | None:
    """The env step of the first query whose score exceeds ``gamma`` (strict, as the gate), None if none."""
    above = np.flatnonzero(scores > gamma)
    return int(steps[above[0]]) if above.size else None


def setting_rows(task: str, prep_task: str, seed: int, ids: dict, oods: dict, saved, alpha: float):
    """Rows of one setting (both kinds, both points) and the per-rollout outcomes."""
    profile = None if saved.profile is None else TimeIndexedThreshold.of(saved.profile)
    kinds = {"global": (lambda s: s, saved.gamma_b)}
    if profile is not None:
        kinds["time_indexed"] = (profile.normalise, saved.profile_gamma_b)
    id_roll = [r for r, ok in zip(split(ids), ids["success"], strict=True) if ok]  # false alarms: successful ID
    ood_roll = split(oods)
    rows, delays = [], []
    for kind, (transform, gamma_cal) in kinds.items():
        id_scores = [transform(s) for s, _ in id_roll]
        maxima = np.array([s.max() for s in id_scores])
        for point, gamma in (("calibrated", float(gamma_cal)), ("matched", upper_quantile(maxima, alpha))):
            outcomes = []
            for i, ((s, q), onset) in enumerate(zip(ood_roll, oods["onset"], strict=True)):
                if onset < 0:
                    continue  # the shift never happened (pi_0 finished first)
                alarm = first_alarm(transform(s), q, gamma)
                outcome = "missed" if alarm is None else ("early" if alarm < onset else "caught")
                delay = alarm - onset if outcome == "caught" else None
                outcomes.append((outcome, delay))
                delays.append({"task": task, "seed": seed, "rollout": i, "kind": kind, "point": point,
                               "onset": int(onset), "first_alarm": "" if alarm is None else alarm,
                               "outcome": outcome, "delay": "" if delay is None else delay})  # fmt: skip
            n = len(outcomes)
            caught = [d for o, d in outcomes if o == "caught"]
            rows.append({
                "task": task, "prep": prep_task, "seed": seed, "kind": kind, "point": point,
                "gamma": round(gamma, 6), "id_rollouts": maxima.size,
                "id_false_alarms": round(float(np.mean(maxima > gamma)), 4), "ood_rollouts": len(ood_roll),
                "onset_rollouts": n,
                "caught": round(len(caught) / n, 4) if n else "",
                "early": round(sum(o == "early" for o, _ in outcomes) / n, 4) if n else "",
                "missed": round(sum(o == "missed" for o, _ in outcomes) / n, 4) if n else "",
                "mean_delay": round(float(np.mean(caught)), 2) if caught else "",
                "alpha": alpha,
            })  # fmt: skip
    return rows, delays


def summary(rows: list[dict]) -> list[str]:
    from scipy.stats import ttest_rel, wilcoxon

    lines = ["# When the gate fires after a stage-triggered shift: global gamma_B vs the time-indexed threshold", "",
             "Means over seeds (per seed in rows.csv). ID false alarms: share of held-out successful ID rollouts",
             "with an alarm. Caught / early / missed: shares of the OOD rollouts whose shift happened, by where the",
             "first alarm fell. Delay: env steps from onset to a caught alarm.", "",
             "| task | kind | point | seeds | ID false alarms | caught | early | missed | delay (steps) |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip

    def mean(sel, key):
        v = [float(r[key]) for r in sel if r[key] != ""]
        return f"{np.mean(v):.3f}" if v else "–"

    keys = list(dict.fromkeys((r["task"], r["kind"], r["point"]) for r in rows))
    for task, kind, point in keys:
        sel = [r for r in rows if (r["task"], r["kind"], r["point"]) == (task, kind, point)]
        lines.append(f"| {task} | {kind} | {point} | {len(sel)} | {mean(sel, 'id_false_alarms')} | "
                     f"{mean(sel, 'caught')} | {mean(sel, 'early')} | {mean(sel, 'missed')} | "
                     f"{mean(sel, 'mean_delay')} |")  # fmt: skip
    lines += ["", "Paired over seeds, matched point: caught share, time-indexed minus global. Paired t-test",
              "(scipy.stats.ttest_rel; a seed's share is a mean over 50 rollouts, close to normal) with the",
              "Wilcoxon signed-rank p beside it (no normality assumed, but it cannot reach p < 0.05 below 6 seeds).",
              ""]  # fmt: skip
    for task in dict.fromkeys(r["task"] for r in rows):
        by = {(r["seed"], r["kind"]): r for r in rows if r["task"] == task and r["point"] == "matched"}
        seeds = sorted({s for s, k in by if (s, "global") in by and (s, "time_indexed") in by
                        and by[(s, "global")]["caught"] != "" and by[(s, "time_indexed")]["caught"] != ""})  # fmt: skip
        if not seeds:
            continue
        t = np.array([float(by[(s, "time_indexed")]["caught"]) for s in seeds])
        g = np.array([float(by[(s, "global")]["caught"]) for s in seeds])
        d = t - g
        p_t = ttest_rel(t, g).pvalue if d.size >= 2 and np.std(d) > 0 else float("nan")
        p_w = wilcoxon(d).pvalue if np.any(d != 0) and d.size >= 2 else float("nan")
        per_seed = ", ".join(f"{x:+.2f}" for x in d)
        lines.append(f"- {task}: {len(seeds)} seeds, mean difference {d.mean():+.3f} (per seed {per_seed}), "
                     f"paired t p = {p_t:.3g}, Wilcoxon p = {p_w:.3g}")  # fmt: skip
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bench-dir", required=True)
    p.add_argument(
        "--setting",
        action="append",
        required=True,
        metavar="TASK[=PREP_TASK]",
        help="a stage-triggered task, and the task whose preparation it uses (default: its own)",
    )
    p.add_argument("--seeds", nargs="+", type=int, required=True)
    p.add_argument("--id", type=int, default=100, help="ID rollouts per setting (held out from the calibration)")
    p.add_argument("--ood", type=int, default=50, help="OOD rollouts per setting")
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--out", required=True)
    p.add_argument("--cache", help="where rollout scores are cached (default: OUT/cache; share it between the scripts)")
    args = p.parse_args()
    bench, out = BenchDir(args.bench_dir), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else out / "cache"
    rows, delays = [], []
    for spec in args.setting:
        task, _, prep_task = spec.partition("=")
        prep_task = prep_task or task
        if get_task(task).family != get_task(prep_task).family:
            raise SystemExit(f"--setting {spec}: {task} and {prep_task} are of different families")
        for seed in args.seeds:
            start = time.monotonic()
            ids = scored_rollouts(bench, prep_task, prep_task, "id", seed, args.id, cache)
            oods = scored_rollouts(bench, prep_task, task, "ood", seed, args.ood, cache)
            saved = bench.prep(bench.setting(prep_task, seed)).load_gate(0)
            r, d = setting_rows(task, prep_task, seed, ids, oods, saved, args.alpha)
            rows += r
            delays += d
            print(f"{task} s{seed}: {int(ids['success'].sum())}/{ids['success'].size} ID successes, "
                  f"{int((oods['onset'] >= 0).sum())}/{oods['onset'].size} OOD with onset, "
                  f"{time.monotonic() - start:.0f} s", flush=True)  # fmt: skip
            write_rows(out / "rows.csv", ROWS, rows)
            write_rows(out / "delays.csv", DELAYS, delays)
            (out / "summary.md").write_text("\n".join(summary(rows)) + "\n")


if __name__ == "__main__":
    main()
