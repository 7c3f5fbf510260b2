import dataclasses
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, make_episode, stored_form

from tdagger_dist.core.budget import DecisionStatus, WasteReason
from tdagger_dist.core.episode import DATA_KEYS
from tdagger_dist.storage import (
    EpisodeIdCollisionError,
    EpisodeStore,
    StoreCorruptError,
    StoreLockedError,
    StoreReadOnlyError,
    StoreTaskError,
)
from tdagger_dist.storage.store import _record_crc, episode_data_hash

S = DecisionStatus


def _create(tmp_path, name="store", **kw):
    return EpisodeStore.create(tmp_path / name, obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM, **kw)


def _snapshot(root: Path) -> dict[str, tuple[int, int, bytes]]:
    """Every file under root with size, mtime and content (stores here are tiny)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns, p.read_bytes())
    return out


def _state(store):
    return (
        store.n_records,
        store.n_episodes,
        store.n_steps,
        {r: led.summary() for r, led in store.ledgers().items()},
    )


def test_layout_round_trip(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 20)
    demo = make_episode(0, source="id_demo", length=7)
    corr = make_episode(1, length=12, takeover_step=4)  # 8 expert actions
    crossing = make_episode(2, length=20, takeover_step=5)  # 15 expert actions: 12 fit
    failed = make_episode(3, success=False)
    rollout = make_episode(4, source="rollout", length=3)
    results = [store.add_episode(demo), store.commit(corr), store.commit(crossing), store.commit(failed)]
    results.append(store.add_episode(rollout))
    assert [r.status for r in results] == [
        S.COMMITTED,
        S.COMMITTED,
        S.TRUNCATED,
        S.REJECTED_FAILED,
        S.COMMITTED,
    ]
    assert results[2].n_steps_stored == 5 + 12 and results[2].retained == 12 and results[2].wasted == 3
    assert [r.episode_index for r in results] == [0, 1, 2, None, 3]
    store.close()

    root = tmp_path / "store"
    for key in DATA_KEYS:
        assert (root / "data" / key / "zarr.json").is_file()
    assert (root / "meta" / "episode_ends" / "zarr.json").is_file()
    assert (root / "meta" / "records.jsonl").is_file()
    group = zarr.open_group(root, mode="r")
    assert group.attrs["schema_version"] == 1 and group.attrs["obs_dim"] == OBS_DIM
    assert group.attrs["round_budgets"] == {"0": {"budget": 20, "policy": "truncate"}}
    np.testing.assert_array_equal(group["meta/episode_ends"][:], [7, 19, 36, 36, 39])
    assert group["data/obs"].shape == (39, OBS_DIM) and group["data/expert"].dtype == np.bool_

    ro = EpisodeStore.open(root)
    assert (ro.n_records, ro.n_episodes, ro.n_steps) == (5, 4, 39)
    expected = [demo, corr, stored_form(crossing, 17), rollout]
    for i, ep in enumerate(expected):
        assert ro.episode(i).equals(ep)
    assert [e.episode_id.key for e in ro.episodes(source="correction")] == [
        corr.episode_id.key,
        crossing.episode_id.key,
    ]
    assert [m["key"] for m in ro.metadata(source=["id_demo", "rollout"])] == [
        demo.episode_id.key,
        rollout.episode_id.key,
    ]
    assert ro.records()[3]["status"] == "rejected_failed" and ro.records()[3]["n_steps"] == 0
    led = ro.ledger(0)
    assert (led.retained, led.spent, led.wasted) == (20, 8 + 15 + 8, 3 + 8)
    assert led.wasted_by_reason[WasteReason.TRUNCATED_TAIL] == 3 and led.wasted_by_reason[WasteReason.FAILED] == 8
    assert corr.episode_id in ro and failed.episode_id.key in ro and "nope" not in ro
    starts, ends = ro.episode_bounds()
    np.testing.assert_array_equal(starts, [0, 7, 19, 36])
    np.testing.assert_array_equal(ends, [7, 19, 36, 39])
    data = ro.load_data(("action",))
    np.testing.assert_array_equal(data["action"][7:19], corr.action)


def test_read_only_refuses_writes_and_changes_nothing(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 10)
    store.commit(make_episode(0))
    store.close()
    before = _snapshot(tmp_path / "store")
    ro = EpisodeStore.open(tmp_path / "store", mode="r")
    for call in (
        lambda: ro.commit(make_episode(1)),
        lambda: ro.add_episode(make_episode(2, source="id_demo")),
        lambda: ro.commit_many([make_episode(3)]),
        lambda: ro.set_round_budget(1, 5),
    ):
        with pytest.raises(StoreReadOnlyError, match="open read-only \\(mode='r'\\)"):
            call()
    ro.episode(0)
    ro.close()
    assert _snapshot(tmp_path / "store") == before


def test_duplicate_commit_is_a_no_op_across_reopen(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    ep = make_episode(0)
    assert store.commit(ep).status is S.COMMITTED
    state = _state(store)
    dup = store.commit(ep)
    assert (dup.status, dup.retained, dup.wasted, dup.stored) == (S.DUPLICATE, 0, 0, False)
    assert _state(store) == state
    failed = make_episode(1, success=False)
    store.commit(failed)
    assert store.commit(make_episode(1, success=True)).status is S.DUPLICATE  # same id: spent once already
    demo = make_episode(2, source="id_demo")
    store.add_episode(demo)
    assert store.add_episode(demo).status is S.DUPLICATE
    state = _state(store)
    store.close()
    again = EpisodeStore.open(tmp_path / "store", mode="a")
    assert _state(again) == state
    assert again.commit(ep).status is S.DUPLICATE
    assert again.commit_many([make_episode(5), make_episode(5)])[1].status is S.DUPLICATE  # within a batch
    assert _state(again)[0] == state[0] + 1


def _ident(ep):
    return f"seed={ep.seed} source={ep.source!r} length={ep.length} data_hash={episode_data_hash(ep)!r}"


def test_episode_data_hash_follows_its_documented_rule():
    ep = make_episode(0)
    h = hashlib.sha256()
    for key in ("obs", "action", "expert"):
        arr = getattr(ep, key)
        h.update(key.encode() + str(arr.shape).encode() + arr.astype(arr.dtype.newbyteorder("<")).tobytes())
    h.update(f'{{"length":12,"seed":{ep.seed},"source":"correction","takeover_step":4}}'.encode())
    assert episode_data_hash(ep) == h.hexdigest()[:16]
    assert episode_data_hash(dataclasses.replace(ep, success=False, threshold=2.0)) == episode_data_hash(ep)
    assert episode_data_hash(make_episode(0, marker=9.0)) != episode_data_hash(ep)


def _colliders():
    """(stored episode, a different episode with its id, the differing fields) -- the first two of each pair."""
    ep = make_episode(0)
    other_seed = dataclasses.replace(ep, seed=ep.seed + 1)  # same arrays, other seed
    other_data = make_episode(0, marker=9.0)  # same seed, action[:, 0] = 9 instead of 0
    other_length = make_episode(0, length=13)  # its rng draws differ too: another seed and other data
    assert other_data.seed == ep.seed and other_length.seed != ep.seed
    return [
        (other_seed, ["seed", "data_hash"]),
        (other_data, ["data_hash"]),
        (other_length, ["seed", "length", "data_hash"]),
    ]


@pytest.mark.parametrize("index", range(3), ids=["other-seed", "other-data", "other-length"])
def test_colliding_id_raises_naming_both_episodes_and_writes_nothing(tmp_path, index):
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    ep = make_episode(0)
    store.commit(ep)
    store.add_episode(make_episode(1, source="id_demo"))
    state, records, files = _state(store), store.records(), _snapshot(tmp_path / "store")
    other, differ = _colliders()[index]
    message = (
        f"episode id 'camp/r0/a1/i0/e0' already names a different episode in the store (record 0): "
        f"stored {_ident(ep)}; new {_ident(other)}; they differ in {differ}. An id must name one episode "
        "(only an identical recommit is a no-op duplicate); nothing of this batch was written"
    )
    with pytest.raises(EpisodeIdCollisionError) as err:
        store.commit(other)
    assert str(err.value) == message
    assert isinstance(err.value, ValueError)
    with pytest.raises(EpisodeIdCollisionError, match=re.escape(message)):
        store.commit_many([make_episode(2), other])  # the new, valid e2 is not written either
    assert _state(store) == state and store.records() == records
    assert _snapshot(tmp_path / "store") == files
    assert "camp/r0/a1/i0/e2" not in store
    assert store.commit(ep).status is S.DUPLICATE  # the identical recommit is still a no-op
    assert _snapshot(tmp_path / "store") == files
    store.close()
    again = EpisodeStore.open(tmp_path / "store", mode="a")
    assert _state(again) == state and again.records() == records
    with pytest.raises(EpisodeIdCollisionError, match=re.escape(message)):  # data_hash survives reopen
        again.commit(other)
    assert again.commit(ep).status is S.DUPLICATE


def test_colliding_demo_id_raises_through_add_episode(tmp_path):
    """The bug this guards: a second demo set reusing ids was reported ``duplicate`` and silently dropped."""
    store = _create(tmp_path)
    demo = make_episode(3, source="id_demo")
    store.add_episode(demo)
    files = _snapshot(tmp_path / "store")
    other = make_episode(3, source="id_demo", marker=-1.0)
    with pytest.raises(EpisodeIdCollisionError, match=r"'camp/r0/a1/i0/e3' already names a different episode"):
        store.add_episode(other)
    assert _snapshot(tmp_path / "store") == files
    assert store.add_episode(demo).status is S.DUPLICATE


def test_collision_within_one_batch_raises_and_writes_nothing(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    store.commit(make_episode(0))
    state, files = _state(store), _snapshot(tmp_path / "store")
    first, second = make_episode(5), make_episode(5, marker=9.0)
    message = (
        f"episode id 'camp/r0/a1/i0/e5' is used twice in this batch by different episodes: first {_ident(first)}; "
        f"second {_ident(second)}; they differ in ['data_hash']."
    )
    with pytest.raises(EpisodeIdCollisionError, match=re.escape(message)):
        store.commit_many([make_episode(4), first, make_episode(6), second])
    assert _state(store) == state and _snapshot(tmp_path / "store") == files
    results = store.commit_many([make_episode(4), first, first])  # identical twice: the second is a duplicate
    assert [r.status for r in results] == [S.COMMITTED, S.COMMITTED, S.DUPLICATE]
    assert store.n_records == state[0] + 2


def test_records_without_their_checksum_are_refused_not_cut(tmp_path):
    """A record line without ``crc`` (no writer of this schema leaves one) is damage, never read or repaired."""
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    store.commit_many([make_episode(0), make_episode(1)])
    store.close()
    path = tmp_path / "store" / "meta" / "records.jsonl"
    recs = [json.loads(line) for line in path.read_text().splitlines()]
    for rec in recs:
        del rec["crc"]
    path.write_text("".join(json.dumps(rec) + "\n" for rec in recs))
    _refused_untouched(tmp_path / "store", r"index entry 0 of 2 .*: its record has no checksum \(crc\)\. 1 later")


def test_truncated_suffix_is_recorded_truncated(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 10, "truncate")
    store.add_episode(make_episode(9, source="id_demo"))
    # expert actions 4, 3, 5, 2 against B = 10: committed 4, committed 3, truncated to 3 (2 wasted), full
    r = [store.commit(make_episode(i, length=4 + n, takeover_step=4)) for i, n in enumerate([4, 3, 5, 2])]
    assert [x.status for x in r] == [S.COMMITTED, S.COMMITTED, S.TRUNCATED, S.REJECTED_BUDGET_FULL]
    recs = store.records()
    assert [rec["truncated"] for rec in recs] == [False, False, False, True, False]
    assert [rec["success"] for rec in recs] == [True] * 5  # the episodes as run all succeeded
    cut = recs[3]
    assert (cut["length"], cut["n_steps"], cut["n_expert_actions"]) == (9, 7, 5)  # length as committed
    assert cut["success"] is True and (cut["success"] and not cut["truncated"]) is False  # stored rows fall short
    assert all(rec["success"] and not rec["truncated"] for rec in recs[:3])
    assert [rec["data_hash"] for rec in recs] == [
        episode_data_hash(e)
        for e in [make_episode(9, source="id_demo")]
        + [make_episode(i, length=4 + n, takeover_step=4) for i, n in enumerate([4, 3, 5, 2])]
    ]  # of the episodes as committed, before truncation
    led = store.ledger(0)
    assert (led.retained, led.retained_complete, led.retained_truncated) == (10, 7, 3)
    summary = led.summary()
    assert (summary["retained"], summary["retained_complete"], summary["retained_truncated"]) == (10, 7, 3)
    store.close()
    again = EpisodeStore.open(tmp_path / "store")
    assert again.records() == recs
    assert again.ledger(0).summary() == summary  # recomputed from the records


def test_inconsistent_truncated_field_is_corruption(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    store.commit(make_episode(0))
    store.close()
    path = tmp_path / "store" / "meta" / "records.jsonl"
    rec = json.loads(path.read_text())
    rec["truncated"] = True  # written so, checksum and all, by a faulty writer (a hand edit fails the checksum)
    rec["crc"] = _record_crc(rec)
    path.write_text(json.dumps(rec) + "\n")
    with pytest.raises(ValueError, match="'camp/r0/a1/i0/e0' has truncated=True but status='committed'"):
        EpisodeStore.open(tmp_path / "store")


def test_truncate_policy_through_store(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 10, "truncate")
    r = [store.commit(make_episode(i, length=4 + n, takeover_step=4)) for i, n in enumerate([4, 3, 5, 2])]
    assert [x.status for x in r] == [S.COMMITTED, S.COMMITTED, S.TRUNCATED, S.REJECTED_BUDGET_FULL]
    assert [x.retained for x in r] == [4, 3, 3, 0]
    assert [x.n_steps_stored for x in r] == [8, 7, 7, 0]
    assert sum(e.n_expert_actions for e in store.episodes(source="correction")) == 10
    led = store.ledger(0)
    assert (led.retained, led.spent, led.wasted, led.is_full) == (10, 14, 4, True)
    assert store.episode(2).takeover_step == 4 and store.episode(2).n_expert_actions == 3


def test_drop_policy_through_store(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 10, "drop")
    r = [store.commit(make_episode(i, length=4 + n, takeover_step=4)) for i, n in enumerate([4, 8, 6, 1])]
    assert [x.status for x in r] == [S.COMMITTED, S.REJECTED_BUDGET_FULL, S.COMMITTED, S.REJECTED_BUDGET_FULL]
    assert [x.waste_reason for x in r] == [None, WasteReason.DROPPED, None, WasteReason.BUDGET_FULL]
    led = store.ledger(0)
    assert (led.retained, led.spent, led.wasted) == (10, 19, 9)
    assert store.n_episodes == 2


def test_rounds_have_separate_budgets_and_ledger_survives_reopen(tmp_path):
    store = _create(tmp_path)
    store.set_round_budget(0, 6)
    store.set_round_budget(1, 4, "drop")
    eps = [make_episode(i, round=i % 2, length=3 + (i % 4) + 1, takeover_step=3, success=i % 5 != 2) for i in range(12)]
    store.commit_many(eps[:5])
    for ep in eps[5:]:
        store.commit(ep)
    before = store.ledgers()
    records = store.records()
    store.close()
    again = EpisodeStore.open(tmp_path / "store", mode="a")
    assert again.ledgers() == before
    assert again.records() == records
    for rnd in (0, 1):
        retained = sum(e.n_expert_actions for e in again.episodes(source="correction", round=rnd))
        assert retained == before[rnd].retained <= (6, 4)[rnd]


def test_commit_many_matches_sequential_commits(tmp_path):
    eps = [make_episode(i, length=5 + i, takeover_step=2, success=i != 3) for i in range(8)]
    a, b = _create(tmp_path, "a"), _create(tmp_path, "b")
    for s in (a, b):
        s.set_round_budget(0, 17)
    ra = [a.commit(ep) for ep in eps]
    rb = b.commit_many(eps)
    assert ra == rb
    assert a.records() == b.records()
    for i in range(a.n_episodes):
        assert a.episode(i).equals(b.episode(i))


def test_budget_configuration_rules(tmp_path):
    store = _create(tmp_path)
    with pytest.raises(ValueError, match="round=0 of 'camp/r0/a1/i0/e0' has no budget"):
        store.commit(make_episode(0))
    with pytest.raises(ValueError, match="source='correction' is budgeted in this store; use commit"):
        store.add_episode(make_episode(0))
    with pytest.raises(ValueError, match="budget=-3"):
        store.set_round_budget(0, -3)
    with pytest.raises(ValueError, match="round=-1"):
        store.set_round_budget(-1, 3)
    store.set_round_budget(0, 5)
    store.set_round_budget(0, 8)  # no decision yet: may change
    store.commit(make_episode(0))
    store.set_round_budget(0, 8)  # same value: fine
    with pytest.raises(ValueError, match="round 0 already has budget=8 policy='truncate'"):
        store.set_round_budget(0, 9)
    with pytest.raises(ValueError, match="round=3 has no budget"):
        store.ledger(3)


def test_offline_bc_can_be_budgeted(tmp_path):
    store = _create(tmp_path, budgeted_sources=("correction", "offline_bc"))
    store.set_round_budget(0, 10)
    r = store.commit(make_episode(0, source="offline_bc", length=14))
    assert (r.status, r.retained, r.n_steps_stored) == (S.TRUNCATED, 10, 10)
    assert store.ledger(0).is_full
    with pytest.raises(ValueError, match="budgeted_sources"):
        _create(tmp_path, "bad", budgeted_sources=("human",))


def _bad_episodes():
    """Episodes that pass construction but are then corrupted in place, or do not fit the store."""
    nan = make_episode(10)
    nan.action[3, 1] = np.nan
    wrong_dtype = make_episode(11)
    object.__setattr__(wrong_dtype, "obs", wrong_dtype.obs.astype(np.float64))
    empty = make_episode(12)
    for key in DATA_KEYS:
        object.__setattr__(empty, key, getattr(empty, key)[:0])
    wide = make_episode(13, dims=(OBS_DIM + 1, ACT_DIM, STATE_DIM))
    return [
        (nan, r"action must be finite, found nan at index \[3, 1\]"),
        (wrong_dtype, "obs must have dtype float32, got float64"),
        (empty, "T >= 1 steps, got T=0"),
        (wide, f"has dims .*'obs_dim': {OBS_DIM + 1}.*the store has .*'obs_dim': {OBS_DIM}"),
        ("not an episode", "expected an Episode, got str"),
    ]


@pytest.mark.parametrize("index", range(5))
def test_bad_input_raises_and_leaves_store_unchanged(tmp_path, index):
    store = _create(tmp_path)
    store.set_round_budget(0, 10)
    store.commit(make_episode(0))
    store.add_episode(make_episode(1, source="id_demo"))
    state, files = _state(store), _snapshot(tmp_path / "store")
    bad, message = _bad_episodes()[index]
    with pytest.raises(ValueError, match=message):
        store.commit(bad)
    with pytest.raises(ValueError, match=message):
        store.commit_many([make_episode(20), bad])  # the good one is not written either
    assert _state(store) == state
    assert _snapshot(tmp_path / "store") == files
    store.close()
    assert _state(EpisodeStore.open(tmp_path / "store")) == state


def test_failed_write_rolls_back(tmp_path, monkeypatch):
    import tdagger_dist.storage.store as store_mod

    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    store.commit(make_episode(0))
    state = _state(store)

    def boom(path, data):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(store_mod, "_append_bytes", boom)
    with pytest.raises(OSError, match="disk full"):
        store.commit(make_episode(1))  # data rows were written, then the record write failed
    monkeypatch.undo()
    assert _state(store) == state
    assert store.commit(make_episode(1)).status is S.COMMITTED
    store.close()
    again = EpisodeStore.open(tmp_path / "store")
    assert again.repaired == {} and again.n_records == 2
    assert again.episode(1).equals(make_episode(1))


def test_other_schema_version_and_non_stores_are_rejected(tmp_path):
    store = _create(tmp_path)
    store.close()
    group = zarr.open_group(tmp_path / "store", mode="r+")
    group.update_attributes({"schema_version": 99})
    with pytest.raises(ValueError, match="schema_version=99; this code reads schema_version=1"):
        EpisodeStore.open(tmp_path / "store")
    with pytest.raises(ValueError, match="schema_version=99"):
        EpisodeStore.open(tmp_path / "store", mode="a")
    with pytest.raises(ValueError, match="is not an episode store"):
        EpisodeStore.open(tmp_path / "nothing")
    zarr.open_group(tmp_path / "other", mode="w", attributes={"format": "someone-else"})
    with pytest.raises(ValueError, match="format='someone-else'"):
        EpisodeStore.open(tmp_path / "other")
    with pytest.raises(ValueError, match="already exists"):
        _create(tmp_path)
    with pytest.raises(ValueError, match="mode='w'"):
        EpisodeStore.open(tmp_path / "store", mode="w")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="obs_dim=0"):
        EpisodeStore.create(tmp_path / "z", obs_dim=0, act_dim=1, state_dim=1)


def test_single_writer_lock(tmp_path):
    store = _create(tmp_path)
    with pytest.raises(StoreLockedError, match="open for appending"):
        EpisodeStore.open(tmp_path / "store", mode="a")
    EpisodeStore.open(tmp_path / "store", mode="r").close()  # readers are fine
    store.close()
    EpisodeStore.open(tmp_path / "store", mode="a").close()


def _tear(root: Path, *, record: bool, index_value: int | None, extra_rows: int) -> None:
    """Simulate a kill mid-append: grow the data arrays, optionally write a record line and an index entry."""
    group = zarr.open_group(root, mode="r+")
    n_steps = int(group["meta/episode_ends"][-1])
    for key in DATA_KEYS:
        arr = group[f"data/{key}"]
        arr.resize((arr.shape[0] + extra_rows, *arr.shape[1:]))
    if record:
        with open(root / "meta" / "records.jsonl", "ab") as f:
            n = group["meta/episode_ends"].shape[0]
            rec = {
                "index": n,
                "key": "camp/r0/a9/i0/e0",
                "start": n_steps,
                "end": n_steps + extra_rows,
                "n_steps": extra_rows,
            }
            f.write(json.dumps(rec).encode() + b"\n" + b'{"index": ')  # and a half-written line
    ends = group["meta/episode_ends"]
    ends.resize((ends.shape[0] + 1,))
    if index_value is not None:
        ends[-1] = index_value
    (root / "data" / "obs" / "zarr.1234.partial").write_bytes(b"junk")


@pytest.mark.parametrize(
    ("record", "index_value"),
    [(False, None), (True, None), (True, 10**6), (False, 10**6), (True, 3)],
    ids=["fill", "record-no-index", "past-data", "no-record", "non-monotone"],
)
def test_torn_tail_is_repaired(tmp_path, record, index_value):
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    for i in range(3):
        store.commit(make_episode(i))
    state = _state(store)
    store.close()
    root = tmp_path / "store"
    _tear(root, record=record, index_value=index_value, extra_rows=12)
    torn_files = _snapshot(root)
    ro = EpisodeStore.open(root, mode="r")
    assert _state(ro) == state and ro.repaired["index_entries"] == 1
    assert _snapshot(root) == torn_files  # the read-only view repaired nothing on disk
    ro.close()
    rw = EpisodeStore.open(root, mode="a")
    assert _state(rw) == state and rw.repaired
    assert rw.commit(make_episode(3)).status is S.COMMITTED
    rw.close()
    clean = EpisodeStore.open(root)
    assert clean.repaired == {}
    assert not list(root.rglob("*.partial"))
    for i in range(4):
        assert clean.episode(i).equals(make_episode(i))


def test_stale_index_value_after_repair_is_not_trusted(tmp_path):
    """Zarr keeps stale values in a partly cut chunk; the repair overwrites them with the fill value."""
    store = _create(tmp_path)
    store.set_round_budget(0, 100)
    for i in range(3):
        store.commit(make_episode(i))
    store.close()
    root = tmp_path / "store"
    _tear(root, record=True, index_value=36 + 12, extra_rows=12)  # index written, but we drop the record
    with open(root / "meta" / "records.jsonl", "r+b") as f:
        data = f.read()
        f.seek(0)
        f.truncate()
        f.write(data[: data.rfind(b'{"index": 3')])
    EpisodeStore.open(root, mode="a").close()  # repairs: drops entry 3
    group = zarr.open_group(root, mode="r+")
    ends = group["meta/episode_ends"]
    ends.resize((4,))  # a later append grows the index again before writing its value (killed here)
    assert ends[3] == -1  # not the stale 48
    assert EpisodeStore.open(root).n_records == 3


def test_episode_reading_errors(tmp_path):
    store = _create(tmp_path)
    store.add_episode(make_episode(0, source="id_demo"))
    with pytest.raises(IndexError, match="episode index 1 out of range for 1"):
        store.episode(1)
    with pytest.raises(ValueError, match="source='demo'"):
        store.episode_indices(source="demo")
    with pytest.raises(ValueError, match="round='0'"):
        store.episode_indices(round="0")
    with pytest.raises(ValueError, match="keys="):
        store.load_data(("pixels",))
    assert store.episode(-1).equals(make_episode(0, source="id_demo"))


def test_storage_and_core_import_no_ray_or_torch():
    code = (
        "import sys; import tdagger_dist.storage, tdagger_dist.storage.sampler, tdagger_dist.storage.export, "
        "tdagger_dist.core.episode, tdagger_dist.core.budget; "
        "bad = [m for m in ('ray', 'torch', 'mani_skill', 'lerobot') if m in sys.modules]; print(bad)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])},
    )
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------- damage that is not a torn tail
def _thirty(tmp_path):
    """A store of 30 demos (one commit each) and a round-0 budget, closed; returns its root."""
    store = _create(tmp_path)
    for i in range(30):
        store.add_episode(make_episode(i, source="id_demo"))
    store.close()
    return tmp_path / "store"


def _refused_untouched(root, match):
    """Both modes refuse with ``match`` and leave every byte of the store as it was."""
    before = _snapshot(root)
    for mode in ("r", "a"):
        with pytest.raises(StoreCorruptError, match=match):
            EpisodeStore.open(root, mode=mode)
    assert _snapshot(root) == before


@pytest.mark.parametrize(
    ("old", "new", "why"),
    [(b'"length": 12', b'"length": 13', "checksum"), (b'"source": "id', b'"source"; "id', "not JSON")],
    ids=["still-json", "garbled"],
)
def test_a_damaged_record_in_the_middle_is_refused_never_cut(tmp_path, old, new, why):
    root = _thirty(tmp_path)
    path = root / "meta" / "records.jsonl"
    lines = path.read_bytes().split(b"\n")
    assert old in lines[4]
    lines[4] = lines[4].replace(old, new, 1)  # a 1-2 byte flip in record 5 of 30
    path.write_bytes(b"\n".join(lines))
    _refused_untouched(root, rf"damaged at index entry 4 of 30 .*line 5, byte \d+\): .*{why}.* 25 later entries")


def test_a_missing_index_chunk_under_committed_records_is_refused(tmp_path):
    root = _thirty(tmp_path)
    chunk = root / "meta" / "episode_ends" / "c" / "0"
    assert chunk.is_file()
    chunk.unlink()  # every entry reads as the fill value -1
    _refused_untouched(root, r"index entries from 0 on are missing .* record line 2 was committed before them")


def test_a_batch_killed_before_its_index_is_a_torn_tail(tmp_path):
    """One commit of three demos whose index entries were never written: dropped, the rest kept."""
    store = _create(tmp_path)
    for i in range(2):
        store.add_episode(make_episode(i, source="id_demo"))
    store.commit_many([make_episode(i, source="id_demo") for i in range(2, 5)])
    store.close()
    root = tmp_path / "store"
    zarr.open_group(root, mode="r+")["meta/episode_ends"][2:] = -1  # killed after the records, before the index
    again = EpisodeStore.open(root, mode="a")
    assert again.n_records == 2 and again.repaired["index_entries"] == 3
    assert again.commit_many([make_episode(i, source="id_demo") for i in range(2, 5)])[0].stored
    again.close()
    assert EpisodeStore.open(root).n_records == 5


def test_a_store_records_its_task_and_refuses_another(tmp_path):
    store = _create(tmp_path, task="PickCube-Goal", family="pick_cube")
    store.commit(make_episode(0, source="id_demo", takeover_step=0))
    store.close()
    before = _snapshot(tmp_path / "store")
    with EpisodeStore.open(tmp_path / "store") as ro:
        assert (ro.task, ro.family) == ("PickCube-Goal", "pick_cube")
        ro.check_task("PickCube-Goal", "pick_cube")
        with pytest.raises(StoreTaskError, match="holds episodes of task 'PickCube-Goal', not task='PickCube-Yaw'"):
            ro.check_task("PickCube-Yaw", "pick_cube")
        with pytest.raises(StoreTaskError, match="cannot take task='StackCube-Red' of family 'stack_cube'"):
            ro.check_task("StackCube-Red", "stack_cube")
        with pytest.raises(StoreReadOnlyError):
            ro.retag("PickCube-Yaw", "pick_cube")
    assert _snapshot(tmp_path / "store") == before  # refusing wrote nothing


def test_retag_stays_within_the_family_and_survives_reopen(tmp_path):
    with _create(tmp_path, task="PickCube-Goal", family="pick_cube") as store:
        with pytest.raises(StoreTaskError, match="is of family 'pick_cube'"):
            store.retag("StackCube-Red", "stack_cube")
        store.retag("PickCube-Yaw", "pick_cube")
    with EpisodeStore.open(tmp_path / "store") as store:
        assert store.task == "PickCube-Yaw"
        store.check_task("PickCube-Yaw", "pick_cube")


def test_a_store_without_a_task_accepts_any_and_bad_names_are_refused(tmp_path):
    with _create(tmp_path) as store:  # a store made before stores recorded their task
        assert store.task is None and store.family is None
        store.check_task("Anything", "any_family")
    with pytest.raises(ValueError, match="task='' must be a non-empty string or None"):
        _create(tmp_path, name="bad", task="")


@pytest.mark.parametrize("damage", ["no_records", "bad_zarr_json", "bad_chunk"])
def test_damage_outside_the_index_is_refused_naming_the_file(tmp_path, damage):
    from tdagger_dist.campaign.verify import verify_run_dir

    with _create(tmp_path) as store:
        store.commit(make_episode(0, source="id_demo", takeover_step=0))
    root = tmp_path / "store"
    if damage == "no_records":
        (root / "meta" / "records.jsonl").unlink()
        want = "has no meta/records.jsonl"
    elif damage == "bad_zarr_json":
        (root / "zarr.json").write_text("{bad")
        want = "zarr.json cannot be read (JSONDecodeError"
    else:
        chunk = next(p for p in (root / "data" / "obs").rglob("*") if p.is_file() and p.name != "zarr.json")
        chunk.write_bytes(b"garbage")
        want = "data/obs rows 0..12 cannot be read"
    before = _snapshot(root)
    for mode in ("r", "a"):
        with pytest.raises(StoreCorruptError, match=re.escape(want)), EpisodeStore.open(root, mode=mode) as s:
            s.load_data()
    assert _snapshot(root) == before  # refused, nothing changed
    result = verify_run_dir(root)  # `tdagger verify STORE` names it too
    assert not result.ok and want in result.violations[0].detail
