"""Soak: a campaign on Ray that runs for a given time under injected faults of every kind, then counts them.

Each block adds one round to the same campaign (``rounds`` may grow on a resume), with faults drawn from the block's
seed: collectors SIGKILL themselves at random (``collector_kill_p``), the simulator raises (``sim_error_p``), the
threshold server dies after some log appends, the store writer after some parts of some commits, and the learner in
the middle of each fine-tune. After every block ``tdagger verify`` must pass. Writes only under ``--run-dir``.

    python benchmarks/soak.py --run-dir runs/soak --minutes 30

Prints, per fault kind, how many were injected and survived (Ray restarts per actor class, lost episodes,
simulator errors), the budget error (sum over the filled rounds of |retained - B|, must be 0; a round that ends
short at ``max_episodes`` is listed apart), the committed episodes lost (the store's ledger against what each round
recorded, must be 0) and the expert actions and episodes wasted.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import ray

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.driver import Campaign
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

ROOT = Path(__file__).resolve().parents[1]


def block_faults(block: int, n_records: int, n_log: int, budget: int, rng: np.random.Generator) -> list[str]:
    """Overrides for one block: kill points a little ahead of the store's and the log's current ends."""
    commits = max(3, budget // 40)  # a round's commits (and log entries) number about budget / 15: stay inside it
    server = sorted(set(int(n_log + k) for k in rng.integers(1, commits, size=3)))
    parts = ("data", "records", "index")
    writer = {part: [int(n_records + k)] for part, k in zip(parts, rng.integers(1, commits, 3), strict=True)}
    return [
        "faults.collector_kill_p=0.08",
        "faults.sim_error_p=0.002",
        f"faults.seed={block}",
        f"faults.server_kill_after_seq={json.dumps(server)}",
        f"faults.writer_kill_at={json.dumps(writer)}",
        "faults.learner_kill_at_step=20",
    ]


def main() -> None:
    """Run blocks until ``--minutes`` have passed, then print the fault and waste counts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", required=True)
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--budget", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    run = Path(args.run_dir)
    base = ["demos.episodes=20", "evaluation.episodes=2", f"collection.budget={args.budget}",
            "resources.collector_max_restarts=10000", "wandb.mode=disabled"]  # fmt: skip
    rng = np.random.default_rng(args.seed)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    start, block = time.monotonic(), 0
    try:
        while time.monotonic() - start < 60 * args.minutes:
            rd = RunDir(run)
            n_records = 20  # the demos come first
            if rd.has_store:
                with EpisodeStore.open(rd.store) as store:
                    n_records = store.n_records
            n_log = len(rd.read_threshold_log()) if rd.threshold_log.exists() else 0
            faults = block_faults(block, n_records, n_log, args.budget, rng)
            config = load_config(ROOT / "configs" / "tiny.yaml", [*base, f"rounds={block + 1}", *faults])
            Campaign(config, run).run()
            result = verify_run_dir(run)
            if not result.ok:
                raise SystemExit(f"verify failed after block {block}: {result.violations}")
            block += 1
            print(f"block {block}: {time.monotonic() - start:.0f} s, verify ok", flush=True)  # noqa: T201
        restarts: dict[str, int] = {}
        for actor in ray._private.state.actors().values():
            restarts[actor["ActorClassName"]] = restarts.get(actor["ActorClassName"], 0) + actor["NumRestarts"]
    finally:
        ray.shutdown()
    rd = RunDir(run)
    collects = [e for e in rd.phases if e["phase"] == "collect"]
    filled = [c for c in collects if c["filled"]]
    budget_error = sum(abs(c["ledger"]["retained"] - c["ledger"]["budget"]) for c in filled)
    short = [
        f"round {c['round']}: {c['ledger']['retained']}/{c['ledger']['budget']}" for c in collects if not c["filled"]
    ]
    with EpisodeStore.open(rd.store) as store:
        ledger_gap = sum(abs(store.ledger(c["round"]).retained - c["ledger"]["retained"]) for c in collects)
    print(f"{block} blocks ({len(collects)} rounds) in {(time.monotonic() - start) / 60:.1f} min")  # noqa: T201
    print(f"Ray restarts per actor class: {restarts}")  # noqa: T201
    print(f"episodes lost with a killed collector: {sum(c['lost'] for c in collects)}")  # noqa: T201
    print(f"simulator errors: {sum(c.get('sim_errors', 0) for c in collects)}, "  # noqa: T201
          f"seeds skipped: {sum(len(c.get('skipped_seeds', [])) for c in collects)}")  # fmt: skip
    print(f"budget error over the filled rounds: {budget_error}; committed expert actions missing from the store: "  # noqa: T201
          f"{ledger_gap}; rounds that ended short at max_episodes (the ledger says so): {short or 'none'}")  # fmt: skip
    print(f"expert actions wasted: {sum(c['ledger']['wasted'] for c in collects)}, "  # noqa: T201
          f"episodes: {sum(c['episodes'] for c in collects)}")  # fmt: skip


if __name__ == "__main__":
    main()
