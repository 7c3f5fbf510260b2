"""PooledTakeover on a fake robot: waiting, the deadman, a person's end and a page that leaves mid-takeover."""

import time

import numpy as np
import pytest

from tdagger_dist.experts import ExpertPool
from tdagger_dist.experts.takeover import PooledTakeover, TakeoverSettings


class Env:
    """Just what a takeover reads of a TaskEnv; make_oracle is replaced below."""

    steps = 5

    class spec:  # noqa: N801
        family = "PickCube"

    raw = None

    def view(self):
        return np.zeros((8, 8, 3), np.uint8)


class Oracle:
    phases = ["reach"]
    phase = "reach"

    def act(self):
        return np.full(7, 0.25, np.float32)


@pytest.fixture(autouse=True)
def _fake_oracle(monkeypatch):
    monkeypatch.setattr("tdagger_dist.experts.takeover.make_oracle", lambda family, raw: Oracle())


def settings(**kw):
    return TakeoverSettings(**{"rate_hz": 1000.0, "view_size": 8, "poll_s": 0.001, **kw})


def test_give_up_when_no_expert_is_free_and_hold_until_one_is():
    pool = ExpertPool("oracle", 1)
    busy = pool.request("other", 0.0)
    assert pool.poll(busy) is not None
    t = PooledTakeover(pool, "r0", settings(wait="give_up"))
    assert t.start(Env(), margin=1.0, status={}) is False and t.segments == []
    t = PooledTakeover(pool, "r0", settings(max_wait_s=0.05))
    assert t.start(Env(), margin=1.0, status={}) is False and t.wait_s >= 0.05
    pool.release(busy)
    t = PooledTakeover(pool, "r0", settings())
    assert t.start(Env(), margin=1.0, status={}) and t.segments == [(5, "oracle", "oracle-0")]
    a, phase, done = t.next_action(Env(), np.zeros(3), {})
    assert np.allclose(a, 0.25) and phase == 0 and not done
    t.finish()
    assert pool.stats()["interventions"] == 2


def test_a_robot_gives_up_at_once_when_the_pool_s_expert_time_is_spent():
    pool = ExpertPool("oracle", 1)
    pool.set_time_budget(1e-9)
    busy = pool.request("other", 0.0)
    assert pool.poll(busy) is not None  # granted before anything was spent
    time.sleep(0.01)
    t = PooledTakeover(pool, "r0", settings(max_wait_s=30.0))
    start = time.monotonic()
    assert t.start(Env(), margin=1.0, status={}) is False and t.segments == []
    assert time.monotonic() - start < 5.0  # it did not hold for max_wait_s
    assert pool.stats()["cancelled"] == 1


def test_a_person_drives_holds_past_the_deadman_and_ends_the_takeover():
    pool = ExpertPool("human", 1)
    ana = pool.join("ana")
    t = PooledTakeover(pool, "r0", settings(deadman_s=0.2, hint=True))
    env = Env()
    assert t.start(env, margin=2.0, status={"gamma": 1.0})
    assert t.segments == [(5, "human", "ana")]
    assert t.next_action(env, np.zeros(3), {"step": 5}) == (None, -1, False)  # not engaged: hold
    assert pool.view(ana)["status"]["hint"] == [0.25] * 7  # the page shows the oracle's suggestion
    pool.send(ana, engage=True)
    pool.send(ana, action=[1, 0, 0, 0, 0, 0, 1], seq=7)
    a, phase, done = t.next_action(env, np.zeros(3), {"step": 5})
    assert a.tolist() == [1, 0, 0, 0, 0, 0, 1] and phase == -1 and not done
    t.next_action(env, np.zeros(3), {"step": 6})
    assert pool.view(ana)["status"]["applied_seq"] == 7  # echoed for the page's latency
    time.sleep(0.25)  # past the deadman: the arm holds
    assert t.next_action(env, np.zeros(3), {"step": 6})[0] is None
    pool.send(ana, done="success")
    assert t.next_action(env, np.zeros(3), {"step": 6}) == (None, -1, True)
    t.finish()
    assert pool.view(ana)["state"] == "idle"


def test_a_page_that_leaves_hands_the_robot_to_the_scripted_oracle():
    pool = ExpertPool("human", 1)
    ana = pool.join("ana")
    t = PooledTakeover(pool, "r0", settings(on_disconnect="oracle"))
    env = Env()
    assert t.start(env, margin=2.0, status={})
    pool.send(ana, engage=True)
    pool.send(ana, action=[0.0] * 7, seq=1)
    assert t.next_action(env, np.zeros(3), {})[0] is not None
    env.steps = 9
    pool.leave(ana)
    a, phase, done = t.next_action(env, np.zeros(3), {})
    assert np.allclose(a, 0.25) and not done  # the scripted oracle acts at once
    assert t.segments == [(5, "human", "ana"), (9, "oracle", "oracle")]


def test_a_page_that_leaves_with_on_disconnect_hold_waits_for_the_next_person():
    pool = ExpertPool("human", 2)
    pool.join("ana")
    t = PooledTakeover(pool, "r0", settings(on_disconnect="hold", max_wait_s=0.05))
    env = Env()
    assert t.start(env, margin=2.0, status={})
    pool.leave("human-0")
    assert t.next_action(env, np.zeros(3), {}) == (None, -1, True)  # nobody came back within max_wait_s
    bo = pool.join("bo")
    t = PooledTakeover(pool, "r1", settings(on_disconnect="hold", max_wait_s=5.0))
    assert t.start(env, margin=2.0, status={})
    pool.join("cy")
    pool.leave(bo)
    assert t.next_action(env, np.zeros(3), {}) == (None, -1, False)  # regranted: cy drives next
    assert t.segments == [(5, "human", "cy")]  # bo executed nothing (still step 5): that segment is dropped


def test_settings_are_checked():
    with pytest.raises(ValueError, match="experts.wait='sleep'"):
        TakeoverSettings(wait="sleep")
    with pytest.raises(ValueError, match="experts.deadman_s=0"):
        TakeoverSettings(deadman_s=0)
