"""ExpertPool: allocation (FIFO, priority by margin), the person's mailbox, and the accounting, on a fake clock."""

import pytest

from tdagger_dist.experts import ExpertPool


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_fifo_grants_in_arrival_order_and_counts_waits_and_utilization():
    clock = Clock()
    pool = ExpertPool("oracle", 1, "fifo", clock=clock)
    a = pool.request("r0", margin=0.1)
    b = pool.request("r1", margin=5.0)
    assert pool.poll(a) == {"expert": "oracle-0", "kind": "oracle", "person": ""}
    assert pool.poll(b) is None  # one expert, busy
    clock.t = 2.0
    pool.release(a)
    assert pool.poll(b)["expert"] == "oracle-0"  # granted at t = 2: waited 2 s
    clock.t = 4.0
    pool.release(b)
    s = pool.stats()
    assert s["interventions"] == 2 and s["wait_s_mean"] == pytest.approx(1.0) and s["wait_s_max"] == 2.0
    assert s["utilization"] == pytest.approx(1.0)  # busy 0-2 and 2-4 of a 4 s period
    assert s["queue_max"] == 1 and s["queue_mean"] == pytest.approx(0.5)  # one robot waited 2 s of 4


def test_priority_grants_the_largest_margin_first_ties_by_arrival():
    pool = ExpertPool("oracle", 1, "priority", clock=Clock())
    first = pool.request("r0", margin=1.0)
    low, high, high2 = pool.request("r1", 0.5), pool.request("r2", 3.0), pool.request("r3", 3.0)
    pool.release(first)
    assert pool.poll(high) is not None and pool.poll(high2) is None and pool.poll(low) is None
    pool.release(high)
    assert pool.poll(high2) is not None  # the tie goes to the earlier request
    pool.release(high2)
    assert pool.poll(low) is not None


def test_a_cancelled_request_frees_its_place_and_an_ended_ticket_cannot_be_polled():
    clock = Clock()
    pool = ExpertPool("oracle", 1, clock=clock)
    a, b = pool.request("r0", 0.0), pool.request("r1", 0.0)
    clock.t = 1.5
    pool.cancel(b)
    with pytest.raises(ValueError, match="has ended"):
        pool.poll(b)
    assert pool.stats(reset=True)["cancelled"] == 1
    pool.release(a)
    assert pool.stats()["interventions"] == 0  # a new period
    with pytest.raises(ValueError, match="unknown ticket"):
        pool.poll("t99")


def test_people_join_drive_through_the_mailbox_and_leaving_ends_the_grant():
    clock = Clock()
    pool = ExpertPool("human", 1, clock=clock)
    assert pool.view(pool.join("ana"))["state"] == "idle"
    with pytest.raises(ValueError, match="experts.count=1"):
        pool.join("bo")
    ana = "human-0"
    t = pool.request("r0", margin=2.0, context={"task": "PickCube-Goal"})
    assert pool.poll(t) == {"expert": ana, "kind": "human", "person": "ana"}
    pool.publish(t, b"jpeg", {"step": 3})
    pool.set_info(budget_left=17)
    view = pool.view(ana)
    assert view["state"] == "asked" and view["frame"] == b"jpeg" and view["status"] == {"budget_left": 17, "step": 3}
    pool.send(ana, action=[0.5] * 7, seq=1)  # not engaged yet: ignored
    assert pool.command(t)["action"] is None and not pool.command(t)["engaged"]
    clock.t = 1.0
    pool.send(ana, engage=True)
    pool.send(ana, action=[0.5] * 7, seq=2)
    clock.t = 1.25
    cmd = pool.command(t)
    assert cmd["engaged"] and cmd["action"] == [0.5] * 7 and cmd["seq"] == 2 and cmd["age_s"] == pytest.approx(0.25)
    assert pool.view(ana)["state"] == "driving"
    pool.leave(ana)
    assert pool.command(t)["connected"] is False
    assert pool.stats()["disconnects"] == 1
    pool.release(t)  # the robot gives it back afterwards: a no-op


