"""Camera stores: frames beside the state arrays, every store invariant kept (budget, truncation, torn tails)."""

import numpy as np
import pytest
import zarr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from storage_helpers import ACT_DIM, OBS_DIM, STATE_DIM, make_episode, stored_form

from tdagger_dist.core.budget import DecisionStatus
from tdagger_dist.core.episode import Episode
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.store import episode_data_hash

SIZE = (8, 6)


def _create(path, image_size=SIZE, **kw):
    return EpisodeStore.create(path, obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM, image_size=image_size, **kw)


def test_a_camera_store_round_trips_frames_and_mask_and_compresses_them(tmp_path):
    store = _create(tmp_path / "store")
    store.set_round_budget(0, 100)
    eps = [make_episode(0, source="id_demo", image_size=SIZE), make_episode(1, image_size=SIZE)]
    for ep in eps:
        store.commit(ep)
    assert store.image_size == SIZE and store.data_keys[-2:] == ("image", "image_mask")
    store.close()
    again = EpisodeStore.open(tmp_path / "store")
    assert again.image_size == SIZE
    for i, ep in enumerate(eps):
        got = again.episode(i)
        assert got.equals(ep) and got.image_size == SIZE
        assert np.array_equal(got.image_mask, np.arange(ep.length) % 3 == 0)
    assert [e.equals(ep) for e, ep in zip(again.episodes(), eps, strict=True)] == [True, True]
    rows = np.asarray([0, 3, 14, 23])
    data = again.load_data(["image", "image_mask"])
    assert np.array_equal(again.read_rows("image", rows), data["image"][rows])
    arr = zarr.open_array(tmp_path / "store" / "data" / "image", mode="r")
    assert [type(c).__name__ for c in arr.compressors] == ["ZstdCodec"]
    assert arr.chunks[1:] == (*SIZE, 3)


def test_state_and_camera_episodes_only_go_into_stores_of_their_kind(tmp_path):
    state = EpisodeStore.create(tmp_path / "state", obs_dim=OBS_DIM, act_dim=ACT_DIM, state_dim=STATE_DIM)
    state.set_round_budget(0, 100)
    with pytest.raises(ValueError, match=r"image_size=\(8, 6\); the store is a state store"):
        state.commit(make_episode(0, image_size=SIZE))
    with pytest.raises(ValueError, match=r"\['image'\] not in .* \(a state store: no camera arrays\)"):
        state.load_data(["image"])
    camera = _create(tmp_path / "camera")
    camera.set_round_budget(0, 100)
    with pytest.raises(ValueError, match=r"image_size=None; the store is image_size=\(8, 6\)"):
        camera.commit(make_episode(0))
    with pytest.raises(ValueError, match=r"image_size=\(6, 8\); the store is image_size=\(8, 6\)"):
        camera.commit(make_episode(0, image_size=(6, 8)))
    assert state.n_records == camera.n_records == 0  # nothing written by a refused commit
    for bad in [(0, 4), (4,), (4.0, 4), True]:
        with pytest.raises(ValueError, match="image_size=.* must be None or \\(H, W\\)"):
            _create(tmp_path / f"bad{bad}", image_size=bad)


def test_episode_images_are_validated_and_truncated_with_the_rows():
    ep = make_episode(0, length=10, takeover_step=4, image_size=SIZE)
    cut = ep.truncated(6)
    assert cut.image.shape == (6, *SIZE, 3) and np.array_equal(cut.image, ep.image[:6])
    assert np.array_equal(cut.image_mask, ep.image_mask[:6])
    assert "image" not in ep.metadata() and "image_mask" not in ep.metadata()
    kw = {f: getattr(ep, f) for f in Episode.__dataclass_fields__}
    with pytest.raises(ValueError, match="image and image_mask come together"):
        Episode(**{**kw, "image_mask": None})
    with pytest.raises(ValueError, match="image must be a uint8"):
        Episode(**{**kw, "image": ep.image.astype(np.float32)})
    with pytest.raises(ValueError, match=r"image must have shape \(T=10, H, W, 3\)"):
        Episode(**{**kw, "image": ep.image[:, :, :, :1].copy()})
    with pytest.raises(ValueError, match=r"image_mask must be a bool array of shape \(T=10,\)"):
        Episode(**{**kw, "image_mask": ep.image_mask[:5]})
    other = ep.image.copy()
    other[0, 0, 0, 0] ^= 1
    changed = Episode(**{**kw, "image": other})
    assert not changed.equals(ep) and episode_data_hash(changed) != episode_data_hash(ep)
    state = make_episode(0, length=10, takeover_step=4)
    assert not state.equals(ep)  # the same state rows, but no frames


def test_a_kill_after_the_frames_were_written_is_a_torn_tail(tmp_path):
    store = _create(tmp_path / "store")
    store.set_round_budget(0, 100)
    for i in range(2):
        store.commit(make_episode(i, image_size=SIZE))

    def die(part, index):
        if part == "data":
            raise KeyboardInterrupt  # the writer killed between its frames and its record lines

    store.after_write = die
    with pytest.raises(KeyboardInterrupt):
        store.commit(make_episode(2, image_size=SIZE))
    store.close()
    arr = zarr.open_array(tmp_path / "store" / "data" / "image", mode="r")
    again = EpisodeStore.open(tmp_path / "store", mode="a")
    assert again.n_episodes == 2 and arr.shape[0] == again.n_steps  # rolled back, frames included
    assert again.commit(make_episode(2, image_size=SIZE)).status is DecisionStatus.COMMITTED
    again.close()
    final = EpisodeStore.open(tmp_path / "store")
    assert final.repaired == {}
    assert [e.equals(make_episode(i, image_size=SIZE)) for i, e in enumerate(final.episodes())] == [True] * 3


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    budget=st.integers(1, 40),
    episodes=st.lists(
        st.tuples(st.integers(2, 14), st.integers(0, 13), st.booleans(), st.integers(1, 4)), min_size=1, max_size=8
    ),
)
def test_frames_follow_their_rows_under_any_budget(tmp_path_factory, budget, episodes):
    """Whatever the budget truncates or rejects, each stored episode's frames are exactly its stored rows'."""
    path = tmp_path_factory.mktemp("prop") / "store"
    store = _create(path, image_chunk=4)
    store.set_round_budget(0, budget)
    made = []
    for seq, (length, ts, success, stride) in enumerate(episodes):
        ep = make_episode(seq, length=length, takeover_step=min(ts, length - 1), success=success,
                          image_size=SIZE, image_stride=stride)  # fmt: skip
        made.append((ep, store.commit(ep)))
    store.close()
    again = EpisodeStore.open(path)
    stored = [stored_form(ep, res.n_steps_stored) for ep, res in made if res.stored]
    assert again.n_episodes == len(stored)
    assert all(got.equals(want) for got, want in zip(again.episodes(), stored, strict=True))
    assert again.ledger(0).retained == sum(int(e.n_expert_actions) for e in stored) <= budget
    data = again.load_data(["image", "image_mask", "expert"])
    assert data["image"].shape == (again.n_steps, *SIZE, 3)
    assert not data["image"][~data["image_mask"]].any()  # rows without a frame hold zeros
