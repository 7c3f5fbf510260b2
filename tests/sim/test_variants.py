"""Variants as data: the file format's validation, user variants registered and simulated, drawn triggers."""

import numpy as np
import pytest
import yaml

from tdagger_dist.sim import get_task, load_variants, register_variants, task_names
from tdagger_dist.sim.factory import make_env
from tdagger_dist.sim.oracle import make_oracle
from tdagger_dist.sim.variants import FAMILIES, parse_variants

BASE = {
    "name": "My-Variant",
    "family": "stack_cube",
    "change": "test",
    "affected_phases": ["transport"],
    "horizon": 100,
    "ood": {"cubeB": {"region": [[-0.08, 0.2], [0.08, 0.3]]}},
}


def _with(**changes):
    return {**BASE, **changes}


@pytest.mark.parametrize(
    ("item", "match"),
    [
        (_with(family="nope"), r"family='nope' is not a suite family"),
        (_with(ood={"cubeZ": {"yaw_deg": [0, 10]}}), r"ood.cubeZ: stack_cube has objects \['cubeA', 'cubeB'\]"),
        (_with(ood={"cubeB": {"half_size": 0.01}}), r"ood.cubeB.half_size: stack_cube's cubeB has no changeable"),
        (_with(ood={"cubeB": {"yaw_deg": [20, 10]}}), r"yaw_deg=\[20, 10\] must be \[low, high\]"),
        (_with(ood={"cubeB": {"region": [[-0.1, 0.2], [0.1, 0.9]]}}), r"leaves the workspace"),
        (_with(ood={"cubeA": {"half_size": [0.001, 0.02]}}), r"half_size=\[0.001, 0.02\] must lie in"),
        (_with(affected_phases=["fly"]), r"affected_phases=\['fly'\] must be oracle phases"),
        (_with(ood={}), r"changes nothing"),
        (_with(trigger={"object": "cubeB", "stage": "lift", "offset": {"y": 0.1}}), r"trigger.stage='lift'"),
        (_with(trigger={"object": "cubeB", "stage": "grasp", "offset": {"y": 0.1}, "delay": [5, 2]}), r"delay="),
        (_with(milestone={"stage": "placed", "by_step": 100}), r"by_step=100 must be < horizon=100"),
        (_with(milestone={"stage": "pair", "by_step": 10}), r"milestone.stage='pair'"),
        (_with(name="bad name"), r"name"),
        (_with(colour="red"), r"colour"),
    ],
)
def test_a_bad_variant_is_refused_naming_the_variant_and_the_rule(item, match):
    with pytest.raises(ValueError, match=match) as err:
        parse_variants([item], source="mine.yaml")
    assert "mine.yaml" in str(err.value) and repr(item["name"]) in str(err.value)


def test_a_variant_file_is_a_list_or_a_mapping_and_names_are_unique(tmp_path):
    path = tmp_path / "v.yaml"
    path.write_text(yaml.safe_dump({"variants": [BASE]}))
    (spec,) = load_variants(path)
    assert spec.kind == "static" and spec.env_id == "TD-My-Variant-v1"
    assert spec.instruction == FAMILIES["stack_cube"].instruction  # the family's by default
    with pytest.raises(ValueError, match="defined twice"):
        parse_variants([BASE, BASE])
    with pytest.raises(ValueError, match="does not exist"):
        load_variants(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="non-empty list"):
        parse_variants({"variants": []})


def test_registering_is_idempotent_and_refuses_a_different_definition():
    register_variants([_with(name="Twice")])
    register_variants([_with(name="Twice")])
    assert "Twice" in task_names()
    with pytest.raises(ValueError, match="already registered with another definition"):
        register_variants([_with(name="Twice", horizon=90)])
    with pytest.raises(ValueError, match="already registered"):
        register_variants([{**get_task("StackCube-Red").model_dump(mode="json"), "horizon": 99}])


