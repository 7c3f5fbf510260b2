"""The one scheduler: bounded in-flight requests, completion order, restarts, budgeted collection; no sim, no Ray.

A deferred test backend runs a call only when the scheduler waits for it, picking a pending call at random (seeded),
so completion order differs from submission order, as it does under Ray.
"""

import random
import time
from dataclasses import replace
from types import SimpleNamespace

import pytest

from tdagger_dist.actors.backend import ActorLost, Backend, Handle, LocalBackend
from tdagger_dist.actors.collector import CollectedEpisode
from tdagger_dist.campaign.collect import collect_round
from tdagger_dist.campaign.scheduler import Request, Scheduler


class _Ref:
    def __init__(self, handle, method, args, kwargs):
        self.handle, self.method, self.args, self.kwargs = handle, method, args, kwargs
        self.done, self.value, self.error = False, None, None


class DeferredBackend(Backend):
    """Calls run when waited for, in a seeded random order; tracks how many are pending per actor."""

    name = "deferred"

    def __init__(self, restartable=True, seed=0):
        self.rng = random.Random(seed)
        self.pending: list[_Ref] = []
        self.max_pending: dict[str, int] = {}
        self.restartable = restartable
        self.timeouts, self.restarted = [], []

    def restart(self, handle):
        """Kill a hung collector: its pending calls end in ActorLost."""
        self.restarted.append(handle.label)
        handle.target.hung, handle.target.dead = False, True

    def spawn(self, cls, *args, label, options=None, **init):  # pragma: no cover - not used here
        raise NotImplementedError

    threshold_client = spawn

    def submit(self, handle, method, args, kwargs):
        ref = _Ref(handle, method, args, kwargs)
        self.pending.append(ref)
        n = sum(1 for r in self.pending if r.handle is handle)
        self.max_pending[handle.label] = max(self.max_pending.get(handle.label, 0), n)
        return ref

    def wait(self, refs, *, timeout_s=None):
        ready = [r for r in self.pending if r in refs and not getattr(r.handle.target, "hung", False)]
        if not ready:  # only hung collectors' calls are left: the timeout passes
            assert timeout_s is not None, "a wait without a timeout on a hung collector would never return"
            self.timeouts.append(timeout_s)
            time.sleep(timeout_s)
            return None
        ref = self.rng.choice(ready)
        self.pending.remove(ref)
        try:
            ref.value = getattr(ref.handle.target, ref.method)(*ref.args, **ref.kwargs)
        except Exception as err:
            ref.error = err
        ref.done = True
        return ref

    def get(self, ref, *, timeout_s=None, what="a call"):
        if not ref.done:  # run it now (wait picks it: the only candidate)
            self.wait([ref])
        if ref.error is not None:
            raise ref.error
        return ref.value

    def wait_restarted(self, handle, timeout_s=300.0):
        handle.target.dead = False
        return self.restartable


class Echo:
    """A collector stand-in: ``work(x)`` returns (x, who); dies (ActorLost) at its calls numbered in ``die_on``.

    Once dead, every call raises until the backend restarts it (``wait_restarted`` clears ``dead``).
    """

    def __init__(self, name, die_on=()):
        self.name, self.die_on, self.dead, self.calls = name, set(die_on), False, 0

    def work(self, x):
        self.calls += 1
        if self.dead or self.calls in self.die_on:
            self.dead = True
            raise ActorLost(f"{self.name} died on {x}")
        return x, self.name


def _collectors(backend, *die_on):
    return [Handle(backend, Echo(f"c{i}", d), f"c{i}") for i, d in enumerate(die_on)]


def test_map_keeps_request_order_under_completion_order_and_bounds_in_flight():
    backend = DeferredBackend()
    collectors = _collectors(backend, (), ())
    done = []
    out = Scheduler(backend, collectors, max_in_flight=2).map([Request("work", (k,)) for k in range(9)], done.append)
    assert [x for x, _ in out] == list(range(9))  # request order
    assert [x for x, _ in done] != list(range(9))  # ... although they finished in another order
    assert backend.max_pending == {"c0": 2, "c1": 2}
    assert {who for _, who in out} == {"c0", "c1"}


