"""``tdagger verify``: a run directory's invariants, checked from what is on disk (run it after a crash).

A bench run dir is checked run dir by run dir: every preparation and cell under it. A bare episode store is
checked alone: it opens and every data chunk decodes.

Nothing here writes: the store is opened read-only (a torn tail is reported, not repaired). Each check adds a
:class:`Finding`; a violation is a broken invariant, a note is something a user should know (a torn tail the next
write repairs, a check that does not apply). What is checked, in order:

- ``config.yaml`` and ``phases.jsonl`` read (a damaged line is named);
- the store opens: a checksum or index mismatch anywhere but the last entry is a violation naming its location;
  the store's task, when it records one, is the config's task;
- every episode id is recorded once;
- per round with a ``collect`` record: the store's ledger (recomputed from its records) equals the recorded one,
  never retains more than B, and the retained expert actions equal the expert rows the round's stored records hold;
- with FTA on: every stored correction of a round has exactly one applied feedback in the threshold log, the log
  replays (each update is ``gamma_before * exp(-beta * cue)`` and follows the previous value), each round starts at
  its gate's ``gamma_B`` and ends at the recorded ``gamma_final``;
- every phase's files exist: the base checkpoint, each round's gate and fine-tuned checkpoint, and as many ID
  demos in the store as the ``demos`` record says.
"""

from __future__ import annotations

import math
import os
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tdagger_dist.storage import EpisodeStore, StoreCorruptError
from tdagger_dist.storage.run_dir import BenchDir, Phase, RunDir

#: Relative tolerance of a replayed gamma against the logged or recorded one (both are floats written by json).
GAMMA_RTOL = 1e-9

#: Ledger fields compared between the ``collect`` record and the store.
LEDGER_FIELDS = ("budget", "retained", "spent", "wasted")


@dataclass(frozen=True)
class Finding:
    """One result: ``check`` is the invariant's short name, ``ok`` False for a violation."""

    check: str
    ok: bool
    detail: str
    note: bool = False


@dataclass
class Verification:
    """Every finding for one run directory."""

    root: str
    findings: list[Finding] = field(default_factory=list)

    @property
    def violations(self) -> list[Finding]:
        """The findings that are broken invariants."""
        return [f for f in self.findings if not f.ok]

    @property
    def ok(self) -> bool:
        """True when no invariant is broken."""
        return not self.violations

    def add(self, check: str, ok: bool, detail: str) -> None:
        """Record the outcome of one check."""
        self.findings.append(Finding(check, bool(ok), detail))

    def note(self, check: str, detail: str) -> None:
        """Record something a user should know that breaks no invariant."""
        self.findings.append(Finding(check, True, detail, note=True))


def run_dirs(root: str | os.PathLike[str]) -> list[Path]:
    """``root`` itself (a run dir or a store), or for a bench run dir (``bench.yaml``) every run dir under it."""
    bench = BenchDir(root)
    if not bench.is_bench:
        return [Path(root)]
    found = bench.run_dirs()
    if not found:
        raise ValueError(f"bench run dir {str(root)!r} has no prepared or finished run dir yet")
    return found


def verify_run_dir(root: str | os.PathLike[str]) -> Verification:
    """Check ``root``'s invariants (module docstring); raises ``ValueError`` only when it is not a run directory."""
    from tdagger_dist.campaign.config import load_config

    run_dir = RunDir(root)
    if not run_dir.root.is_dir():
        raise ValueError(f"run dir {str(run_dir.root)!r} is not a directory")
    if (run_dir.root / "zarr.json").is_file():  # an episode store on its own
        out = Verification(str(run_dir.root))
        _open_store(out, run_dir.root)
        return out
    if not run_dir.config.is_file() and not run_dir.phases_path.is_file():
        raise ValueError(f"{run_dir.root} is not a campaign run directory (no {RunDir.CONFIG}, no {RunDir.PHASES})")
    out = Verification(str(run_dir.root))
    config = None
    try:
        config = load_config(run_dir.config)
        out.add("config", True, f"{run_dir.config} reads (task {config.task})")
    except (ValueError, OSError) as err:
        out.add("config", False, str(err))
    try:
        phases = run_dir.phases
        out.add("phases", True, f"{len(phases)} phase records")
    except (ValueError, OSError) as err:
        out.add("phases", False, str(err))
        return out
    records: list[dict[str, Any]] = []
    if run_dir.has_store:
        records = _check_store(out, run_dir, config, phases)
    else:
        out.note("store", f"no store at {run_dir.store}")
    if config is not None:
        _check_threshold_log(out, run_dir, config, phases, records)
    _check_phase_files(out, run_dir, phases, records)
    return out