def test_a_user_variant_draws_its_objects_from_its_ranges():
    (name,) = register_variants(
        [_with(name="Wide-Test", ood={"cubeB": {"region": [[-0.1, 0.2], [0.1, 0.3]], "yaw_deg": [40, 45]}})]
    )
    env = make_env(name, "ood")
    try:
        xs, ys = [], []
        for seed in range(12):
            env.reset(seed)
            p, q = env.raw.cubeB.pose.p[0], env.raw.cubeB.pose.q[0]
            xs.append(float(p[0]))
            ys.append(float(p[1]))
            yaw = np.degrees(2 * np.arctan2(float(q[3]), float(q[0])))
            assert 40 - 1e-3 <= yaw <= 45 + 1e-3
        assert min(xs) >= -0.1 and max(xs) <= 0.1 and min(ys) >= 0.2 and max(ys) <= 0.3
        assert max(xs) - min(xs) > 0.1  # spread over the box, not one point
        a = env.raw.cubeA.pose.p[0]
        assert -0.05 <= float(a[0]) <= 0.05 and -0.15 <= float(a[1]) <= -0.05  # the untouched object stays ID
    finally:
        env.close()


def test_a_drawn_trigger_fires_its_drawn_delay_after_the_stage_and_the_latches_restore():
    (name,) = register_variants(
        [
            _with(
                name="Late-Drawn-Test",
                ood={},
                trigger={
                    "object": "cubeB",
                    "stage": "grasp",
                    "offset": {"x": [-0.05, 0.05], "y": [0.1, 0.2]},
                    "delay": [2, 6],
                },  # fmt: skip
            )
        ]
    )
    env = make_env(name, "ood")
    raw = env.raw
    try:
        offsets, delays = set(), set()
        for seed in range(3):
            env.reset(seed)
            oracle = make_oracle("stack_cube", raw)
            grasped_at, jump, snap = None, None, None
            while not raw.shift_fired and env.steps < env.horizon:
                before = raw.cubeB.pose.p.clone()
                env.step(oracle.act())
                if grasped_at is None and "grasp" in env.progress():
                    grasped_at, snap = env.steps, env.snapshot()
                if raw.shift_fired:
                    jump = (raw.cubeB.pose.p - before).numpy().reshape(3)
            assert grasped_at is not None and raw.shift_fired
            assert raw.shift_step == grasped_at + raw.shift_delay and 2 <= raw.shift_delay <= 6
            np.testing.assert_allclose(jump, raw.shift_offset, atol=0.01)
            assert -0.05 <= raw.shift_offset[0] <= 0.05 and 0.1 <= raw.shift_offset[1] <= 0.2
            offsets.add(raw.shift_offset)
            delays.add(raw.shift_delay)
            drawn = (raw.shift_offset, raw.shift_delay)
            env.restore(snap)  # back to the grasp step: the drawn trigger and the latches come back
            assert (raw.shift_offset, raw.shift_delay) == drawn and not raw.shift_fired
            assert env.progress() == frozenset({"grasp"})
        assert len(offsets) == 3  # drawn per episode
    finally:
        env.close()


def test_a_drawn_size_rebuilds_the_scene_deterministically_per_seed():
    (name,) = register_variants([_with(name="Size-Range-Test", ood={"cubeA": {"half_size": [0.012, 0.018]}})])
    env = make_env(name, "ood")
    try:
        assert env.fresh_scene_each_reset
        sizes = []
        for seed in (0, 1, 2, 0):
            obs = env.reset(seed)
            sizes.append(env.raw.half_a)
            assert 0.012 <= env.raw.half_a <= 0.018
            assert np.isclose(obs[-2], env.raw.half_a)  # the policy sees the size (cube_half_sizes)
        assert sizes[0] == sizes[3] and len(set(sizes[:3])) == 3
    finally:
        env.close()
    assert not make_env(name, "id").fresh_scene_each_reset  # ID keeps the fixed 2 cm cube and the fast reset
