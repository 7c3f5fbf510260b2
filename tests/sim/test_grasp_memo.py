"""The per-state memo of ``agent.is_grasping``: identical episodes, far fewer contact queries."""

import numpy as np
import pytest

from tdagger_dist.sim.factory import make_env, run_oracle_episode


def _counting(env):
    """Replace the env's grasp query by the unmemoised one, counting its calls; returns the counter."""
    agent = env.raw.agent
    original, calls = type(agent).is_grasping, [0]

    def query(obj, min_force=0.5, max_angle=85):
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


def test_after_a_reset_or_a_restore_the_memo_answers_what_the_query_does():
    """Contact forces are those of the last physics step (stale after a reset or a restore, in ManiSkill too):
    the memo must agree with the unmemoised query in every such state, not keep the value of the state before."""
    env = make_env("PickCube-Goal", "id")
    agent, cube = env.raw.agent, env.raw.cube

    def agree() -> bool:
        memo, query = bool(agent.is_grasping(cube)[0]), bool(type(agent).is_grasping(agent, cube)[0])
        assert memo == query
        return memo

    env.reset(3)
    start = env.snapshot()
    assert run_oracle_episode(env, 3).success and agree()  # holding the cube at the goal
    env.restore(start)
    agree()
    env.step(np.zeros(env.act_dim, dtype=np.float32))
    agree()
    env.reset(4)
    agree()
    env.close()
