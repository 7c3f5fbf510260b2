"""Every monitor scored on one hand-made rollout set: the window, the table, the reference rows, skips."""

import numpy as np
import pytest

from tdagger_dist.evaluation.detect import detect
from tdagger_dist.evaluation.monitors import Reference
from tdagger_dist.rollouts.recorded import RecordedRollout
from tdagger_dist.storage.rollout_set import write_rollout_set

Q, D, OBS, H, A, T, W = 8, 6, 5, 4, 2, 3, 6
EXECUTE = 2


def _rollout(seed, condition, success, success_step, shift, rng, samples=0):
    """ID-like states plus ``shift`` along a direction the reference never varies in."""
    off = np.zeros(D)
    off[-1] = shift
    steps = np.arange(Q) * EXECUTE
    return RecordedRollout(
        seed=seed, condition=condition, success=success, success_step=success_step, length=Q * EXECUTE,
        query_steps=steps, obs=rng.normal(size=(Q, OBS)).astype(np.float32),
        bridge=(np.pad(rng.normal(size=(Q, D - 1)), ((0, 0), (0, 1))) + off).astype(np.float32),
        chunk=rng.normal(scale=0.1, size=(Q, H, A)).astype(np.float32),
        samples=rng.normal(scale=0.1, size=(Q, samples, H, A)).astype(np.float32),
        loss=rng.random(Q), tokens=rng.normal(size=(Q, T, D)).astype(np.float32),
        phase=("reach",) * Q,
    )  # fmt: skip


