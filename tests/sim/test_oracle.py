"""Oracle success per variant and condition, and fresh takeover after random actions (few seeds; the 50-seed
table comes from `tdagger oracle --all --episodes 50`)."""

import pytest

from tdagger_dist.sim import task_names
from tdagger_dist.sim.factory import run_oracle_episode

SEEDS = range(1000, 1004)  # held out from the seeds other tests use


#: The fast tier's variants (one per family, a static and a stage-triggered shift); the rest run in `make test-all`.
FAST = ("PickCube-Goal", "StackCube-Green-Late")


def _tasks() -> list:
    return [pytest.param(t, marks=() if t in FAST else pytest.mark.slow) for t in task_names()]


@pytest.mark.parametrize("task", _tasks())
@pytest.mark.parametrize("condition", ["id", "ood"])
def test_oracle_solves_every_variant(task, condition, env_cache):
    env = env_cache(task, condition)
    results = [run_oracle_episode(env, seed) for seed in SEEDS]
    assert all(r.success for r in results), [(s, r.length, r.phase[-1]) for s, r in zip(SEEDS, results, strict=True)]
    assert all(r.length < env.horizon // 2 for r in results)


@pytest.mark.parametrize("task", _tasks())
def test_fresh_oracle_takes_over_after_ten_random_actions(task, env_cache):
    outcomes = []
    for condition in ("id", "ood"):
        env = env_cache(task, condition)
        outcomes += [run_oracle_episode(env, seed, random_prefix=10).success for seed in range(2000, 2003)]
    assert sum(outcomes) >= 5, f"{task}: {sum(outcomes)}/6 after 10 random actions"