def _open_store(out: Verification, path: Path) -> tuple[EpisodeStore, dict[str, Any]] | None:
    """The store opened read-only with every data chunk decoded, or None with the violation recorded."""
    try:
        store = EpisodeStore.open(path, mode="r")
    except StoreCorruptError as err:
        out.add("store", False, str(err))
        return None
    except (ValueError, OSError) as err:
        out.add("store", False, f"{path}: {err}")
        return None
    try:
        data = store.load_data()  # every chunk of every array decodes
    except StoreCorruptError as err:
        store.close()
        out.add("store", False, str(err))
        return None
    out.add("store", True, f"{store.n_records} records, {store.n_episodes} episodes, {store.n_steps} steps")
    if store.repaired:
        out.note("store", f"torn tail (repaired by the next write, nothing indexed is lost): {store.repaired}")
    return store, data


def _check_store(out: Verification, run_dir: RunDir, config: Any, phases: list[dict[str, Any]]) -> list[dict]:
    opened = _open_store(out, run_dir.store)
    if opened is None:
        return []
    store, data = opened
    with store:
        if config is not None and store.task is not None:
            out.add("store task", store.task == config.task, f"store of {store.task!r}, config task {config.task!r}")
        records = store.records()
        counts = Counter(r["key"] for r in records)
        twice = sorted(k for k, n in counts.items() if n > 1)
        out.add("episode ids", not twice, "every id once" if not twice else f"recorded more than once: {twice[:5]}")
        expert = data["expert"]
        for rec in phases:
            if rec["phase"] != Phase.COLLECT or "ledger" not in rec:
                continue
            r = int(rec["round"])
            summary = store.ledger(r).summary()
            recorded = rec["ledger"]
            diff = {k: (recorded.get(k), summary.get(k)) for k in LEDGER_FIELDS if recorded.get(k) != summary.get(k)}
            detail = f"collect record vs store: {diff}" if diff else "store ledger equals the collect record"
            out.add(f"round {r} ledger", not diff, detail)
            retained, budget = summary["retained"], summary["budget"]
            out.add(f"round {r} budget", retained <= budget, f"retained {retained} of B = {budget}")
            rows = sum(
                int(expert[x["start"] : x["end"]].sum())
                for x in records
                if x.get("round") == r and x.get("budgeted") and x["n_steps"] > 0
            )
            detail = f"{rows} expert rows stored, ledger retains {retained}"
            out.add(f"round {r} expert rows", rows == retained, detail)
    return records


