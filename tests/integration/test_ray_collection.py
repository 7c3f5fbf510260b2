"""Ray end to end: collectors, threshold server and store writer as actors, budgeted collection.

The policy is untrained (seeded random weights) and the gate is fitted on its bridge features of a few ID demos with
gamma at their median score, so takeovers happen at varied steps; what is checked is the system's bookkeeping.
"""

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from tdagger_dist.actors.collector import Collector  # noqa: E402
from tdagger_dist.actors.factory import (  # noqa: E402
    collector_actor,
    server_name,
    store_writer_actor,
    threshold_server_actor,
)
from tdagger_dist.actors.store_writer import StoreWriter  # noqa: E402
from tdagger_dist.actors.threshold_server import ThresholdServer, read_log, replay  # noqa: E402
from tdagger_dist.campaign.collect import collect_distributed  # noqa: E402
from tdagger_dist.campaign.sequential import collect_corrections  # noqa: E402
from tdagger_dist.core import BridgePCA, FeedbackGuidedThresholdAdaptation  # noqa: E402
from tdagger_dist.core.seeds import episode_seed  # noqa: E402
from tdagger_dist.policy import (  # noqa: E402
    Normalizer,
    PolicyConfig,
    PolicyRunner,
    load_weights_numpy,
    make_policy,
    weights_to_numpy,
)
from tdagger_dist.sim import get_task  # noqa: E402
from tdagger_dist.sim.demos import collect_oracle_demos  # noqa: E402
from tdagger_dist.sim.factory import task_dims  # noqa: E402
from tdagger_dist.storage import EpisodeStore  # noqa: E402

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
    policy_msg = (0, weights_to_numpy(policy), config.model_dump(mode="json"), normalizer.state_dict())
    return dims, policy_msg, scores_gate.state_dict(), gamma


def _kwargs(actor_id):
    return {
        "task": TASK,
        "condition": "ood",
        "actor_id": actor_id,
        "incarnation": 0,
        "campaign_id": "it",
        "campaign_seed": SEED,
    }


def _ray_system(tmp_path, setup, n, budget=BUDGET):
    """Threshold server (gamma_B set), store writer (budget set) and ``n`` collectors holding the policy and gate."""
    dims, policy_msg, gate_state, gamma = setup
    server = threshold_server_actor(str(tmp_path / "ray_run"), beta=BETA)
    writer = store_writer_actor(str(tmp_path / "ray_store"), dims=dims)
    ray.get([server.reset.remote(TASK, gamma, round=0), writer.set_round_budget.remote(0, budget, "truncate")])
    collectors = [collector_actor(server_name(str(tmp_path / "ray_run")), **_kwargs(i)) for i in range(n)]
    ray.get([c.set_policy.remote(*policy_msg) for c in collectors])
    ray.get([c.set_gate.remote(gate_state) for c in collectors])
    return server, writer, collectors


def test_two_collectors_fill_the_budget_exactly(ray_cluster, setup, tmp_path):
    server, writer, collectors = _ray_system(tmp_path, setup, 2)
    stats = collect_distributed(collectors, writer, round=0)
    ledger = ray.get(writer.ledger.remote(0))
    ray.get(writer.close.remote())
    assert ledger["retained"] == BUDGET and ledger["is_full"]
    with EpisodeStore.open(tmp_path / "ray_store") as store:
        keys = [(r["actor_id"], r["incarnation"], r["episode_seq"]) for r in store.records()]
        assert len(keys) == len(set(keys)) == stats.takeovers  # every episode id once
        assert {k[0] for k in keys} == {0, 1}  # both collectors contributed
        assert store.ledger(0).retained == sum(store.episode(i).n_expert_actions for i in range(store.n_episodes))
    log = read_log(tmp_path / "ray_run" / "threshold_log.jsonl")
    final = ray.get(server.get.remote(TASK))
    assert replay(log, beta=BETA)[TASK] == final.gamma
    assert len(log) - 1 == stats.takeovers  # one reset, then one feedback per completed intervention


