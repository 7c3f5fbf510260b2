"""Detection rollouts on a real env with a small untrained policy: shapes, horizon, reproducibility, phases."""

import numpy as np
import pytest
import torch

from tdagger_dist.policy import Normalizer, PolicyConfig, PolicyRunner
from tdagger_dist.policy.model import VLAFlowPolicy
from tdagger_dist.rollouts.recorded import record_rollout, sample_seed
from tdagger_dist.sim.factory import make_env, task_dims
from tdagger_dist.sim.oracle import make_oracle

pytestmark = pytest.mark.xdist_group("test_recorded")  # one xdist worker: module fixtures built once

TASK = "PickCube-Goal"


@pytest.fixture(scope="module")
def setup():
    dims = task_dims(TASK)
    obs_dim, act_dim = dims["obs_dim"], dims["act_dim"]
    config = PolicyConfig(obs_dim=obs_dim, act_dim=act_dim, d_model=32, n_heads=2, instruction_dim=16, flow_steps=2)
    torch.manual_seed(0)
    policy = VLAFlowPolicy(config).eval()
    rng = np.random.default_rng(0)
    normalizer = Normalizer().fit(rng.normal(size=(50, obs_dim)), rng.uniform(-0.5, 0.5, size=(50, act_dim)))
    env = make_env(TASK, "ood")
    yield env, PolicyRunner(policy, normalizer, "pick"), config
    env.close()


def test_a_detection_rollout_runs_to_the_horizon_and_records_every_query(setup):
    env, runner, config = setup
    r = record_rollout(env, runner, 3, condition="ood", execute=config.execute, samples=3)
    q = -(-env.horizon // config.execute)
    assert r.length == env.horizon and r.query_steps.tolist() == list(range(0, env.horizon, config.execute))
    assert r.obs.shape == (q, config.obs_dim) and r.bridge.shape == (q, config.d_model)
    assert r.chunk.shape == (q, config.chunk, config.act_dim)
    assert r.samples.shape == (q, 3, config.chunk, config.act_dim)
    assert r.tokens.shape == (q, config.n_tokens, config.d_model)
    assert r.loss.shape == (q,) and np.all(r.loss >= 0)
    assert not np.allclose(r.samples[:, 0], r.samples[:, 1])  # stochastic samples differ from each other
    phases = set(make_oracle(env.spec.family, env.raw).phases)
    assert len(r.phase) == q and set(r.phase) <= phases
    assert r.stop_length == (r.success_step if r.success else env.horizon)
    again = record_rollout(env, runner, 3, condition="ood", execute=config.execute, samples=3)
    np.testing.assert_array_equal(again.samples, r.samples)  # seeded per (episode, query)
    np.testing.assert_array_equal(again.loss, r.loss)
    assert sample_seed(3, 1) != sample_seed(3, 2) != sample_seed(4, 1)


def test_a_rollout_without_samples_records_none_and_refuses_bad_arguments(setup):
    env, runner, config = setup
    r = record_rollout(env, runner, 1, condition="id", execute=config.execute)
    assert r.samples.shape[1] == 0
    with pytest.raises(ValueError, match="execute=0"):
        record_rollout(env, runner, 1, condition="id", execute=0)


def test_every_monitor_scores_a_recorded_rollout(setup):
    """The recorder gives each registered monitor what it needs (reference: the rollout's own queries)."""
    from tdagger_dist.evaluation.detection import query_record
    from tdagger_dist.evaluation.monitors import Reference, make_monitor, monitor_names

    env, runner, config = setup
    recorded = record_rollout(env, runner, 2, condition="ood", execute=config.execute, samples=2)
    rec = query_record(recorded, "k", config.execute)
    ref = Reference(obs=rec.obs, bridge=rec.bridge, chunk=rec.chunk, tokens=rec.tokens)
    small = {"bridge_pca": {"rank": 4}, "pca_input": {"rank": 4}, "pca_action": {"rank": 4}, "crsail": {"k": 2}}
    for name in monitor_names():
        scores = make_monitor(name, **small.get(name, {})).fit(ref).score(rec)
        assert scores.shape == (rec.query_steps.shape[0],) and np.all(np.isfinite(scores)), name


def test_a_rollout_set_round_trips_every_query_and_is_written_once(setup, tmp_path):
    from tdagger_dist.evaluation.detection import query_record, stored_query_record
    from tdagger_dist.storage.rollout_set import RolloutSet, write_rollout_set

    env, runner, config = setup
    recorded = [record_rollout(env, runner, s, condition="ood", execute=config.execute, samples=2) for s in (5, 6)]
    kw = dict(task=TASK, family="pick_cube", checkpoint="ck", policy_version=0, execute=config.execute, samples=2)
    written = write_rollout_set(tmp_path / "set", recorded, **kw)
    assert len(written) == 2 and not (tmp_path / "set.partial").exists()
    back = RolloutSet(tmp_path / "set").rollouts("ood")
    assert [r.key for r in back] == [f"{TASK}/ood/5", f"{TASK}/ood/6"] and RolloutSet(tmp_path / "set").rollouts(
        "id"
    ) == []
    for got, want in zip(back, recorded, strict=True):
        assert got.phase == want.phase and (got.success, got.success_step, got.length) == (
            want.success, want.success_step, want.length
        )  # fmt: skip
        a, b = stored_query_record(got, config.execute), query_record(want, got.key, config.execute)
        for name in ("query_steps", "obs", "bridge", "chunk", "samples", "loss", "tokens"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    with pytest.raises(ValueError, match="already exists: a rollout set is written once"):
        write_rollout_set(tmp_path / "set", recorded, **kw)


def test_a_rollout_set_refuses_non_finite_values_and_an_unfinished_write(setup, tmp_path):
    import dataclasses

    from tdagger_dist.storage.rollout_set import RolloutSet, write_rollout_set

    env, runner, config = setup
    r = record_rollout(env, runner, 7, condition="id", execute=config.execute)
    bad = dataclasses.replace(r, loss=np.where(np.arange(r.loss.shape[0]) == 1, np.nan, r.loss))
    kw = dict(task=TASK, family="pick_cube", checkpoint="ck", policy_version=0, execute=config.execute, samples=0)
    with pytest.raises(ValueError, match=f"rollout {TASK}/id/7: loss has non-finite values"):
        write_rollout_set(tmp_path / "set", [r, bad], **kw)
    assert not (tmp_path / "set").exists()
    (tmp_path / "set.partial").mkdir(exist_ok=True)
    with pytest.raises(ValueError, match="is an unfinished write"):
        RolloutSet(tmp_path / "set")
    with pytest.raises(ValueError, match="share a \\(condition, seed\\)"):
        write_rollout_set(tmp_path / "set", [r, r], **kw)
