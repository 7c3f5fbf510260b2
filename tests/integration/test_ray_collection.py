"""Ray end to end: collectors, threshold server and store writer as Ray actors behind the backend's handles.

The policy is untrained (seeded random weights) and the gate is fitted on its bridge features of a few ID demos with
gamma at their median score, so takeovers happen at varied steps; what is checked is the system's bookkeeping.
"""

from dataclasses import replace

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from tdagger_dist.actors.backend import LocalBackend  # noqa: E402
from tdagger_dist.actors.collector import Collector, CollectorSpec  # noqa: E402
from tdagger_dist.actors.ray_backend import RayBackend  # noqa: E402
from tdagger_dist.actors.store_writer import StoreWriter  # noqa: E402
from tdagger_dist.actors.threshold_server import ThresholdServer, read_log, replay  # noqa: E402
from tdagger_dist.campaign.collect import collect_round  # noqa: E402
from tdagger_dist.campaign.scheduler import Scheduler  # noqa: E402
from tdagger_dist.core import BridgePCA  # noqa: E402
from tdagger_dist.core.seeds import episode_seed  # noqa: E402
from tdagger_dist.policy import (  # noqa: E402
    Normalizer,
    PolicyConfig,
    PolicyRunner,
    make_policy,
    policy_message,
)
from tdagger_dist.sim import get_task  # noqa: E402
from tdagger_dist.sim.demos import collect_oracle_demos  # noqa: E402
from tdagger_dist.sim.factory import task_dims  # noqa: E402
from tdagger_dist.storage import EpisodeStore  # noqa: E402

pytestmark = pytest.mark.xdist_group("test_ray_collection")  # one xdist worker: module fixtures built once

TASK, BUDGET, BETA, SEED = "PickCube-Goal", 120, 0.2, 7


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def setup():
    import torch

    torch.manual_seed(0)
    dims = task_dims(TASK)
    demos = list(collect_oracle_demos(TASK, "id", 4))
    obs = np.concatenate([d.obs for d in demos])
    config = PolicyConfig(obs_dim=dims["obs_dim"])
    policy = make_policy("vla_flow", config).eval()
    normalizer = Normalizer().fit(obs, np.concatenate([d.action for d in demos]))
    runner = PolicyRunner(policy, normalizer, get_task(TASK).instruction)
    scores_gate = BridgePCA(rank=4).fit(runner.bridge(obs))
    gamma = float(np.median(scores_gate.score_batch(runner.bridge(obs))))
    policy_msg = policy_message(policy, "vla_flow", config, normalizer, 0)
    return dims, policy_msg, scores_gate.state_dict(), gamma


def _system(backend, tmp_path, setup, n, budget=BUDGET, name="ray", max_restarts=2):
    """Threshold server (gamma_B set), store writer (budget set) and ``n`` collectors holding the policy and gate."""
    dims, policy_msg, gate_state, gamma = setup
    server = backend.spawn(ThresholdServer, str(tmp_path / f"{name}_run"), label="threshold_server", beta=BETA)
    writer = backend.spawn(StoreWriter, str(tmp_path / f"{name}_store"), label="store_writer", dims=dims)
    server.call("reset", TASK, gamma, round=0)
    writer.call("set_round_budget", 0, budget, "truncate")
    spec, client = CollectorSpec(TASK, "ood", "it", SEED), backend.threshold_client(server)
    options = replace(Collector.actor_options, max_restarts=max_restarts)
    collectors = [
        backend.spawn(Collector, spec, label=f"collector {i}", options=options, actor_id=i, incarnation=0,
                      threshold_client=client)
        for i in range(n)
    ]  # fmt: skip
    for c in collectors:
        c.call("set_state", {"policy": policy_msg, "gate": gate_state})
    return server, writer, collectors


def test_a_collector_called_before_its_state_is_installed_is_lost_not_failed(ray_cluster, tmp_path):
    """As a restarted collector that takes a request before the scheduler reinstalls it: the request runs again."""
    from tdagger_dist.actors.backend import ActorLost, NotInstalled

    backend = RayBackend()
    server = backend.spawn(ThresholdServer, str(tmp_path / "run"), label="threshold_server", beta=BETA)
    spec = CollectorSpec(TASK, "ood", "it", SEED)
    bare = backend.spawn(Collector, spec, label="collector 0", actor_id=0, incarnation=1,
                         threshold_client=backend.threshold_client(server))  # fmt: skip
    with pytest.raises(ActorLost, match="NotInstalled: collector 0: set_state with a policy and a gate"):
        backend.get(bare.submit("run_episode", 0, 0))
    local = LocalBackend()  # in one process nothing restarts: not installed is the call's own error, a bug
    lserver = local.spawn(ThresholdServer, str(tmp_path / "local_run"), label="threshold_server", beta=BETA)
    one = local.spawn(Collector, spec, label="collector 0", actor_id=0, incarnation=0,
                      threshold_client=local.threshold_client(lserver))  # fmt: skip
    with pytest.raises(NotInstalled, match="set_state with a policy and a gate before run_episode"):
        one.call("run_episode", 0, 0)