def test_one_collector_equals_the_in_process_loop(ray_cluster, setup, tmp_path):
    """Sequential equivalence: the Ray system with one collector == the same classes called in a plain loop."""
    dims, policy_msg, gate_state, gamma = setup
    # distributed
    _, writer, collectors = _ray_system(tmp_path, setup, 1)
    collect_distributed(collectors, writer, round=0, max_in_flight=2)
    ray.get(writer.close.remote())
    # in-process: Algorithm 1's loop, one episode after the other
    local_server = ThresholdServer(tmp_path / "local_run", beta=BETA)
    local_server.reset(TASK, gamma, round=0)
    local_writer = StoreWriter(tmp_path / "local_store", dims=dims)
    local_writer.set_round_budget(0, BUDGET, "truncate")
    local = Collector(threshold_client=local_server, **_kwargs(0))
    local.set_policy(*policy_msg)
    local.set_gate(gate_state)
    seq = 0
    while not local_writer.ledger(0)["is_full"]:
        result = local.run_episode(0, seq)
        assert result.episode.seed == episode_seed(SEED, 0, 0, seq)
        if result.episode.takeover_step is not None:
            local_writer.commit([result.episode])
        seq += 1
    local_writer.close()

    ray_log = read_log(tmp_path / "ray_run" / "threshold_log.jsonl")
    local_log = read_log(tmp_path / "local_run" / "threshold_log.jsonl")
    # the Ray run may have one extra in-flight episode after the budget filled; the common prefix must match
    assert len(ray_log) >= len(local_log)
    assert ray_log[: len(local_log)] == local_log
    with EpisodeStore.open(tmp_path / "ray_store") as a, EpisodeStore.open(tmp_path / "local_store") as b:
        assert a.n_episodes == b.n_episodes >= 1  # a late in-flight episode is rejected, never stored
        for i in range(b.n_episodes):
            assert a.episode(i).equals(b.episode(i)), f"episode {i} differs"
        assert a.ledger(0).retained == b.ledger(0).retained == BUDGET


def test_one_collector_equals_the_reference_algorithm_1(ray_cluster, setup, tmp_path):
    """Sequential equivalence against the independent in-process Algorithm 1 (``campaign.sequential``).

    Same seeds ``(campaign_seed, round, actor 0, k)``, same gamma_B and beta: the gamma sequence and every committed
    episode (data, ids, threshold stamps) must be identical.
    """
    dims, policy_msg, gate_state, gamma = setup
    _, writer, collectors = _ray_system(tmp_path, setup, 1)
    collect_distributed(collectors, writer, round=0, max_in_flight=2)
    ray.get(writer.close.remote())

    version, weights, config, normalizer = policy_msg
    policy = make_policy("vla_flow", PolicyConfig.model_validate(config))
    load_weights_numpy(policy, weights)
    runner = PolicyRunner(policy.eval(), Normalizer.from_state_dict(normalizer), get_task(TASK).instruction)
    fta = FeedbackGuidedThresholdAdaptation(gamma, beta=BETA)
    with EpisodeStore.create(tmp_path / "ref_store", **dims) as ref:
        ref.set_round_budget(0, BUDGET, "truncate")
        log = collect_corrections(
            runner,
            BridgePCA.from_state_dict(gate_state),
            fta,
            ref,
            task=TASK,
            round=0,
            campaign_id="it",
            policy_version=version,
            seed=lambda k: episode_seed(SEED, 0, 0, k),
        )
    ray_log = read_log(tmp_path / "ray_run" / "threshold_log.jsonl")
    ray_gammas = [e["gamma_after"] for e in ray_log]
    assert ray_gammas[: len(log.gammas)] == log.gammas  # bit-identical gamma sequence (Ray may have a late extra)
    with EpisodeStore.open(tmp_path / "ray_store") as a, EpisodeStore.open(tmp_path / "ref_store") as b:
        assert a.n_episodes == b.n_episodes >= 2
        for i in range(b.n_episodes):
            assert a.episode(i).equals(b.episode(i)), f"episode {i} differs from the reference loop"


def test_a_killed_collector_restarts_as_a_new_incarnation_and_the_budget_stays_exact(ray_cluster, setup, tmp_path):
    """Kill collector 1 after the first result: Ray restarts it, its state is reinstalled, B is still met exactly.

    The budget is larger than elsewhere so that collection is still going when the restarted collector is back.
    """
    dims, policy_msg, gate_state, gamma = setup
    _, writer, collectors = _ray_system(tmp_path, setup, 2, budget=4 * BUDGET)
    killed, restarted = [], []

    def kill_once(result, ledger):
        if not killed:
            killed.append(result.episode.episode_id.key)
            ray.kill(collectors[1], no_restart=False)

    def reinstall(i):
        restarted.append(i)
        c = collectors[i]
        ray.get([c.set_incarnation.remote(1), c.set_policy.remote(*policy_msg), c.set_gate.remote(gate_state)])

    stats = collect_distributed(collectors, writer, round=0, on_result=kill_once, on_restart=reinstall)
    ledger = ray.get(writer.ledger.remote(0))
    ray.get(writer.close.remote())
    assert restarted == [1] and stats.lost >= 1  # the in-flight episodes of the killed incarnation are lost
    assert ledger["retained"] == 4 * BUDGET and ledger["is_full"]
    with EpisodeStore.open(tmp_path / "ray_store") as store:
        keys = [r["key"] for r in store.records()]
        assert len(keys) == len(set(keys))
        assert any(r["actor_id"] == 1 and r["incarnation"] == 1 for r in store.records())  # it came back and worked
        assert store.ledger(0).retained == sum(store.episode(i).n_expert_actions for i in range(store.n_episodes))