def test_a_request_lost_with_its_collector_runs_again_after_one_restart():
    backend = DeferredBackend()
    collectors = _collectors(backend, (2,), ())
    restarts = []
    sched = Scheduler(backend, collectors, max_in_flight=2, on_restart=restarts.append)
    out = sched.map([Request("work", (k,)) for k in range(8)])
    assert [x for x, _ in out] == list(range(8))  # nothing missing, nothing twice
    assert restarts == [0]  # one death, one restart (later failures of the dead incarnation restart nothing)
    assert sched.alive == {0, 1}


def test_a_collector_that_cannot_restart_is_dropped_and_the_rest_finish():
    backend = DeferredBackend(restartable=False)
    collectors = _collectors(backend, (2,), ())
    sched = Scheduler(backend, collectors, max_in_flight=1)
    out = sched.map([Request("work", (k,)) for k in range(6)])
    assert [x for x, _ in out] == list(range(6)) and sched.alive == {1}
    assert {who for x, who in out if x >= 2} == {"c1"}


def test_a_hung_collector_is_killed_for_a_restart_after_the_request_timeout_and_its_request_runs_again():
    backend = DeferredBackend()
    collectors = _collectors(backend, (), ())
    collectors[0].target.hung = True  # its simulator never returns
    restarts = []
    sched = Scheduler(backend, collectors, max_in_flight=1, on_restart=restarts.append, request_timeout_s=0.05)
    out = sched.map([Request("work", (k,)) for k in range(6)])
    assert [x for x, _ in out] == list(range(6))  # nothing missing, nothing twice
    assert backend.restarted == ["c0"] and restarts == [0]  # killed once, restarted once
    assert len(backend.timeouts) == 1 and 0 <= backend.timeouts[0] <= 0.05
    assert {who for _, who in out} == {"c0", "c1"}  # back after its restart, it works again


def test_every_collector_dead_raises():
    backend = DeferredBackend(restartable=False)
    collectors = _collectors(backend, (1,))
    with pytest.raises(RuntimeError, match="every collector died .*collector_max_restarts.*rerun the same command"):
        Scheduler(backend, collectors, max_in_flight=1).map([Request("work", (k,)) for k in range(3)])


def test_broadcast_restarts_a_collector_found_dead_between_phases_and_calls_it_again():
    backend = DeferredBackend()
    collectors = _collectors(backend, (), ())
    collectors[1].target.dead = True  # its node died while the learner trained
    restarts = []
    sched = Scheduler(backend, collectors, on_restart=restarts.append)
    assert sched.broadcast("work", 7) == {0: (7, "c0"), 1: (7, "c1")}
    assert restarts == [1] and sched.alive == {0, 1}


def test_broadcast_drops_a_collector_that_cannot_come_back_and_skips_it_afterwards():
    backend = DeferredBackend(restartable=False)
    collectors = _collectors(backend, (1,), ())
    sched = Scheduler(backend, collectors)
    assert sched.broadcast("work", 1) == {1: (1, "c1")}
    assert sched.alive == {1}
    assert sched.broadcast("work", 2) == {1: (2, "c1")} and collectors[0].target.calls == 1  # not called again
    collectors[1].target.dead = True
    with pytest.raises(RuntimeError, match="every collector died .*while installing work"):
        sched.broadcast("work", 3)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="max_in_flight=3"):
        Scheduler(LocalBackend(), _collectors(LocalBackend(), ()), max_in_flight=3)
    with pytest.raises(ValueError, match="at least one collector"):
        Scheduler(LocalBackend(), [])