def _check_threshold_log(
    out: Verification, run_dir: RunDir, config: Any, phases: list[dict[str, Any]], records: list[dict[str, Any]]
) -> None:
    from tdagger_dist.actors.threshold_server import read_log
    from tdagger_dist.campaign.driver import rule_gamma_b
    from tdagger_dist.core.fta import FeedbackGuidedThresholdAdaptation
    from tdagger_dist.rollouts.acquisition import get_acquisition

    if not config.fta.enabled or not get_acquisition(config.acquisition.rule).uses_fta:
        out.add("threshold log", True, "FTA is off in this campaign: no feedback to check")
        return
    try:
        log = read_log(run_dir.threshold_log)
    except (ValueError, OSError) as err:
        out.add("threshold log", False, f"{run_dir.threshold_log}: {err}")
        return
    beta = config.fta.beta
    gamma: dict[tuple[str, int], float] = {}
    bad: list[str] = []
    for e in log:
        key = (e["task"], int(e["round"]))
        if e["kind"] == "reset":
            gamma[key] = float(e["gamma_after"])
            continue
        prev = gamma.get(key)
        want = None if prev is None else FeedbackGuidedThresholdAdaptation(prev, beta=beta).update(int(e["cue"]))
        if prev is None or not math.isclose(float(e["gamma_before"]), prev, rel_tol=GAMMA_RTOL):
            bad.append(f"seq {e['seq']}: gamma_before {e['gamma_before']} does not follow {prev}")
        elif not math.isclose(float(e["gamma_after"]), want, rel_tol=GAMMA_RTOL):
            bad.append(f"seq {e['seq']}: gamma_after {e['gamma_after']} != {want} (beta {beta}, cue {e['cue']})")
        gamma[key] = float(e["gamma_after"])
    out.add("threshold replay", not bad, f"{len(log)} entries replay" if not bad else "; ".join(bad[:5]))
    feedback = Counter(e["episode_id"] for e in log if e["kind"] == "feedback")
    resets = {
        int(e["round"]): float(e["gamma_after"]) for e in log if e["kind"] == "reset" and e["task"] == config.task
    }
    by_round: dict[int, list[str]] = defaultdict(list)
    for x in records:
        if x.get("source") == "correction" and x["n_steps"] > 0:
            by_round[int(x["round"])].append(x["key"])
    for rec in phases:
        r = rec.get("round")
        if rec["phase"] == Phase.GATE and r is not None and "gamma_B" in rec and r in resets:
            want = rule_gamma_b(rec, get_acquisition(config.acquisition.rule).needs_profile)
            same = math.isclose(resets[r], want, rel_tol=GAMMA_RTOL)
            out.add(f"round {r} gamma_B", same, f"log reset {resets[r]}, gate record {want}")
        if rec["phase"] == Phase.COLLECT and r is not None:
            keys = by_round.get(int(r), [])
            wrong = [k for k in keys if feedback[k] != 1]
            detail = (
                f"corrections without exactly one feedback: {wrong[:5]}"
                if wrong
                else (f"{len(keys)} stored corrections, one feedback each")
            )
            out.add(f"round {r} feedback", not wrong, detail)
            final, logged = rec.get("gamma_final"), gamma.get((config.task, int(r)))
            if final is not None and logged is not None:
                same = math.isclose(float(final), logged, rel_tol=GAMMA_RTOL)
                out.add(f"round {r} gamma_final", same, f"recorded {final}, log ends at {logged}")


def _check_phase_files(
    out: Verification, run_dir: RunDir, phases: list[dict[str, Any]], records: list[dict[str, Any]]
) -> None:
    for rec in phases:
        phase, r = rec["phase"], rec.get("round")
        if phase == Phase.BASE:
            path = run_dir.checkpoint(0)
        elif phase == Phase.GATE and r is not None:
            path = run_dir.gate(int(r))
        elif phase == Phase.FINETUNE and r is not None:
            path = run_dir.checkpoint(int(rec.get("policy_version", int(r) + 1)))
        elif phase == Phase.DEMOS and run_dir.has_store and "episodes" in rec:
            n = sum(1 for x in records if x.get("source") == "id_demo" and x["n_steps"] > 0)
            out.add("demos", n == int(rec["episodes"]), f"{n} ID demos stored, the demos record says {rec['episodes']}")
            continue
        else:
            continue
        label = f"{phase}" + (f" round {r}" if r is not None else "")
        out.add(f"{label} files", path.exists(), f"{path} {'exists' if path.exists() else 'is missing'}")
