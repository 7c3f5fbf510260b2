"""A campaign whose takeovers go through an expert pool (``experts:``): fewer experts than robots, budget exact."""

import pytest
from cli_helpers import TINY, run_campaign

from tdagger_dist.campaign.config import load_config
from tdagger_dist.campaign.verify import verify_run_dir
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

pytestmark = pytest.mark.slow

POOL = ["demos.episodes=20", "evaluation.episodes=2", "resources.backend=local", "resources.collectors=2", "rounds=1",
        "collection.budget=40", "experts.kind=oracle", "experts.count=1", "experts.rate_hz=100"]  # fmt: skip


def test_a_pool_of_one_oracle_serves_two_collectors_to_an_exact_budget(tmp_path, adopt_tiny_base):
    run_dir = tmp_path / "run"
    adopt_tiny_base(run_dir)
    done = run_campaign(run_dir, list(POOL), tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    run = RunDir(run_dir)
    collect = run.done("collect", 0)
    budget = load_config(TINY, POOL).collection.budget
    with EpisodeStore.open(run.store) as store:
        corrections = [store.episode(int(i)) for i in store.episode_indices(source=["correction"], round=0)]
        ledger = store.ledger(0)
    assert ledger.retained == budget == sum(e.n_expert_actions for e in corrections) and ledger.is_full
    # every suffix was driven by the pool's one oracle, from the takeover step on
    assert corrections and all(e.experts == ((e.takeover_step, "oracle", "oracle-0"),) for e in corrections)
    assert not any(e.human_mask.any() for e in corrections)
    figures = collect["experts"]
    assert figures["interventions"] == collect["takeovers"] >= len(corrections)
    assert figures["experts"] == 1 and 0 < figures["utilization"] <= 1
    assert figures["expert_busy_s"] > 0 and figures["rohe_per_min"] >= 0
    assert verify_run_dir(run_dir).ok


def test_on_ray_two_robots_share_one_paced_oracle_and_wait_for_it(tmp_path, adopt_tiny_base):
    run_dir = tmp_path / "run"
    adopt_tiny_base(run_dir)
    over = [o for o in POOL if not o.startswith(("resources.backend", "experts.rate_hz"))]
    over += ["resources.backend=ray", "experts.rate_hz=10", "experts.allocation=priority"]
    done = run_campaign(run_dir, list(over), tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    run = RunDir(run_dir)
    collect = run.done("collect", 0)
    with EpisodeStore.open(run.store) as store:
        ledger = store.ledger(0)
        corrections = [store.episode(int(i)) for i in store.episode_indices(source=["correction"], round=0)]
    assert ledger.retained == load_config(TINY, over).collection.budget and ledger.is_full
    assert all(e.experts[0][1:] == ("oracle", "oracle-0") for e in corrections)
    figures = collect["experts"]
    # one expert for two robots at 10 Hz: someone waited, the expert was busy most of the phase
    assert figures["wait_s_max"] > 0 and figures["queue_max"] >= 1 and figures["robot_wait_s"] > 0
    assert 0.3 < figures["utilization"] <= 1
    assert collect["lost"] == 0 and verify_run_dir(run_dir).ok


def test_an_expert_time_budget_ends_the_round_short_with_the_ledger_exact(tmp_path, adopt_tiny_base):
    """experts.time_budget_s: the round ends once the pool's experts were busy that long, B not reached."""
    run_dir = tmp_path / "run"
    adopt_tiny_base(run_dir)
    over = [o for o in POOL if not o.startswith("collection.budget")]
    over += ["collection.budget=100000", "experts.time_budget_s=0.5"]
    done = run_campaign(run_dir, list(over), tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "the expert-time budget was spent" in " ".join(done.stdout.split())  # the console wraps lines
    run = RunDir(run_dir)
    collect = run.done("collect", 0)
    assert collect["stopped_by_expert_time"] and not collect["filled"]
    with EpisodeStore.open(run.store) as store:
        corrections = [store.episode(int(i)) for i in store.episode_indices(source=["correction"], round=0)]
        ledger = store.ledger(0)
    assert corrections and ledger.retained == sum(e.n_expert_actions for e in corrections) < 100000
    figures = collect["experts"]
    # spent, and overshot by at most the suffix in progress (one expert; a suffix is <= the horizon at 100 Hz)
    horizon = load_config(TINY, over).task_spec.horizon
    assert 0.5 <= figures["expert_busy_s"] <= 0.5 + horizon / 100 + 0.5
    assert figures["closed"] == 1.0 and figures["time_budget_s"] == 0.5
    assert collect["episodes"] >= collect["takeovers"] + figures["gave_up"]  # robots that asked too late gave up
    assert run.done("evaluate", 0) is not None and verify_run_dir(run_dir).ok
