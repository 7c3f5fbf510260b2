import numpy as np
import pytest
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, make_episode

from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.sampler import MixedChunkSampler


@pytest.fixture
def store(tmp_path):
    s = EpisodeStore.create(tmp_path / "s", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    for rnd in (0, 1):
        s.set_round_budget(rnd, 1000)
    seq = 0
    for length in (3, 7, 11, 20):  # ID demos: action[:, 0] = seq marks the episode, action[:, 1] = t
        s.add_episode(make_episode(seq, source="id_demo", length=length))
        seq += 1
    for rnd, (length, ts) in [(0, (9, 4)), (0, (15, 10)), (1, (6, 1)), (1, (30, 25))]:
        s.commit(make_episode(seq, length=length, takeover_step=ts, round=rnd))
        seq += 1
    s.add_episode(make_episode(seq, source="rollout", length=8))
    return s


def test_fixed_ratio_per_batch(store):
    for ratio, n_id in [((1, 1), 32), ((3, 1), 48), ((1, 3), 16), ((1, 0), 64), ((0, 1), 0)]:
        sampler = MixedChunkSampler(store, 64, ratio=ratio, seed=1)
        batch = sampler.sample()
        assert batch["is_correction"].shape == (64,)
        assert int((~batch["is_correction"]).sum()) == n_id
        # the flag matches the episode the sample came from
        sources = [store.metadata()[i]["source"] for i in batch["episode_index"]]
        assert [s == "correction" for s in sources] == batch["is_correction"].tolist()


def test_ratio_over_many_batches_and_uniform_starts(store):
    sampler = MixedChunkSampler(store, 10, ratio=(2, 3), seed=0)
    flags = np.concatenate([sampler.sample()["is_correction"] for _ in range(200)])
    assert abs(flags.mean() - 0.6) < 1e-9  # exact: the counts are fixed per batch
    # within the ID pool, starts are uniform over steps: an episode's share tracks its length
    picks = np.concatenate([b["episode_index"][~b["is_correction"]] for b in (sampler.sample() for _ in range(400))])
    share = np.bincount(picks, minlength=4)[:4] / picks.size
    np.testing.assert_allclose(share, np.array([3, 7, 11, 20]) / 41, atol=0.03)


def test_windows_never_cross_episode_ends(store):
    H = 6
    sampler = MixedChunkSampler(store, 256, chunk=H, seed=3)
    starts, ends = store.episode_bounds()
    lengths = ends - starts
    for _ in range(10):
        b = sampler.sample()
        assert b["obs"].shape == (256, OBS_DIM) and b["action"].shape == (256, H, ACT_DIM)
        assert b["action_mask"].shape == (256, H) and b["action_mask"].dtype == bool
        for j in range(256):
            ep, t = int(b["episode_index"][j]), int(b["t"][j])
            marker = store.metadata()[ep]["episode_seq"]
            assert b["obs"][j, 0] == t  # obs[:, 0] = t in the helper
            valid = b["action_mask"][j]
            n_valid = min(H, int(lengths[ep]) - t)
            assert valid.tolist() == [k < n_valid for k in range(H)]
            assert np.all(b["action"][j, :, 0] == marker)  # every action (padding included) is this episode's
            np.testing.assert_array_equal(b["action"][j, :n_valid, 1], t + np.arange(n_valid))
            np.testing.assert_array_equal(b["action"][j, n_valid:, 1], t + n_valid - 1)  # last-action padding


def test_correction_windows_start_at_expert_steps(store):
    sampler = MixedChunkSampler(store, 128, ratio=(0, 1), seed=5)
    meta = store.metadata()
    seen = set()
    for _ in range(20):
        b = sampler.sample()
        for ep, t in zip(b["episode_index"], b["t"], strict=True):
            assert t >= meta[ep]["takeover_step"]
            seen.add((int(ep), int(t)))
    # every expert step of every correction is reachable: 5 + 5 + 5 + 5 starts
    assert sampler.n_starts == {"id": 41, "correction": 20}
    assert len(seen) == 20


def test_round_and_source_filters(store):
    only_r0 = MixedChunkSampler(store, 64, ratio=(0, 1), rounds=[0], seed=0)
    b = only_r0.sample()
    assert {store.metadata()[i]["round"] for i in b["episode_index"]} == {0}
    assert only_r0.n_starts["correction"] == 10
    rollouts = MixedChunkSampler(store, 8, ratio=(1, 0), id_sources=("rollout",), seed=0)
    assert rollouts.n_starts == {"id": 8, "correction": 20}
    with pytest.raises(ValueError, match=r"the ID pool \(sources \['id_demo'\], rounds \[7\]\) has no valid"):
        MixedChunkSampler(store, 8, rounds=[7])
    with pytest.raises(ValueError, match=r"the correction pool \(sources \['correction'\], rounds \[2\]\)"):
        MixedChunkSampler(store, 8, rounds=[2], ratio=(0, 1))


def test_seeded_and_validated(store):
    a = MixedChunkSampler(store, 16, seed=9).sample()
    b = MixedChunkSampler(store, 16, seed=9).sample()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    it = iter(MixedChunkSampler(store, 4, seed=0))
    assert next(it)["obs"].shape == (4, OBS_DIM)
    for kwargs, message in [
        ({"batch_size": 0}, "batch_size=0"),
        ({"batch_size": 4, "chunk": 0}, "chunk=0"),
        ({"batch_size": 4, "ratio": (0, 0)}, r"ratio=\(0, 0\)"),
        ({"batch_size": 4, "ratio": (1, -1)}, r"ratio=\(1, -1\)"),
        ({"batch_size": 4, "id_sources": ("correction",)}, "share \\['correction'\\]"),
    ]:
        with pytest.raises(ValueError, match=message):
            MixedChunkSampler(store, **kwargs)