@pytest.fixture
def rollout_set(tmp_path):
    rng = np.random.default_rng(0)
    # ID: 6 successes (first at step 12 -> W = 6 queries before it) and 2 failures; OOD: 6 failures, 2 successes
    rollouts = [_rollout(s, "id", True, 12 + s // 3, 0.0, rng) for s in range(6)]
    rollouts += [_rollout(s, "id", False, -1, 5.0, rng) for s in (6, 7)]  # ID failures are off-manifold too
    rollouts += [_rollout(s, "ood", False, -1, 5.0 + s, rng) for s in range(6)]
    rollouts += [_rollout(s, "ood", True, 14, 0.0, rng) for s in (6, 7)]
    kw = dict(task="T", family="pick_cube", checkpoint="c", policy_version=0, execute=EXECUTE, samples=0)
    return write_rollout_set(tmp_path / "set", rollouts, **kw)


def _reference():
    rng = np.random.default_rng(1)
    n = 200
    return Reference(
        obs=rng.normal(size=(n, OBS)), bridge=np.pad(rng.normal(size=(n, D - 1)), ((0, 0), (0, 1))),
        chunk=rng.normal(scale=0.1, size=(n, H, A)), tokens=rng.normal(size=(n, T, D)),
    )  # fmt: skip


def test_detect_scores_every_monitor_on_the_same_rollouts_with_the_default_window(rollout_set):
    params = {"bridge_pca": {"rank": 3}, "pca_input": {"rank": 3}, "pca_action": {"rank": 3}, "crsail": {"k": 2},
              "fidel": {"n_ref": 8}}  # fmt: skip
    result = detect(rollout_set, _reference(), params=params, resamples=50)
    assert result.window == W  # queries at steps 0, 2, ..., 10 precede the earliest ID success (step 12)
    # the first half of the 6 ID successes calibrate and are not scored: 3 ID successes, 2 ID failures, 8 OOD
    assert result.calibration == ["T/id/0", "T/id/1", "T/id/2"]
    rows = {r["monitor"]: r for r in result.rows}
    assert (rows["bridge_pca"]["n_id"], rows["bridge_pca"]["n_ood"], rows["bridge_pca"]["n_calibration"]) == (5, 8, 3)
    assert rows["bridge_pca"]["auprc"] == pytest.approx(1.0)  # the failures' bridge leaves the ID subspace
    assert rows["bridge_pca"]["auprc_lo"] == rows["bridge_pca"]["auprc_hi"] == 1.0  # every resample ranks perfectly
    assert rows["bridge_pca"]["auroc_ood"] == pytest.approx(1.0)  # OOD failures above OOD successes too
    assert rows["is_ood"]["kind"] == "reference" and rows["is_ood"]["auprc"] < 1.0  # 2 ID failures, 2 OOD successes
    assert rows["is_ood"]["auroc_ood"] == pytest.approx(0.5)  # within OOD the label is a constant
    assert rows["random"]["auroc_lo"] < rows["random"]["auroc"] < rows["random"]["auroc_hi"]
    assert {"length_only", "random"} <= set(rows) and rows["bridge_pca"]["chance"] == pytest.approx(8 / 13)
    # length alone under stop-on-success: every failure ran to the horizon, every success stopped earlier
    assert rows["length_only"]["auprc"] == pytest.approx(1.0)
    assert result.skipped.keys() == {"stac"} and "samples" in result.skipped["stac"]
    assert len(result.scores) == 13 * (len(rows)) and result.curves["bridge_pca"][0][0] == 1
    assert not {r["rollout"] for r in result.scores} & set(result.calibration)
    assert len(result.curves["bridge_pca"]) == Q
    for name, per_rollout in result.per_query.items():
        assert all(s.shape == (Q,) for s in per_rollout.values()), name


def test_the_window_and_the_thresholds_come_from_the_calibration_rollouts_only(tmp_path):
    """A scored ID success at step 4 would shrink W to 2 queries were W chosen on the scored rollouts; and a
    calibration rollout's score after its success (a post-success state) does not raise the threshold."""
    rng = np.random.default_rng(0)
    calibration = [_rollout(s, "id", True, 12, 0.0, rng) for s in range(4)]
    calibration[0].bridge[7, -1] = 50.0  # query 7 (step 14) comes after this rollout's success at step 12
    rollouts = [*calibration, *(_rollout(s, "id", True, 4, 0.0, rng) for s in (4, 5, 6, 7))]
    rollouts += [_rollout(s, "ood", False, -1, 5.0 + s, rng) for s in range(4)]
    kw = dict(task="T", family="pick_cube", checkpoint="c", policy_version=0, execute=EXECUTE, samples=0)
    s = write_rollout_set(tmp_path / "set", rollouts, **kw)
    result = detect(s, _reference(), monitors=["bridge_pca"], params={"bridge_pca": {"rank": 3}}, resamples=20)
    assert result.window == W and result.calibration == [f"T/id/{i}" for i in range(4)]
    assert result.thresholds["bridge_pca"] < 10.0  # the post-success spike (score ~50) calibrated nothing
    (row,) = [r for r in result.rows if r["monitor"] == "bridge_pca"]
    assert row["id_false_alarms"] == 0.0 and row["n_id"] == 4  # the scored ID successes, out of sample


def test_detect_refuses_a_set_without_a_successful_id_rollout(tmp_path):
    rng = np.random.default_rng(0)
    rollouts = [_rollout(0, "id", False, -1, 1.0, rng), _rollout(0, "ood", False, -1, 1.0, rng)]
    kw = dict(task="T", family="pick_cube", checkpoint="c", policy_version=0, execute=EXECUTE, samples=0)
    s = write_rollout_set(tmp_path / "set", rollouts, **kw)
    with pytest.raises(ValueError, match="no successful ID rollout"):
        detect(s, _reference())


def test_alarm_summary_counts_false_alarms_before_success_and_delays_after_the_shift():
    from tdagger_dist.evaluation.detect import alarm_summary
    from tdagger_dist.evaluation.monitors import QueryRecord

    def rec(key, condition, success):
        steps = np.arange(4) * EXECUTE  # queries at steps 0, 2, 4, 6
        z = np.zeros((4, 2))
        return QueryRecord(key=key, condition=condition, success=success, length=8, execute=EXECUTE,
                           query_steps=steps, obs=z, bridge=z, chunk=np.zeros((4, 1, 1)))  # fmt: skip

    records = [rec("a", "id", True), rec("b", "id", True), rec("c", "ood", False), rec("d", "ood", False)]
    scores = [np.array([0, 0, 5, 5.0]), np.array([0, 5, 0, 0.0]), np.array([5, 0, 0, 5.0]), np.zeros(4)]
    # a succeeds at step 4: its alarm at step 4 comes at the success, not before; b alarms at step 2 < its success 6
    out = alarm_summary(records, scores, 1.0, {"c": 3, "d": 1}, {"a": 4, "b": 6})
    assert out["id_false_alarms"] == 0.5
    # c: shift at step 3, first alarm at or after it at step 6 (delay 3), one alarm before it; d never alarms
    assert (out["onset_rollouts"], out["detected_after_onset"], out["mean_delay"]) == (2, 1, 3.0)
    assert out["false_alarms_before_onset"] == 0.5 and out["threshold"] == 1.0


def test_on_a_stage_triggered_variant_the_window_anchored_at_the_stage_sees_the_shift(tmp_path):
    """The shift moves the bridge from step 8 on; the ID successes at step 8 make W = 4 queries (steps 0-6), which
    end before it. Anchored at the trigger stage (step 6, both conditions), the window covers steps 6-12."""
    from dataclasses import replace

    rng = np.random.default_rng(0)

    def late(seed, condition, success, shift):
        r = _rollout(seed, condition, success, 8 if success else -1, 0.0, rng)
        r.bridge[4:, -1] += shift  # queries 4.. (steps 8..)
        return replace(r, stage_step=6, shift_step=8 if condition == "ood" else -1)

    rollouts = [late(s, "id", True, 0.0) for s in range(8)]
    rollouts += [late(s, "ood", False, 6.0 + s) for s in range(6)] + [late(s, "ood", True, 0.0) for s in (6, 7)]
    rollouts[7] = replace(rollouts[7], stage_step=-1)  # never reached the stage: no anchored window
    kw = dict(task="T", family="pick_cube", checkpoint="c", policy_version=0, execute=EXECUTE, samples=0)
    s = write_rollout_set(tmp_path / "set", rollouts, **kw)
    result = detect(s, _reference(), monitors=["bridge_pca"], params={"bridge_pca": {"rank": 3}}, resamples=20)
    (row,) = [r for r in result.rows if r["monitor"] == "bridge_pca"]
    assert result.window == 4 and row["auprc"] < 0.9  # from the start, the window ends before the shift
    assert row["auprc_onset"] == pytest.approx(1.0) and row["auroc_onset"] == pytest.approx(1.0)
    assert row["n_onset"] == 4 - 1 + 8  # the scored rollouts (4 ID, 8 OOD) but the one without a stage step
    static = detect(
        write_rollout_set(tmp_path / "static", [replace(r, stage_step=-1, shift_step=-1) for r in rollouts], **kw),
        _reference(), monitors=["bridge_pca"], params={"bridge_pca": {"rank": 3}}, resamples=20,
    )  # fmt: skip
    assert "auprc_onset" not in static.rows[0] and "n_onset" not in static.rows[0]  # blank in the table
