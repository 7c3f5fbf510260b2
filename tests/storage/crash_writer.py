"""Crash-test writer: appends episodes to a store in a loop until it is killed.

Usage: python crash_writer.py STORE ACK_FILE INCARNATION

Opens the store in mode "a" (repairing any torn tail left by the previous kill), prints "ready", then commits
episodes forever. After each commit returns it appends one line per episode to ACK_FILE:
``key status n_steps_stored sha256`` (sha256 of the episode as stored). Every acknowledged line must
survive a kill. Rounds 0 and 2 use the ``truncate`` policy, round 1 ``drop``; about 1 in 8 commits re-sends an
id already committed, 1 in 6 is a batch of 3 through ``commit_many``.
"""

from __future__ import annotations

import sys

import numpy as np
from storage_helpers import checksum, make_episode, stored_form

from tdagger_dist.storage import EpisodeStore

BUDGETS = {0: (400, "truncate"), 1: (400, "drop"), 2: (250, "truncate")}


def episode_for(incarnation: int, seq: int):
    rng = np.random.default_rng([incarnation, seq, 7])
    source = "id_demo" if rng.random() < 0.2 else "correction"
    length = int(rng.integers(2, 90))
    takeover = int(rng.integers(0, length))
    return make_episode(
        seq,
        length=length,
        takeover_step=takeover,
        source=source,
        success=bool(rng.random() < 0.8),
        round=seq % 3,
        actor_id=incarnation % 4,
        incarnation=incarnation,
    )


def main() -> None:
    path, ack_path, incarnation = sys.argv[1], sys.argv[2], int(sys.argv[3])
    store = EpisodeStore.open(path, mode="a")
    for rnd, (budget, policy) in BUDGETS.items():
        store.set_round_budget(rnd, budget, policy)
    print("ready", flush=True)
    rng = np.random.default_rng(incarnation)
    with open(ack_path, "a") as ack:
        seq, sent = 0, []
        while True:
            if sent and rng.random() < 1 / 8:
                batch = [sent[int(rng.integers(len(sent)))]]
            else:
                n = 3 if rng.random() < 1 / 6 else 1
                batch = [episode_for(incarnation, seq + k) for k in range(n)]
                seq += n
            results = store.commit_many(batch) if len(batch) > 1 else [store.commit(batch[0])]
            lines = []
            for ep, res in zip(batch, results, strict=True):
                digest = checksum(stored_form(ep, res.n_steps_stored)) if res.stored else "-"
                lines.append(f"{res.episode_key} {res.status.value} {res.n_steps_stored} {digest}\n")
                sent.append(ep)
            ack.write("".join(lines))
            ack.flush()


if __name__ == "__main__":
    main()
