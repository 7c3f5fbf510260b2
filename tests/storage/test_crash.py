"""SIGKILL a writer at random points of its append loop; no acknowledged episode may be lost or altered.

Runs ``TDAGGER_CRASH_KILLS`` kills (default 30; e.g. ``TDAGGER_CRASH_KILLS=200`` for the long run).
"""

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, checksum

from tdagger_dist.core.budget import BudgetLedger
from tdagger_dist.storage import EpisodeStore

WRITER = Path(__file__).with_name("crash_writer.py")
ROOT = Path(__file__).parents[2]
KILLS = int(os.environ.get("TDAGGER_CRASH_KILLS", "30"))


def _files(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def _acks(path: Path) -> list[list[str]]:
    """Acknowledged lines; a line cut by the kill (no newline) is ignored: its commit may or may not be in."""
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")[:-1]  # the last element is '' or a torn line
    return [line.split(" ") for line in lines]


def _run_writer(store_path: Path, ack: Path, incarnation: int, rng: np.random.Generator) -> bool:
    """One writer, SIGKILLed at a random moment; True when it ran (killed after its first new acknowledgement).

    A running writer is killed 0-0.25 s after an acknowledgement of its own, so each one makes progress however
    loaded the machine is (a fixed delay from "ready" let a slow one write nothing); 1 in 10 dies in its start-up.
    """
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(WRITER.parent)])}
    proc = subprocess.Popen(
        [sys.executable, str(WRITER), str(store_path), str(ack), str(incarnation)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    acked = len(_acks(ack))
    try:
        if ran := rng.random() >= 0.1:
            ready, _, _ = select.select([proc.stdout], [], [], 30.0)
            assert ready and proc.stdout.readline().strip() == b"ready", proc.stderr.read().decode()
            deadline = time.monotonic() + 30.0
            while len(_acks(ack)) <= acked:
                assert time.monotonic() < deadline, "the writer acknowledged nothing in 30 s"
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, 0.25))
        else:  # sometimes kill during startup / open / repair
            time.sleep(rng.uniform(0.0, 0.6))
        assert proc.poll() is None, f"writer exited early: {proc.stderr.read().decode()}"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
    return ran


def _verify(store_path: Path, ack: Path) -> tuple[int, int, bool]:
    """Check the store against the acknowledgements; return (records, unacknowledged records, torn)."""
    before = _files(store_path)
    store = EpisodeStore.open(store_path, mode="r")
    assert _files(store_path) == before, "a read-only open modified the store"
    records = {rec["key"]: rec for rec in store.records()}
    digests = {}
    for i, ep in enumerate(store.episodes()):
        digests[ep.episode_id.key] = checksum(ep)
        assert store.metadata()[i]["key"] == ep.episode_id.key
    acked = set()
    for key, status, n_steps, digest in _acks(ack):
        assert key in records, f"acknowledged episode {key} was lost"
        acked.add(key)
        if status == "duplicate":
            continue
        rec = records[key]
        assert rec["status"] == status and rec["n_steps"] == int(n_steps)
        if digest != "-":
            assert digests[key] == digest, f"acknowledged episode {key} was altered"
    _check_ledgers(store, records)
    n, torn = store.n_records, bool(store.repaired)
    store.close()
    return n, len(set(records) - acked), torn


def _check_ledgers(store: EpisodeStore, records: dict) -> None:
    """Each round's ledger equals the sums over its records, and replaying the decisions reproduces them."""
    expert_kept: dict[int, int] = {}
    for ep in store.episodes(source="correction"):
        expert_kept[ep.episode_id.round] = expert_kept.get(ep.episode_id.round, 0) + ep.n_expert_actions
    for rnd, ledger in store.ledgers().items():
        recs = [r for r in records.values() if r["budgeted"] and r["round"] == rnd]
        spent = sum(r["n_expert_actions"] for r in recs)
        assert ledger.retained == expert_kept.get(rnd, 0) <= ledger.budget
        assert ledger.spent == spent and ledger.wasted == spent - ledger.retained
        replay = BudgetLedger(ledger.budget, ledger.policy)
        for r in recs:
            d = replay.decide(r["key"], r["n_expert_actions"], r["success"])
            assert d.to_dict() == r["decision"]
        assert replay == ledger


def test_sigkill_never_loses_an_acknowledged_episode(tmp_path):
    store_path, ack = tmp_path / "store", tmp_path / "acks.txt"
    EpisodeStore.create(store_path, obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM).close()
    rng = np.random.default_rng(2024)
    t0 = time.perf_counter()
    n_records, unacked, n_torn, ran = 0, 0, 0, 0
    for kill in range(KILLS):
        ran += _run_writer(store_path, ack, kill, rng)
        n_records, now_unacked, torn = _verify(store_path, ack)
        # at most the one in-flight batch (<= 3 episodes) per kill is in the store without an acknowledgement
        assert 0 <= now_unacked - unacked <= 3
        unacked, n_torn = now_unacked, n_torn + torn
    final = EpisodeStore.open(store_path, mode="a")  # repairs what the last kill tore
    final.close()
    assert EpisodeStore.open(store_path).repaired == {}
    assert n_records >= ran > 0  # every writer that got running stored an acknowledged episode
    print(
        f"\ncrash test: {KILLS} SIGKILLs, {n_records} records, {len(_acks(ack))} acks, "
        f"{n_torn} kills left a torn tail, {unacked} committed but unacknowledged, "
        f"{time.perf_counter() - t0:.1f} s"
    )