def test_two_collectors_fill_the_budget_exactly(ray_cluster, setup, tmp_path):
    backend = RayBackend()
    server, writer, collectors = _system(backend, tmp_path, setup, 2)
    stats = collect_round(Scheduler(backend, collectors), writer, round=0)
    ledger = writer.call("ledger", 0)
    writer.call("close")
    assert ledger["retained"] == BUDGET and ledger["is_full"]
    with EpisodeStore.open(tmp_path / "ray_store") as store:
        keys = [(r["actor_id"], r["incarnation"], r["episode_seq"]) for r in store.records()]
        assert len(keys) == len(set(keys)) == stats.takeovers  # every episode id once
        assert {k[0] for k in keys} == {0, 1}  # both collectors contributed
        assert store.ledger(0).retained == sum(store.episode(i).n_expert_actions for i in range(store.n_episodes))
    log = read_log(tmp_path / "ray_run" / "threshold_log.jsonl")
    final = server.call("get", TASK)
    assert replay(log, beta=BETA)[TASK] == final.gamma
    assert len(log) - 1 == stats.takeovers  # one reset, then one feedback per completed intervention


@pytest.mark.slow
def test_one_collector_equals_the_local_backend(ray_cluster, setup, tmp_path):
    """Sequential equivalence: the Ray system with one collector == the same classes in-process (local backend)."""
    runs = {}
    for name, backend in (("ray", RayBackend()), ("local", LocalBackend())):
        _, writer, collectors = _system(backend, tmp_path, setup, 1, name=name)
        runs[name] = collect_round(Scheduler(backend, collectors, max_in_flight=2), writer, round=0)
        writer.call("close")
    ray_log = read_log(tmp_path / "ray_run" / "threshold_log.jsonl")
    local_log = read_log(tmp_path / "local_run" / "threshold_log.jsonl")
    # Both run the in-flight episode queued when the budget filled, unless (rarely, under Ray) the round was closed
    # before it started: the common prefix must match exactly.
    n = min(len(ray_log), len(local_log))
    assert n >= 2 and ray_log[:n] == local_log[:n]
    with EpisodeStore.open(tmp_path / "ray_store") as a, EpisodeStore.open(tmp_path / "local_store") as b:
        assert a.n_episodes == b.n_episodes >= 1  # a late in-flight episode is rejected, never stored
        for i in range(b.n_episodes):
            assert a.episode(i).equals(b.episode(i)), f"episode {i} differs"
            assert b.episode(i).seed == episode_seed(SEED, 0, 0, b.episode(i).episode_id.episode_seq)
        assert a.ledger(0).retained == b.ledger(0).retained == BUDGET


@pytest.mark.slow
def test_a_killed_collector_restarts_as_a_new_incarnation_and_the_budget_stays_exact(ray_cluster, setup, tmp_path):
    """Kill collector 1 after the first result: Ray restarts it, its state is reinstalled, B is still met exactly.

    The budget is larger than elsewhere so that collection is still going when the restarted collector is back.
    """
    dims, policy_msg, gate_state, gamma = setup
    backend = RayBackend()
    _, writer, collectors = _system(backend, tmp_path, setup, 2, budget=4 * BUDGET)
    killed, restarted = [], []

    def kill_once(result, ledger):
        if not killed:
            killed.append(result.episode.episode_id.key)
            ray.kill(collectors[1].target, no_restart=False)

    def reinstall(i):
        restarted.append(i)
        collectors[i].call("set_state", {"incarnation": 1, "policy": policy_msg, "gate": gate_state})

    scheduler = Scheduler(backend, collectors, on_restart=reinstall)
    stats = collect_round(scheduler, writer, round=0, on_result=kill_once)
    ledger = writer.call("ledger", 0)
    writer.call("close")
    assert restarted == [1] and stats.lost >= 1  # the in-flight episodes of the killed incarnation are lost
    assert ledger["retained"] == 4 * BUDGET and ledger["is_full"]
    with EpisodeStore.open(tmp_path / "ray_store") as store:
        keys = [r["key"] for r in store.records()]
        assert len(keys) == len(set(keys))
        assert any(r["actor_id"] == 1 and r["incarnation"] == 1 for r in store.records())  # it came back and worked
        assert store.ledger(0).retained == sum(store.episode(i).n_expert_actions for i in range(store.n_episodes))


