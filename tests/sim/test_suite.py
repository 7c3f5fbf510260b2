"""The ID->OOD suite: registry, disjoint conditions, stage triggers, determinism and snapshots."""

import math

import numpy as np
import pytest

from tdagger_dist.sim import TASKS, get_task, task_names
from tdagger_dist.sim.factory import make_env, run_oracle_episode
from tdagger_dist.sim.oracle import ORACLES, make_oracle
from tdagger_dist.sim.registry import check_condition

STATIC = [n for n in task_names() if get_task(n).kind == "static"]
TRIGGERED = [n for n in task_names() if get_task(n).kind == "stage_triggered"]


def test_suite_has_the_eleven_variants():
    assert len(task_names()) == 11
    assert len(STATIC) == 8 and len(TRIGGERED) == 3
    for spec in TASKS.values():
        assert spec.instruction and spec.affected_phases and spec.max_episode_steps >= 80
        oracle_phases = ORACLES[spec.family].phases
        assert set(spec.affected_phases) <= set(oracle_phases), spec.name


def test_registry_errors_name_the_choices():
    with pytest.raises(ValueError, match=r"unknown task 'Nope'; choose one of \[.*'StackCube-Red'"):
        get_task("Nope")
    with pytest.raises(ValueError, match=r"condition='test' must be one of \('id', 'ood'\)"):
        check_condition("test")
    with pytest.raises(ValueError, match="no oracle for family 'x'"):
        make_oracle("x", None)


def _objects(env):
    raw = env.raw
    names = [n for n in ("cubeA", "cubeB", "cubeC", "cube", "goal_site") if hasattr(raw, n)]
    return {n: getattr(raw, n).pose for n in names}


def _yaw(q):
    w, z = float(q[0, 0]), float(q[0, 3])
    return 2 * math.atan2(z, w)


def _initial_descriptor(env):
    """Everything a static shift may change: object xy, yaw (mod 90 deg), picked-cube size."""
    out = {}
    for name, pose in _objects(env).items():
        out[f"{name}.x"] = float(pose.p[0, 0])
        out[f"{name}.y"] = float(pose.p[0, 1])
        if name != "goal_site":
            # distance from the nearest cube-symmetric yaw (90 deg period), in [0, 45] deg
            out[f"{name}.yaw"] = abs((_yaw(pose.q) + math.pi / 4) % (math.pi / 2) - math.pi / 4)
    if hasattr(env.raw, "half_a"):
        out["cubeA.half"] = env.raw.half_a
    return out


def _range(samples, key):
    vals = [s[key] for s in samples]
    return min(vals), max(vals)


@pytest.mark.parametrize(
    "task", [pytest.param(t, marks=() if t == "PickCube-Yaw" else pytest.mark.slow) for t in STATIC]
)
def test_static_variant_id_and_ood_initial_states_are_disjoint(task, env_cache):
    samples = {}
    for condition in ("id", "ood"):
        env = env_cache(task, condition)
        samples[condition] = []
        for seed in range(40):
            env.reset(seed)
            samples[condition].append(_initial_descriptor(env))
    separated = []
    for key in samples["id"][0]:
        (ilo, ihi), (olo, ohi) = _range(samples["id"], key), _range(samples["ood"], key)
        if ihi < olo or ohi < ilo:
            separated.append(key)
    assert separated, f"{task}: no quantity separates ID from OOD over 40 seeds"
    # every sample of each condition lies in the box declared for that condition
    for cond in ("id", "ood"):
        env_c = env_cache(task, cond)
        for s in samples[cond]:
            for obj in ("cubeA", "cubeB", "cubeC", "cube", "goal_site"):
                if f"{obj}.x" in s:
                    (x0, y0), (x1, y1) = env_c.raw.region(obj)
                    assert x0 <= s[f"{obj}.x"] <= x1 and y0 <= s[f"{obj}.y"] <= y1, (task, cond, obj, s)


def test_yaw_ranges_are_disjoint_modulo_cube_symmetry():
    # PickCube-Yaw: ID [-15, 15] deg and OOD [30, 60] deg stay apart even after folding by 90 deg (60 == -30).
    spec = get_task("PickCube-Yaw")
    id_yaw, ood_yaw = spec.distribution("id", "cube").yaw_deg, spec.distribution("ood", "cube").yaw_deg

    def fold(a):
        return (a + 45) % 90 - 45

    ood = [fold(a) for a in np.linspace(*ood_yaw, 101)]
    assert min(abs(a) for a in ood) > id_yaw[1]


def _stage_active(env):
    raw = env.raw
    if env.spec.family == "stack_pyramid":
        return raw.pair_stacked()
    obj = raw.cubeA if env.spec.family == "stack_cube" else raw.cube
    return bool(raw.agent.is_grasping(obj)[0])


