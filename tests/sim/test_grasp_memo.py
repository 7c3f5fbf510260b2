"""The per-state memo of ``agent.is_grasping``: identical episodes, far fewer contact queries."""

import numpy as np
import pytest
import torch

from tdagger_dist.sim.factory import make_env, run_oracle_episode


def _counting(env):
    """Replace the env's grasp query by the unmemoised one, counting its calls; returns the counter."""
    agent = env.raw.agent
    original, calls = type(agent).is_grasping, [0]

    def query(obj, min_force=0.5, max_angle=85):
        if env.raw._after_reset:  # nothing is held before the first step (the reset's own rule, not the memo's)
            return torch.zeros(1, dtype=torch.bool)
        calls[0] += 1
        return original(agent, obj, min_force, max_angle)

    return query, calls


@pytest.mark.parametrize("task", ["PickCube-Goal-Late", "StackCube-Green-Late", "StackPyramid-Blue-Late"])
def test_the_grasp_memo_changes_no_episode_and_saves_most_queries(task):
    memo, plain = make_env(task, "ood"), make_env(task, "ood")
    query, memo_calls = _counting(memo)
    memo.raw.agent.is_grasping = query
    memo.raw._memoise_grasping()  # the memo, over the counting query
    plain.raw.agent.is_grasping, plain_calls = _counting(plain)
    for seed in (5, 6):
        a, b = run_oracle_episode(memo, seed), run_oracle_episode(plain, seed)
        assert a.success and a.phase == b.phase and a.shift_step == b.shift_step
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.action, b.action)
    assert memo.raw.shift_step >= 0  # the stage-triggered move happened (the memo is cleared there too)
    assert memo_calls[0] < 0.6 * plain_calls[0], (memo_calls, plain_calls)
    memo.close()
    plain.close()


def test_an_episode_that_ended_holding_the_cube_leaves_no_grasp_in_the_next_first_observation():
    """Before the fix, a reset after an episode that ended grasping reported ``is_grasped`` = 1 (the contact forces
    of the previous episode's last step): the next episode began from a different observation than a fresh env."""
    env, fresh = make_env("PickCube-Yaw", "id"), make_env("PickCube-Yaw", "id")
    assert run_oracle_episode(env, 6).success
    assert bool(env.raw.agent.is_grasping(env.raw.cube)[0])  # it ends holding the cube at the goal
    assert bool(type(env.raw.agent).is_grasping(env.raw.agent, env.raw.cube)[0])  # the raw query is stale after...
    np.testing.assert_array_equal(env.reset(7), fresh.reset(7))  # ...a reset, but the observation is not
    assert not bool(env.raw.agent.is_grasping(env.raw.cube)[0])
    a = env.step(np.zeros(env.act_dim, dtype=np.float32))[0]
    np.testing.assert_array_equal(a, fresh.step(np.zeros(fresh.act_dim, dtype=np.float32))[0])
    agent = env.raw.agent  # from the first step on, the memo answers what the query does
    assert bool(agent.is_grasping(env.raw.cube)[0]) == bool(type(agent).is_grasping(agent, env.raw.cube)[0])
    env.close()
    fresh.close()


def test_after_a_restore_the_memo_answers_what_the_query_does():
    """Contact forces are those of the last physics step (stale after a restore, in ManiSkill too): the memo must
    agree with the unmemoised query there, not keep the value of the state before."""
    env = make_env("PickCube-Goal", "id")

    def agree() -> bool:
        agent, cube = env.raw.agent, env.raw.cube  # an exact restore rebuilds the scene: a new agent
        memo, query = bool(agent.is_grasping(cube)[0]), bool(type(agent).is_grasping(agent, cube)[0])
        assert memo == query
        return memo

    env.reset(3)
    env.step(np.zeros(env.act_dim, dtype=np.float32))
    start = env.snapshot()
    assert run_oracle_episode(env, 3).success and agree()  # holding the cube at the goal
    env.restore(start)
    agree()
    env.step(np.zeros(env.act_dim, dtype=np.float32))
    agree()
    env.close()
