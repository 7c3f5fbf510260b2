"""TASR on hand-made trajectories: the alignment, the tolerance, the ratio's two ends."""

import numpy as np
import pytest

from tdagger_dist.evaluation.tasr import (
    TasrReference,
    align,
    calibrate_tolerance,
    match_suffix,
    standardiser,
    tasr,
)


def _line(n, offset=0.0):
    """A straight path of n steps in 2-D, one unit per step along x."""
    return np.stack([np.arange(n, dtype=float), np.full(n, offset)], axis=1)


def test_alignment_is_monotone_and_finds_the_part_of_the_reference_a_suffix_repeats():
    ref = _line(20)
    m, d = align(ref[8:14], ref)
    assert m.tolist() == list(range(8, 14)) and np.allclose(d, 0)
    slow = np.repeat(ref[5:8], 2, axis=0)  # dwelling: each state twice
    m, _ = align(slow, ref)
    assert m.tolist() == [5, 5, 6, 6, 7, 7]
    m, _ = align(ref[[3, 9, 15]], ref)  # faster: skips ahead
    assert m.tolist() == [3, 9, 15]
    backwards = ref[[10, 4]]
    m, _ = align(backwards, ref)
    assert m[0] <= m[1]  # never goes back in the reference, whatever the cost
    with pytest.raises(ValueError, match="must be non-empty"):
        align(np.zeros((0, 2)), ref)


def test_tasr_is_one_for_a_suffix_identical_to_the_target_part_and_zero_outside_it():
    in_target = np.zeros(20, dtype=bool)
    in_target[10:16] = True
    refs = [TasrReference(_line(20), in_target), TasrReference(_line(20, 0.1), in_target)]
    scale = standardiser(refs)
    tol = calibrate_tolerance(refs)
    inside = match_suffix(refs[0].states[10:16], refs, tol, scale)
    assert (inside.reference, inside.steps, inside.in_target) == (0, 6, 6)
    outside = match_suffix(refs[0].states[0:6], refs, tol, scale)
    assert (outside.steps, outside.in_target) == (6, 0)
    assert tasr([inside]) == 1.0 and tasr([outside]) == 0.0
    assert tasr([inside, outside]) == pytest.approx(0.5)
    far = match_suffix(refs[0].states[10:16] + np.array([0.0, 50.0]), refs, tol, scale)
    assert far.in_target == 0  # in the target interval by index, but far from every reference state
    assert np.isnan(tasr([]))


def test_tolerance_is_the_quantile_of_reference_to_reference_distances():
    refs = [TasrReference(_line(10), np.ones(10, bool)), TasrReference(_line(10, 1.0), np.ones(10, bool))]
    mean, std = standardiser(refs)
    # standardised y: offsets 0 and 1 -> -1 and +1 (std 0.5): matched distance 2 at every step, both directions
    assert std[1] == pytest.approx(0.5)
    assert calibrate_tolerance(refs) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="at least 2"):
        calibrate_tolerance(refs[:1])
    with pytest.raises(ValueError, match="must be"):
        TasrReference(np.zeros((3, 2)), np.ones(4, bool))


def test_alignment_cost_is_the_minimum_over_every_monotone_map():
    """Against brute force on small random cases (all non-decreasing maps of 3 suffix steps into 5)."""
    from itertools import combinations_with_replacement

    rng = np.random.default_rng(0)
    for _ in range(20):
        x, r = rng.normal(size=(3, 2)), rng.normal(size=(5, 2))
        cost = np.linalg.norm(x[:, None] - r[None], axis=2)
        brute = min(sum(cost[j, m[j]] for j in range(3)) for m in combinations_with_replacement(range(5), 3))
        m, d = align(x, r)
        assert np.all(np.diff(m) >= 0) and d.sum() == pytest.approx(brute)


def test_a_cell_pools_its_suffixes_and_references_come_from_phase_ids():
    from tdagger_dist.evaluation.tasr import cell_tasr, reference

    phases = ("reach", "grasp", "transport")
    ids = np.array([0] * 8 + [1] * 4 + [2] * 8)  # 20 steps: reach, grasp, transport
    refs = [reference(_line(20), ids, phases, ["transport"]), reference(_line(20, 0.1), ids, phases, ["transport"])]
    assert refs[0].in_target.tolist() == [False] * 12 + [True] * 8
    value, tol, matches = cell_tasr([refs[0].states[12:20], refs[0].states[0:4]], refs)
    assert value == pytest.approx(8 / 12) and [m.in_target for m in matches] == [8, 0] and tol > 0
    with pytest.raises(ValueError, match=r"\['lift'\] are not oracle phases"):
        reference(_line(20), ids, phases, ["lift"])