def test_bad_settings_and_inputs_are_refused_with_the_value():
    with pytest.raises(ValueError, match="experts.kind='robot'"):
        ExpertPool("robot")
    with pytest.raises(ValueError, match="experts.count=0"):
        ExpertPool("oracle", 0)
    with pytest.raises(ValueError, match="experts.allocation='lifo'"):
        ExpertPool("oracle", 1, "lifo")
    pool = ExpertPool("oracle", 1)
    with pytest.raises(ValueError, match="no person can join"):
        pool.join("ana")
    with pytest.raises(ValueError, match="never granted"):
        pool.release(pool.request("r0", 0.0) and pool.request("r1", 0.0))
    mixed = ExpertPool("mixed", 1)
    ana = mixed.join("ana")
    assert mixed.poll(mixed.request("r0", 0.0))["expert"] == ana  # a free person before a free oracle
    with pytest.raises(ValueError, match="done='maybe'"):
        mixed.send(ana, done="maybe")


def test_an_expert_time_budget_closes_the_pool_once_spent_and_cancels_the_waiting():
    clock = Clock()
    pool = ExpertPool("oracle", 1, "fifo", clock=clock)
    pool.set_time_budget(3.0)
    a, b = pool.request("r0", 0.0), pool.request("r1", 0.0)
    assert pool.poll(a) is not None and pool.poll(b) is None and not pool.exhausted()
    clock.t = 2.0
    pool.release(a)
    assert pool.poll(b) is not None  # 2 s of 3 spent: still open
    clock.t = 3.5  # the grant in progress runs past the budget: it is not cut
    assert pool.exhausted()
    c = pool.request("r2", 0.0)
    pool.release(b)  # the expert is free, but the pool grants nothing more
    closed = pool.poll(c)
    assert "closed" in closed and "3 s" in closed["closed"]
    with pytest.raises(ValueError, match="has ended"):
        pool.poll(c)  # the pool cancelled it
    s = pool.stats(reset=True)
    assert s["expert_busy_s"] == pytest.approx(3.5) and s["closed"] == 1.0 and s["time_budget_s"] == 3.0
    assert s["cancelled"] == 1 and s["interventions"] == 2
    d = pool.request("r3", 0.0)  # a new period (round): the budget applies afresh
    assert pool.poll(d) is not None and not pool.exhausted()
    pool.set_time_budget(None)
    assert pool.stats()["time_budget_s"] != pool.stats()["time_budget_s"]  # NaN: no budget
    for bad in (0, -1.0, True, "3"):
        with pytest.raises(ValueError, match="time_budget_s"):
            pool.set_time_budget(bad)


def test_a_person_who_leaves_still_spent_their_time_against_the_budget():
    clock = Clock()
    pool = ExpertPool("human", 2, "fifo", clock=clock)
    pool.set_time_budget(5.0)
    ana = pool.join("ana")
    a = pool.request("r0", 0.0)
    assert pool.poll(a)["expert"] == ana
    clock.t = 4.0
    pool.leave(ana)  # mid-grant: 4 s of ana's time spent
    bo = pool.join("bo")
    b = pool.request("r1", 0.0)
    assert pool.poll(b)["expert"] == bo and not pool.exhausted()
    clock.t = 5.0  # bo's first second: 5 s spent in all, though only bo is here
    assert pool.exhausted()
    s = pool.stats()
    assert s["expert_busy_s"] == pytest.approx(5.0) and s["closed"] == 1.0
    assert s["utilization"] == pytest.approx(1.0 / 5.0)  # the people present: bo, busy 1 s of the 5 s period
    assert pool.stats(reset=True)["expert_busy_s"] == pytest.approx(5.0)
    assert pool.stats()["expert_busy_s"] == pytest.approx(0.0)  # a new period forgets who left
