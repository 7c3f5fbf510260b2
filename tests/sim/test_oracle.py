"""Oracle success per variant and condition, and fresh takeover after random actions (few seeds; the 50-seed
table comes from `tdagger oracle --all --episodes 50`)."""

import numpy as np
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


def test_noisy_demos_execute_perturbed_actions_and_record_the_oracles_clean_ones(env_cache):
    from tdagger_dist.sim.factory import run_oracle_episode
    from tdagger_dist.sim.oracle import make_oracle

    env = env_cache("PickCube-Goal", "id")
    clean = run_oracle_episode(env, 3)
    noisy = run_oracle_episode(env, 3, action_noise=0.2)
    assert clean.success and noisy.success  # the closed-loop oracle corrects the drift
    assert not np.allclose(noisy.obs[1], clean.obs[1])  # the executed action was not the recorded one
    # each recorded action is what a fresh oracle asks for in the recorded state's episode, replayed noisily
    env.reset(3)
    oracle = make_oracle(env.spec.family, env.raw)
    rng = np.random.default_rng(3)
    for t in range(5):
        action = oracle.act()
        np.testing.assert_allclose(action, noisy.action[t], atol=1e-6)
        executed = action.copy()
        executed[:-1] = np.clip(executed[:-1] + rng.normal(0.0, 0.2, executed.shape[0] - 1), -1, 1)
        env.step(executed)
    with pytest.raises(ValueError, match=r"action_noise=-0.1 must be >= 0"):
        run_oracle_episode(env, 3, action_noise=-0.1)


@pytest.mark.parametrize(("task", "objects"), [("PickCube-Goal", ["cube"]), ("StackCube-Green", ["cubeA", "cubeB"])])
def test_object_position_columns_are_where_the_flat_state_holds_the_objects_positions(task, objects, env_cache):
    from tdagger_dist.sim.factory import object_position_columns

    cols = object_position_columns(task)
    env = env_cache(task, "id")
    env.reset(11)
    state = env.flat_state()
    expected = np.concatenate([getattr(env.raw, o).pose.p.numpy().reshape(3) for o in objects])
    np.testing.assert_allclose(state[cols], expected, atol=1e-6)  # the goal marker (PickCube) is not among them