@pytest.mark.slow
def test_a_collector_out_of_restarts_is_dropped_the_round_fills_and_with_none_left_one_clear_error(
    ray_cluster, setup, tmp_path
):
    """No restarts: collector 1 killed after the first result, the round fills with collector 0 alone; then
    collector 0 dies too and the next phase stops with one error that says what happened and what to do."""
    from tdagger_dist.campaign.scheduler import Request

    backend = RayBackend()
    _, writer, collectors = _system(backend, tmp_path, setup, 2, budget=2 * BUDGET, max_restarts=0)
    killed = []

    def kill_once(result, ledger):
        if not killed:
            killed.append(result.episode.episode_id.key)
            ray.kill(collectors[1].target, no_restart=False)  # a crash: Ray would restart it, but may not

    scheduler = Scheduler(backend, collectors, restart_timeout_s=60)
    collect_round(scheduler, writer, round=0, on_result=kill_once)
    ledger = writer.call("ledger", 0)
    assert scheduler.alive == {0} and ledger["retained"] == 2 * BUDGET and ledger["is_full"]
    ray.kill(collectors[0].target, no_restart=False)
    with pytest.raises(RuntimeError, match="every collector died .*rerun the same command to resume"):
        scheduler.map([Request("dims") for _ in range(3)])
    writer.call("close")


@pytest.mark.slow
def test_a_call_past_its_timeout_names_what_it_waited_for_and_a_hung_collector_is_restarted(ray_cluster, tmp_path):
    from tdagger_dist.actors.backend import Handle, WaitTimeout
    from tdagger_dist.campaign.scheduler import Request

    class Sleeper:  # defined here: Ray pickles it by value
        """A collector stand-in whose first call on a path hangs (a simulator that never returns)."""

        def ready(self):
            return True

        def step(self, path):
            import os
            import time

            if not os.path.exists(path):
                open(path, "w").close()
                time.sleep(600)
            return "done"

    backend = RayBackend()
    actor = ray.remote(num_cpus=0, max_restarts=1)(Sleeper).remote()
    hung = Handle(backend, actor, "collector 0", timeout_s=1.0)
    with pytest.raises(WaitTimeout, match=r"collector 0\.step did not answer within 1 s"):
        hung.call("step", str(tmp_path / "first"))
    restarts = []
    scheduler = Scheduler(backend, [hung], on_restart=restarts.append, request_timeout_s=2.0, restart_timeout_s=60)
    # the first call is still hanging on the actor's only thread; the scheduler's request waits behind it, is taken
    # for hung after 2 s, the actor is killed and restarted, and the request runs again on the new incarnation
    assert scheduler.map([Request("step", (str(tmp_path / "first"),))]) == ["done"]
    assert restarts == [0]
    hanging = hung.submit("step", str(tmp_path / "second"))  # hangs (a new path) on the restarted actor
    done = Handle(backend, ray.remote(num_cpus=0)(Sleeper).remote(), "other").submit("ready")
    ray.get(done)
    assert backend.finished([hanging, done]) == [done]  # without waiting: only what has finished


@pytest.mark.slow
def test_placement_refuses_what_no_node_can_hold_and_pins_the_central_actors_to_the_driver(ray_cluster, tmp_path):
    """resource:NAME needs a node advertising NAME; the learner's CPUs must fit the central node; by default the
    central actors run on the driver's node (one node here, so this is the bookkeeping, not the spread)."""
    backend = RayBackend()
    with pytest.raises(ValueError, match="no live node of the cluster advertises the resource 'tdagger_head'"):
        backend.place(central="resource:tdagger_head")
    with pytest.raises(ValueError, match=r"learner_cpus=8 but the driver's node.* has 2 CPU"):
        backend.place(learner_cpus=8)
    backend.place()
    server = backend.spawn(ThresholdServer, str(tmp_path / "run"), label="threshold_server")
    assert backend.nodes_of([server]) == {"threshold_server": ray.get_runtime_context().get_node_id()}
    backend.stop([server])