@pytest.mark.parametrize("task", TRIGGERED)
@pytest.mark.parametrize("condition", ["id", "ood"])
def test_stage_triggered_change_happens_its_drawn_delay_after_the_stage_begins(task, condition, env_cache):
    env = env_cache(task, condition)
    raw = env.raw
    for seed in range(2):
        env.reset(seed)
        oracle = make_oracle(env.spec.family, raw)
        moved = getattr(raw, env.spec.trigger.object)
        first_active, fired_at, jump = None, None, None
        success = False
        while not success and env.steps < env.horizon:
            before = moved.pose.p.clone()
            _, success = env.step(oracle.act())
            if first_active is None and _stage_active(env):
                first_active = env.steps
            if fired_at is None and raw.shift_fired:
                fired_at = raw.shift_step
                jump = (moved.pose.p - before).numpy().reshape(3)
        assert first_active is not None, "the oracle never reached the affected stage"
        assert raw.stage_step == first_active  # latched in both conditions: an ID window can be anchored there too
        if condition == "id":
            assert fired_at is None and raw.shift_step == -1
        else:
            assert fired_at == first_active + raw.shift_delay, (fired_at, first_active, raw.shift_delay)
            np.testing.assert_allclose(jump, raw.shift_offset, atol=0.01)
        assert success, f"oracle failed {task}/{condition} seed {seed}"


def test_reset_with_the_same_seed_is_deterministic(env_cache):
    env = env_cache("StackPyramid-Red", "id")
    a = env.reset(123)
    env.reset(7)
    b = env.reset(123)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, env.reset(124))


@pytest.mark.parametrize(("task", "condition"), [("StackPyramid-Red", "id"), ("StackCube-Size", "ood")])
def test_the_observation_a_reset_returns_is_the_new_states(task, condition, env_cache):
    env = env_cache(task, condition)  # StackCube-Size OOD rebuilds its scene at every reset
    for seed in (3, 4):
        np.testing.assert_array_equal(env.reset(seed), env.observation())


@pytest.mark.parametrize("task", ["StackCube-Green-Late", "PickCube-Goal-Late", "StackPyramid-Blue-Late"])
def test_snapshot_restore_gives_the_identical_trajectory(task, env_cache):
    env = env_cache(task, "ood")
    env.reset(5)
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(rng.uniform(-1, 1, 7).astype(np.float32))
    snap = env.snapshot()
    steps_at_snap = int(env.raw.elapsed_steps[0])
    oracle = make_oracle(env.spec.family, env.raw)
    actions = []
    for _ in range(45):  # long enough to cross the stage trigger
        actions.append(oracle.act())
        env.step(actions[-1])
    assert int(env.raw.elapsed_steps[0]) == steps_at_snap + 45

    def branch():
        env.restore(snap)
        assert int(env.raw.elapsed_steps[0]) == steps_at_snap and env.steps == steps_at_snap
        assert not env.raw.shift_fired
        return np.array([env.step(a)[0] for a in actions]), env.raw.shift_step

    first, fired_at = branch()
    second, fired_again = branch()
    np.testing.assert_array_equal(first, second)
    assert fired_at == fired_again and fired_at > steps_at_snap  # the trigger state is part of the snapshot
    env.reset(11)  # unrelated episodes in between do not change a restored branch
    for _ in range(20):
        env.step(np.ones(7, dtype=np.float32))
    third, _ = branch()
    np.testing.assert_array_equal(first, third)


@pytest.mark.parametrize("fresh", [False, True])
def test_same_seed_same_trajectory(fresh):
    """Same seed and history: identical. With a fresh scene per reset: identical after any history too."""
    env = make_env("StackCube-Red", "id", fresh_scene_each_reset=fresh)
    other = make_env("StackCube-Red", "id", fresh_scene_each_reset=fresh)
    try:
        a = run_oracle_episode(env, 5)
        b = run_oracle_episode(other, 5)
        np.testing.assert_array_equal(a.obs, b.obs)  # fresh envs, same history
        if fresh:
            run_oracle_episode(env, 6)
            c = run_oracle_episode(env, 5)
            np.testing.assert_array_equal(a.obs, c.obs)
            np.testing.assert_array_equal(a.action, c.action)
    finally:
        env.close()
        other.close()


def test_env_rejects_non_finite_actions(env_cache):
    env = env_cache("PickCube-Goal", "id")
    env.reset(0)
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([np.nan] * 7, dtype=np.float32))


@pytest.mark.parametrize("task", ["StackCube-Green-Late", "PickCube-Goal-Late", "StackPyramid-Blue-Late"])
def test_horizon_leaves_room_for_a_late_takeover(task, env_cache):
    """A fresh oracle taking over halfway through the horizon (after small random actions) still finishes."""
    env = env_cache(task, "ood")
    ok = 0
    for seed in range(3000, 3003):
        env.reset(seed)
        rng = np.random.default_rng(seed)
        for _ in range(env.horizon // 2):
            env.step((0.3 * rng.uniform(-1, 1, 7)).astype(np.float32))
        oracle, success = make_oracle(env.spec.family, env.raw), False
        while not success and env.steps < env.horizon:
            _, success = env.step(oracle.act())
        ok += success
    assert ok >= 2, f"{task}: {ok}/3 late takeovers finished within the horizon"


def test_make_env_builds_fresh_envs():
    env = make_env("PickCube-Yaw", "ood")
    try:
        ep = run_oracle_episode(env, 0)
        assert ep.success and ep.obs.shape == (ep.length, env.obs_dim) and len(ep.phase) == ep.length
    finally:
        env.close()
