"""Soak: a campaign on a local Ray cluster that runs for a given time under injected faults of every kind.

Each block adds one round to the same campaign (``rounds`` may grow on a resume) and runs it as ``tdagger campaign
--address`` against a cluster started with ``deploy/local_cluster.sh`` (token authentication on), with faults drawn
from the block's seed: collectors SIGKILL themselves at random (``collector_kill_p``), the simulator raises
(``sim_error_p``), the threshold server dies after some log appends, the store writer after some parts of some
commits, the learner in the middle of each fine-tune, and the driver itself at seeded kill points
(``driver_kill_p``): a driver killed is resumed by running the same command again, as a user would. After every
block ``tdagger verify`` must pass. Writes only under ``--run-dir`` (the cluster's files under a short /tmp path,
removed at the end).

    python benchmarks/soak.py --run-dir runs/soak --minutes 30

Prints, per fault kind, how many were injected and survived (Ray restarts per actor class, driver kills, lost
episodes, simulator errors), the budget error (sum over the filled rounds of |retained - B|, must be 0; a round that
ends short at ``max_episodes`` is listed apart), the committed episodes lost (the store's ledger against what each
round recorded, must be 0) and the expert actions and episodes wasted.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import ray

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

ROOT = Path(__file__).resolve().parents[1]
CLUSTER = ROOT / "deploy" / "local_cluster.sh"
TDAGGER = Path(sys.executable).with_name("tdagger")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def cluster_env(temp_dir: Path) -> dict[str, str]:
    """This soak's own cluster: its temp dir, token file and ports; two CPUs; W&B off."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "DASHBOARD_"))}
    env.update(
        VENV=str(Path(sys.executable).parents[1]),
        RAY_TMPDIR=str(temp_dir),
        RAY_AUTH_TOKEN_PATH=str(temp_dir.parent / "auth_token"),
        RAY_PORT=str(_free_port()),
        DASHBOARD_PORT=str(_free_port()),
        RAY_CLIENT_PORT=str(_free_port()),
        NUM_CPUS="2",
        WANDB_MODE="disabled",
        MS_SKIP_ASSET_DOWNLOAD_PROMPT="1",
        HF_HUB_OFFLINE="1",
    )
    return env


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
        "faults.driver_kill_p=0.015",
    ]


def main() -> None:
    """Run blocks until ``--minutes`` have passed, then print the fault and waste counts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", required=True)
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--budget", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    run = Path(args.run_dir).resolve()
    run.mkdir(parents=True, exist_ok=True)
    base = ["demos.episodes=20", "evaluation.episodes=2", f"collection.budget={args.budget}",
            "resources.collector_max_restarts=10000", "wandb.mode=disabled"]  # fmt: skip
    rng = np.random.default_rng(args.seed)
    root = Path(tempfile.mkdtemp(prefix="tds-", dir="/tmp"))  # short: Ray's unix sockets live under it
    env = cluster_env(root / "ray")
    up = subprocess.run([str(CLUSTER), "up"], env=env, capture_output=True, text=True, timeout=300)
    if up.returncode != 0:
        raise SystemExit(f"the cluster did not start:\n{up.stdout}{up.stderr}")
    address = (root / "ray" / "ray_current_cluster").read_text().strip()
    log = open(run / "soak_blocks.log", "a")  # noqa: SIM115 - every block's output, for a post-mortem
    start, block, driver_kills, runs = time.monotonic(), 0, 0, 0
    try:
        while time.monotonic() - start < 60 * args.minutes:
            rd = RunDir(run)
            n_records = 20  # the demos come first
            if rd.has_store:
                with EpisodeStore.open(rd.store) as store:
                    n_records = store.n_records
            n_log = len(rd.read_threshold_log()) if rd.threshold_log.exists() else 0
            sets = [*base, f"rounds={block + 1}", *block_faults(block, n_records, n_log, args.budget, rng)]
            load_config(ROOT / "configs" / "tiny.yaml", sets)  # a bad override fails here, not in a subprocess
            cmd = [str(TDAGGER), "campaign", "--config", str(ROOT / "configs" / "tiny.yaml"), "--run-dir", str(run),
                   "--address", address]  # fmt: skip
            for o in sets:
                cmd += ["--set", o]
            while True:  # a killed driver: run the same command again (a resume)
                log.write(f"--- block {block}, run {runs}\n")
                log.flush()
                rc = subprocess.run(cmd, env=env, cwd=ROOT, stdout=log, stderr=log).returncode
                runs += 1
                if rc == 0:
                    break
                if rc != -signal.SIGKILL:
                    raise SystemExit(f"block {block} exited {rc}: see {run / 'soak_blocks.log'}")
                driver_kills += 1
            result = verify_run_dir(run)
            if not result.ok:
                raise SystemExit(f"verify failed after block {block}: {result.violations}")
            block += 1
            print(
                f"block {block}: {time.monotonic() - start:.0f} s, {driver_kills} driver kills, verify ok", flush=True
            )  # noqa: T201
        os.environ.update(RAY_AUTH_TOKEN_PATH=env["RAY_AUTH_TOKEN_PATH"], RAY_AUTH_MODE="token")
        ray.init(address=address, log_to_driver=False, configure_logging=False)
        restarts: dict[str, int] = {}
        for actor in ray._private.state.actors().values():
            restarts[actor["ActorClassName"]] = restarts.get(actor["ActorClassName"], 0) + actor["NumRestarts"]
        ray.shutdown()
    finally:
        log.close()
        subprocess.run([str(CLUSTER), "down"], env=env, capture_output=True, timeout=120)
        shutil.rmtree(root, ignore_errors=True)
    rd = RunDir(run)
    collects = [e for e in rd.phases if e["phase"] == "collect"]
    filled = [c for c in collects if c["filled"]]
    budget_error = sum(abs(c["ledger"]["retained"] - c["ledger"]["budget"]) for c in filled)
    short = [
        f"round {c['round']}: {c['ledger']['retained']}/{c['ledger']['budget']}" for c in collects if not c["filled"]
    ]
    with EpisodeStore.open(rd.store) as store:
        ledger_gap = sum(abs(store.ledger(c["round"]).retained - c["ledger"]["retained"]) for c in collects)
    markers = sorted(p.name for p in run.glob("fault_driver_*.done"))
    print(f"{block} blocks ({len(collects)} rounds, {runs} driver runs) in {(time.monotonic() - start) / 60:.1f} min")  # noqa: T201
    print(f"Ray restarts per actor class: {restarts}")  # noqa: T201
    print(f"driver kills: {driver_kills} (markers {len(markers)}), each resumed by rerunning the command")  # noqa: T201
    print(f"episodes lost with a killed collector: {sum(c['lost'] for c in collects)}")  # noqa: T201
    print(f"simulator errors: {sum(c.get('sim_errors', 0) for c in collects)}, "  # noqa: T201
          f"seeds skipped: {sum(len(c.get('skipped_seeds', [])) for c in collects)}")  # fmt: skip
    print(f"budget error over the filled rounds: {budget_error}; committed expert actions missing from the store: "  # noqa: T201
          f"{ledger_gap}; rounds that ended short at max_episodes (the ledger says so): {short or 'none'}")  # fmt: skip
    print(f"expert actions wasted: {sum(c['ledger']['wasted'] for c in collects)}, "  # noqa: T201
          f"episodes: {sum(c['episodes'] for c in collects)}")  # fmt: skip


if __name__ == "__main__":
    main()