# ------------------------------------------------------------------------------------------- collection
class FakeWriter:
    """Budget of ``budget`` expert actions; every takeover episode brings 4."""

    def __init__(self, budget):
        self.budget, self.retained, self.commits, self.calls = budget, 0, [], []

    def ledger(self, round):
        return {"retained": self.retained, "is_full": self.retained >= self.budget}

    def commit(self, episodes):
        self.calls.append(len(episodes))
        for ep in episodes:
            self.commits.append(ep.seq)
            self.retained = min(self.budget, self.retained + 4)
        return [{}] * len(episodes)


class FakeCollector:
    """Every episode takes over, unless the server closed the round (then it does not run)."""

    def __init__(self, server):
        self.server, self.seqs = server, []

    def run_episode(self, round, seq):
        if server_closed(self.server):
            return CollectedEpisode(episode=None, feedback=None, env_steps=0)
        self.seqs.append(seq)
        # what collect_round and FakeWriter read of an Episode
        episode = SimpleNamespace(
            seq=seq, takeover_step=3, success=True
        )  # what collect_round and FakeWriter read of an Episode
        return CollectedEpisode(episode=episode, feedback=None, env_steps=10)


def server_closed(server):
    return server["closed"]


def test_collection_stops_at_the_budget_closes_the_round_once_and_continues_seqs():
    backend = LocalBackend()
    server = {"closed": False}
    collectors = [Handle(backend, FakeCollector(server), f"c{i}") for i in range(2)]
    writer = Handle(backend, FakeWriter(budget=10), "writer")
    closes = []

    def close():
        closes.append(1)
        server["closed"] = True

    stats = collect_round(Scheduler(backend, collectors), writer, round=0, start_seq=[5, 0], on_full=close)
    assert closes == [1] and writer.target.retained == 10
    assert collectors[0].target.seqs[:2] == [5, 6] and collectors[1].target.seqs[:2] == [0, 1]
    # Local calls run at submission. Two per collector first (c0: 5, 6; c1: 0, 1); handling 5 and 6 (4 and 8
    # retained) tops c0 up with 7 and 8; handling c1's 0 fills the budget (12 -> 10): the round closes and nothing more
    # is submitted; 1, 7 and 8 had already run (late in-flight episodes, waste for a real writer).
    assert writer.target.commits == [5, 6, 0, 1, 7, 8]
    assert stats.episodes == 6 and stats.takeovers == 6 and stats.skipped == 0
    assert collectors[0].target.seqs == [5, 6, 7, 8] and collectors[1].target.seqs == [0, 1]


def test_group_commit_commits_what_finished_together_in_one_call_with_the_same_bookkeeping():
    """Deferred backend (random completion order), three collectors: groups of finished episodes, one call each."""
    backend = DeferredBackend(seed=3)
    server = {"closed": False}
    collectors = [Handle(backend, FakeCollector(server), f"c{i}") for i in range(3)]
    writer = Handle(backend, FakeWriter(budget=40), "writer")
    seen, closes = [], []

    def close():
        closes.append(1)
        server["closed"] = True

    def report(result, ledger):
        seen.append((result.episode.seq, ledger["retained"]))

    stats = collect_round(
        Scheduler(backend, collectors), writer, round=0, on_full=close, group_commit=True, on_result=report
    )
    calls = writer.target.calls
    assert max(calls) > 1 and sum(calls) == len(writer.target.commits) == stats.takeovers  # grouped, each once
    assert writer.target.retained == 40 and closes == [1]
    assert len(seen) == stats.takeovers  # every episode reported once, with the ledger after its group
    assert [r for _, r in seen] == sorted(r for _, r in seen)


def test_a_round_ends_short_at_max_episodes_counted_over_the_whole_round():
    backend = LocalBackend()
    server = {"closed": False}
    collectors = [Handle(backend, FakeCollector(server), "c0")]
    writer = Handle(backend, FakeWriter(budget=1000), "writer")
    stats = collect_round(Scheduler(backend, collectors), writer, round=0, max_episodes=3)
    assert not stats.filled and stats.episodes == 3 and writer.target.retained == 12
    resumed = collect_round(Scheduler(backend, collectors), writer, round=0, max_episodes=5, start_seq=[3])
    assert resumed.episodes == 2 and collectors[0].target.seqs == [0, 1, 2, 3, 4]  # 3 before the resume + 2
    with pytest.raises(ValueError, match="max_episodes=0"):
        collect_round(Scheduler(backend, collectors), writer, round=0, max_episodes=0)


def test_a_round_stops_when_stop_says_so_closes_once_and_ends_short():
    """stop() (an expert pool's time budget spent) is asked after every finished episode; the round closes once."""
    backend = LocalBackend()
    server = {"closed": False}
    collectors = [Handle(backend, FakeCollector(server), "c0")]
    writer = Handle(backend, FakeWriter(budget=1000), "writer")
    closes, asked = [], []

    def close():
        closes.append(1)
        server["closed"] = True

    def stop():
        asked.append(writer.target.retained)
        return writer.target.retained >= 12  # after the third episode

    stats = collect_round(Scheduler(backend, collectors), writer, round=0, on_full=close, stop=stop)
    assert stats.stopped and not stats.filled and closes == [1]
    # local calls run at submission: two in flight, so episode 3 had started when the third answer said stop; it
    # finished (and was committed: the writer's budget is not full), and nothing more ran
    assert collectors[0].target.seqs == [0, 1, 2, 3] and writer.target.retained == 16
    assert asked == [4, 8, 12]  # asked after each finished episode until it said stop, never after


def test_an_episode_given_up_before_its_first_step_counts_as_an_episode_not_as_skipped():
    class GivesUp(FakeCollector):
        def run_episode(self, round, seq):
            if seq % 2:  # the gate fired at step 0 and no pool expert came
                return CollectedEpisode(episode=None, feedback=None, env_steps=0, wait_s=0.5, gave_up=True)
            return super().run_episode(round, seq)

    backend = LocalBackend()
    collectors = [Handle(backend, GivesUp({"closed": False}), "c0")]
    writer = Handle(backend, FakeWriter(budget=1000), "writer")
    stats = collect_round(Scheduler(backend, collectors), writer, round=0, max_episodes=4)
    assert stats.episodes == 4 and stats.gave_up == 2 and stats.skipped == 0 and stats.takeovers == 2
    assert stats.wait_s == pytest.approx(1.0) and writer.target.commits == [0, 2]


def test_episodes_with_a_non_finite_value_are_counted_by_what_it_was():
    class Flaky(FakeCollector):
        def run_episode(self, round, seq):
            return replace(super().run_episode(round, seq), nonfinite={0: "policy", 2: "observation"}.get(seq))

    backend = LocalBackend()
    collectors = [Handle(backend, Flaky({"closed": False}), "c0")]
    writer = Handle(backend, FakeWriter(budget=1000), "writer")
    stats = collect_round(Scheduler(backend, collectors), writer, round=0, max_episodes=4)
    assert stats.nonfinite == {"policy": 1, "observation": 1} and stats.episodes == 4


def test_a_seed_the_simulator_always_crashes_on_is_skipped_with_its_reason():
    class Crashy(FakeCollector):
        def run_episode(self, round, seq):
            if seq == 1:
                errors = ("RuntimeError: boom", "RuntimeError: boom")
                return CollectedEpisode(episode=None, feedback=None, env_steps=0, errors=errors, skipped_seed=1234)
            return replace(super().run_episode(round, seq), errors=("RuntimeError: once",) if seq == 2 else ())

    backend = LocalBackend()
    collectors = [Handle(backend, Crashy({"closed": False}), "c0")]
    writer = Handle(backend, FakeWriter(budget=1000), "writer")
    stats = collect_round(Scheduler(backend, collectors), writer, round=0, max_episodes=4)
    assert stats.skipped_seeds == [{"seed": 1234, "actor": 0, "reason": "RuntimeError: boom"}]
    assert stats.sim_errors == 3 and stats.episodes == 3 and stats.skipped == 0
