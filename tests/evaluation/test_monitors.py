import ast
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import ot
import pytest

from tdagger_dist.evaluation import monitors as mon
from tdagger_dist.evaluation.monitors import (
    MONITORS,
    OPTIONAL_FIELDS,
    Monitor,
    QueryRecord,
    Reference,
    chunk_overlaps,
    make_monitor,
    monitor_names,
    register_monitor,
)

OBS, D, H, A, T, W, M, N, Q, EXECUTE = 6, 5, 4, 2, 3, 2, 3, 40, 6, 2
#: Small parameters so every monitor fits the tiny reference (PCA ranks must be < min(N, dim)).
PARAMS = {"bridge_pca": {"rank": 2}, "pca_input": {"rank": 2}, "pca_action": {"rank": 2}, "fidel": {"n_ref": 6}}


def reference(seed=0):
    rng = np.random.default_rng(seed)
    return Reference(
        obs=rng.normal(size=(N, OBS)),
        bridge=rng.normal(size=(N, D)),
        chunk=rng.normal(size=(N, H, A)),
        tokens=rng.normal(size=(N, T, W)),
    )


def record(seed=1, key=None, condition="id", success=True, optional=True):
    rng = np.random.default_rng(seed)
    extra = {}
    if optional:
        extra = {
            "samples": rng.normal(size=(Q, M, H, A)),
            "loss": rng.random(Q),
            "tokens": rng.normal(size=(Q, T, W)),
        }
    return QueryRecord(
        key=key or f"Task/s0/{condition}/{seed}",
        condition=condition,
        success=success,
        length=Q * EXECUTE,
        execute=EXECUTE,
        query_steps=np.arange(Q) * EXECUTE,
        obs=rng.normal(size=(Q, OBS)),
        bridge=rng.normal(size=(Q, D)),
        chunk=rng.normal(size=(Q, H, A)),
        **extra,
    )


def fitted(name):
    return make_monitor(name, **PARAMS.get(name, {})).fit(reference())


def chunked_record(chunks, execute, **extra):
    q = chunks.shape[0]
    return QueryRecord(
        key="hand",
        condition="id",
        success=True,
        length=q * execute,
        execute=execute,
        query_steps=np.arange(q) * execute,
        obs=np.zeros((q, 1)),
        bridge=np.zeros((q, 1)),
        chunk=chunks,
        **extra,
    )


def trajectory_chunks(q=5, h=4, execute=2):
    """Chunks cut from one trajectory a(t) = (t, t^2): consecutive overlaps agree exactly."""
    t = np.arange(q * execute + h, dtype=np.float64)
    a = np.stack([t, t**2], axis=1)  # (steps, 2)
    return np.stack([a[i * execute : i * execute + h] for i in range(q)])  # (q, h, 2)


# -- contract, over every registered monitor -------------------------------------------------------------------
def test_registry_holds_the_built_in_monitors():
    assert monitor_names() == [
        "bridge_pca",
        "pca_input",
        "pca_action",
        "crsail",
        "diff_dagger",
        "stac",
        "stac_single",
        "acc",
        "fidel",
    ]
    for name, cls in MONITORS.items():
        assert cls.name == name
        assert cls.needs <= OPTIONAL_FIELDS


@pytest.mark.parametrize("name", monitor_names())
def test_score_is_finite_float64_per_query(name):
    scores = fitted(name).score(record())
    assert scores.shape == (Q,)
    assert scores.dtype == np.float64
    assert np.all(np.isfinite(scores))


@pytest.mark.parametrize("name", monitor_names())
def test_calibrate_is_the_higher_quantile_of_rollout_maxima(name):
    monitor = fitted(name)
    rollouts = [record(seed=s) for s in range(10, 15)]
    maxima = sorted(float(monitor.score(r).max()) for r in rollouts)
    assert len(set(maxima)) == 5  # distinct, so "higher" is distinguishable from the other methods
    # numpy "higher" at level p over n sorted values takes index ceil(p * (n - 1)): p=0.7, n=5 -> ceil(2.8) = 3.
    assert monitor.calibrate(rollouts, alpha=0.3) == pytest.approx(maxima[3])
    assert monitor.threshold_ == pytest.approx(maxima[3])
    assert monitor.calibrate(rollouts) == pytest.approx(maxima[4])  # alpha=0.05: ceil(3.8) = 4
    monitor.fit(reference())
    assert monitor.threshold_ is None  # refitting drops the threshold


@pytest.mark.parametrize("name", monitor_names())
@pytest.mark.parametrize(("condition", "success"), [("ood", True), ("id", False), ("ood", False)])
def test_calibrate_refuses_ood_or_failed_rollouts(name, condition, success):
    monitor = fitted(name)
    bad = record(seed=7, key="Task/s0/bad/7", condition=condition, success=success)
    with pytest.raises(ValueError, match="Task/s0/bad/7"):
        monitor.calibrate([record(seed=3), bad])
    assert monitor.threshold_ is None


@pytest.mark.parametrize("name", monitor_names())
def test_calibrate_refuses_bad_alpha_and_no_rollouts(name):
    monitor = fitted(name)
    with pytest.raises(ValueError, match="alpha"):
        monitor.calibrate([record()], alpha=1.0)
    with pytest.raises(ValueError, match="got 0"):
        monitor.calibrate([])


@pytest.mark.parametrize("name", monitor_names())
def test_score_before_fit_raises(name):
    with pytest.raises(RuntimeError, match="not fitted"):
        make_monitor(name, **PARAMS.get(name, {})).score(record())


@pytest.mark.parametrize("name", monitor_names())
def test_missing_needed_field_is_named(name):
    monitor = fitted(name)
    if not MONITORS[name].needs:
        # needs nothing optional: a rollout without samples, loss or tokens scores fine
        assert monitor.score(record(optional=False)).shape == (Q,)
    for field in MONITORS[name].needs:
        with pytest.raises(ValueError, match=field):
            monitor.score(replace(record(), **{field: None}))
        if hasattr(Reference, field):
            with pytest.raises(ValueError, match=field):
                make_monitor(name, **PARAMS.get(name, {})).fit(replace(reference(), **{field: None}))


def test_module_imports_no_policy_simulator_torch_or_ray():
    tree = ast.parse(Path(mon.__file__).read_text(encoding="utf-8"))
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    roots = {m.split(".")[0] for m in imported}
    assert not roots & {"torch", "ray", "mani_skill", "sapien"}
    assert {m for m in imported if m.startswith("tdagger_dist")} <= {"tdagger_dist.core", "tdagger_dist.core._validate"}


# -- registry --------------------------------------------------------------------------------------------------
def test_make_monitor_unknown_name_lists_the_choices():
    with pytest.raises(ValueError, match="unknown monitor 'nope'") as info:
        make_monitor("nope")
    for name in monitor_names():
        assert repr(name) in str(info.value)


def test_register_monitor_refuses_a_duplicate_name():
    with pytest.raises(ValueError, match="already registered"):

        @register_monitor("acc")
        class Again(Monitor):
            def _fit(self, ref):
                return None

            def _score(self, rollout):
                return np.zeros(len(rollout.query_steps))


def test_make_monitor_passes_parameters():
    assert make_monitor("crsail", k=3).k == 3
    with pytest.raises(ValueError, match="k=0"):
        make_monitor("crsail", k=0)


# -- hand-computed cases ---------------------------------------------------------------------------------------
def test_pca_input_residual_in_and_off_the_subspace():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(4, 4)))[0]  # orthonormal columns
    span, normal = basis[:, :2], basis[:, 2]
    centre = np.array([1.0, -2.0, 0.5, 3.0])
    obs = centre + rng.normal(size=(30, 2)) @ span.T  # (30, 4) in a 2-D affine subspace
    ref = Reference(obs=obs, bridge=np.zeros((30, 1)), chunk=np.zeros((30, 1, 1)))
    monitor = make_monitor("pca_input", rank=2).fit(ref)
    inside = centre + np.array([0.3, -1.2]) @ span.T
    off = inside - 0.7 * normal
    rollout = QueryRecord(
        key="k",
        condition="ood",
        success=False,
        length=2,
        execute=1,
        query_steps=np.array([0, 1]),
        obs=np.stack([inside, off]),
        bridge=np.zeros((2, 1)),
        chunk=np.zeros((2, 1, 1)),
    )
    np.testing.assert_allclose(monitor.score(rollout), [0.0, 0.7], atol=1e-9)


def test_pca_rank_must_be_below_min_n_dim():
    with pytest.raises(ValueError, match=r"rank=6 must be < min\(N=40, d=6\)"):
        make_monitor("pca_input", rank=6).fit(reference())
    with pytest.raises(ValueError, match=r"rank=8 must be < min\(N=40, d=8\)"):
        make_monitor("pca_action", rank=8).fit(reference())  # H * A = 8


def test_pca_action_scores_the_flattened_chunk():
    rng = np.random.default_rng(2)
    chunk = np.zeros((20, 2, 2))
    chunk[:, 0, 0] = rng.normal(size=20)  # only one of the H*A = 4 entries varies
    ref = Reference(obs=np.zeros((20, 1)), bridge=np.zeros((20, 1)), chunk=chunk)
    monitor = make_monitor("pca_action", rank=1).fit(ref)
    query = np.zeros((1, 2, 2))
    query[0, 0, 0], query[0, 1, 1] = 5.0, -2.0  # in-subspace entry plus an orthogonal offset of 2
    np.testing.assert_allclose(monitor.score(chunked_record(query, 1)), [2.0], atol=1e-9)


def _obs_record(obs):
    q = len(obs)
    return QueryRecord(
        key="k",
        condition="id",
        success=True,
        length=q,
        execute=1,
        query_steps=np.arange(q),
        obs=np.asarray(obs, dtype=np.float64),
        bridge=np.zeros((q, 1)),
        chunk=np.zeros((q, 1, 1)),
    )


def test_crsail_is_the_standardised_kth_neighbour_distance():
    # dim 0: 0, 1, 2, 3 (mean 1.5, population std sqrt(1.25)); dim 1 constant, so its std is floored at 1e-6.
    ref_obs = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    ref = Reference(obs=ref_obs, bridge=np.zeros((4, 1)), chunk=np.zeros((4, 1, 1)))
    sd = math.sqrt(1.25)
    rollout = _obs_record([[5.0, 0.0], [1.2, 0.0], [3.0, 1e-6]])
    k1 = make_monitor("crsail", k=1).fit(ref)
    np.testing.assert_allclose(k1.score(rollout), [2.0 / sd, 0.2 / sd, 1.0], rtol=1e-9)
    k2 = make_monitor("crsail", k=2).fit(ref)
    np.testing.assert_allclose(k2.score(rollout)[:2], [3.0 / sd, 0.8 / sd], rtol=1e-9)
    with pytest.raises(ValueError, match="k=5 must be <= the number of reference states N=4"):
        make_monitor("crsail", k=5).fit(ref)


@pytest.mark.parametrize(
    ("patience", "expected"),
    [(1, [1, 5, 1, 5, 5]), (2, [0, 1, 1, 1, 5]), (3, [0, 0, 1, 1, 1])],  # before `patience` queries: 0
)
def test_diff_dagger_holds_the_loss_for_patience_queries(patience, expected):
    rollout = _with_loss(np.array([1.0, 5.0, 1.0, 5.0, 5.0]))
    monitor = make_monitor("diff_dagger", patience=patience).fit(reference())
    np.testing.assert_array_equal(monitor.score(rollout), expected)


def _with_loss(loss):
    base = _obs_record(np.zeros((len(loss), 1)))
    return replace(base, loss=loss)


def test_diff_dagger_strict_threshold_needs_patience_consecutive_queries():
    monitor = make_monitor("diff_dagger", patience=2).fit(reference())
    scores = monitor.score(_with_loss(np.array([0.5, 3.0, 0.5, 3.0, 3.0])))
    assert list(scores > 2.0) == [False, False, False, False, True]
    assert monitor.score(_with_loss(np.array([9.0, 0.5])))[0] == 0.0  # one high first loss alone: no alarm


def test_overlap_needs_execute_below_the_chunk_length():
    with pytest.raises(ValueError, match=r"execute=4 must be < the chunk length H=4"):
        chunk_overlaps(np.zeros((3, 4, 2)), 4)
    prev, cur = chunk_overlaps(trajectory_chunks(), 2)
    assert prev.shape == cur.shape == (4, 2, 2)
    np.testing.assert_array_equal(prev, cur)


@pytest.mark.parametrize("name", ["acc", "stac_single"])
def test_overlap_monitors_refuse_no_overlap_and_uneven_queries(name):
    chunks = trajectory_chunks()
    ref = Reference(obs=np.zeros((2, 1)), bridge=np.zeros((2, 1)), chunk=chunks[:2])
    monitor = make_monitor(name).fit(ref)
    with pytest.raises(ValueError, match="execute=4 must be < the chunk length H=4"):
        monitor.score(chunked_record(chunks, 4))
    uneven = replace(chunked_record(chunks, 2), query_steps=np.array([0, 2, 5, 7, 9]))
    with pytest.raises(ValueError, match="queries 1 and 2 are 3 env steps apart"):
        monitor.score(uneven)
    with pytest.raises(ValueError, match=r"\(H, A\)=\(3, 2\)"):
        monitor.score(chunked_record(chunks[:, :3], 2))


def _disagreeing_chunks():
    """Trajectory chunks (H=4, Δ=2) with chunk 2's first action moved by (3, 4): only overlap 1-2 differs, by 5."""
    chunks = trajectory_chunks()
    chunks[2, 0] += [3.0, 4.0]
    return chunks


def _chunk_reference(chunks):
    return Reference(obs=np.zeros((len(chunks), 1)), bridge=np.zeros((len(chunks), 1)), chunk=chunks)


def test_acc_is_an_ema_of_the_mean_overlap_distance():
    chunks = trajectory_chunks()
    monitor = make_monitor("acc").fit(_chunk_reference(chunks))
    np.testing.assert_array_equal(monitor.score(chunked_record(chunks, 2)), np.zeros(5))
    d = 5.0 / 2  # |(3, 4)| = 5 on one of the 2 overlap steps, 0 on the other
    np.testing.assert_allclose(
        monitor.score(chunked_record(_disagreeing_chunks(), 2)), [0.0, 0.0, 0.1 * d, 0.09 * d, 0.081 * d]
    )
    half = make_monitor("acc", ema=0.5).fit(_chunk_reference(chunks))
    np.testing.assert_allclose(half.score(chunked_record(_disagreeing_chunks(), 2)), [0, 0, 1.25, 0.625, 0.3125])
    with pytest.raises(ValueError, match="ema=1.0"):
        make_monitor("acc", ema=1.0)


def test_stac_single_is_the_cumulative_squared_overlap_distance():
    chunks = trajectory_chunks()
    monitor = make_monitor("stac_single").fit(_chunk_reference(chunks))
    np.testing.assert_array_equal(monitor.score(chunked_record(chunks, 2)), np.zeros(5))
    np.testing.assert_allclose(monitor.score(chunked_record(_disagreeing_chunks(), 2)), [0, 0, 25, 25, 25])


def _stac_samples(shift_query=None):
    """(5, 2, 4, 2) samples: the trajectory chunk plus a per-sample offset constant over time (0 or (1, 0))."""
    chunks = trajectory_chunks()
    offsets = np.array([[0.0, 0.0], [1.0, 0.0]])  # (M=2, A)
    samples = chunks[:, None] + offsets[None, :, None, :]
    if shift_query is not None:
        samples[shift_query] += 1.0  # every entry of every sample of that query
    return chunks, samples


def test_stac_is_the_cumulative_biased_rbf_mmd():
    chunks, same = _stac_samples()
    monitor = make_monitor("stac", bandwidth=1.0).fit(_chunk_reference(chunks))
    np.testing.assert_allclose(monitor.score(chunked_record(chunks, 2, samples=same)), np.zeros(5), atol=1e-12)
    # X = {u, u + v}, Y = X + c on the flattened (2 steps x 2 dims) overlap: |v|^2 = 2, |c|^2 = 4, |v + c|^2 = 10,
    # |c - v|^2 = 2, k = exp(-d^2 / 2): MMD^2 = 2 mean K_xx - 2 mean K_xy = (2 + e^-1 - 2 e^-2 - e^-5) / 2.
    mmd2 = (2 + math.exp(-1) - 2 * math.exp(-2) - math.exp(-5)) / 2
    _, shifted = _stac_samples(shift_query=2)
    scores = monitor.score(chunked_record(chunks, 2, samples=shifted))
    np.testing.assert_allclose(scores, [0, 0, mmd2, 2 * mmd2, 2 * mmd2], rtol=1e-12)  # queries 2 and 3 both differ
    assert np.all(np.diff(scores) >= 0)


def test_stac_median_heuristic_bandwidth():
    # H = 2, A = 1: the Δ = 1 segments [0:1] are 0, 1, 3; pairwise distances 1, 3, 2, median 2.
    chunk = np.array([[[0.0], [9.0]], [[1.0], [9.0]], [[3.0], [9.0]]])
    ref = Reference(obs=np.zeros((3, 1)), bridge=np.zeros((3, 1)), chunk=chunk)
    monitor = make_monitor("stac").fit(ref)
    assert monitor.bandwidths_ == {1: pytest.approx(2.0)}
    flat = Reference(obs=np.zeros((3, 1)), bridge=np.zeros((3, 1)), chunk=np.zeros((3, 2, 1)))
    samples = np.zeros((3, 2, 2, 1))
    samples[:, 1] = 1.0
    rollout = chunked_record(np.zeros((3, 2, 1)), 1, samples=samples)
    with pytest.raises(ValueError, match="bandwidth for execute=1 is 0.0"):
        make_monitor("stac").fit(flat).score(rollout)


def _token_record(tokens):
    return replace(_obs_record(np.zeros((len(tokens), 1))), tokens=tokens)


def test_fidel_keeps_evenly_spaced_reference_sets_and_prefers_a_kept_one():
    rng = np.random.default_rng(4)
    tokens = rng.normal(size=(10, 3, 2))
    ref = Reference(obs=np.zeros((10, 1)), bridge=np.zeros((10, 1)), chunk=np.zeros((10, 1, 1)), tokens=tokens)
    monitor = make_monitor("fidel", n_ref=4).fit(ref)
    np.testing.assert_array_equal(monitor.ref_tokens_, tokens[[0, 3, 6, 9]])
    scores = monitor.score(_token_record(np.stack([tokens[3], tokens[3] + 5.0])))
    assert scores[0] < scores[1]
    # the score is min_k of POT's entropic OT cost (what ot.sinkhorn2 returns) on ot.dist / scale
    by_pair = [
        ot.sinkhorn2(ot.unif(3), ot.unif(3), ot.dist(tokens[3], r) / monitor.scale_, 0.05, method="sinkhorn_log")
        for r in monitor.ref_tokens_
    ]
    assert scores[0] == pytest.approx(min(by_pair), rel=1e-4)


def test_fidel_cost_scale_is_the_median_cross_cost():
    tokens = np.array([[[0.0]], [[1.0]], [[3.0]]])  # one 1-D token per set: squared costs 1, 9, 4 -> median 4
    ref = Reference(obs=np.zeros((3, 1)), bridge=np.zeros((3, 1)), chunk=np.zeros((3, 1, 1)), tokens=tokens)
    assert make_monitor("fidel").fit(ref).scale_ == pytest.approx(4.0)
    with pytest.raises(ValueError, match="n_ref=1"):
        make_monitor("fidel", n_ref=1)


def test_fidel_first_token_compares_only_the_patches_from_there_on():
    rng = np.random.default_rng(5)
    patches = rng.normal(size=(8, 4, 2))
    head = rng.normal(size=(8, 2, 2)) * 100.0  # the obs/instruction tokens, far apart between sets
    tokens = np.concatenate([head, patches], axis=1)  # (8, 6, 2): 2 leading tokens, then 4 patches
    ref = Reference(obs=np.zeros((8, 1)), bridge=np.zeros((8, 1)), chunk=np.zeros((8, 1, 1)), tokens=tokens)
    only = make_monitor("fidel", n_ref=8, first_token=2).fit(ref)
    np.testing.assert_array_equal(only.ref_tokens_, patches)
    query = np.concatenate([head[:1] + 50.0, patches[:1]], axis=1)  # another head, reference patches
    assert only.score(_token_record(query))[0] == pytest.approx(
        make_monitor("fidel", n_ref=8).fit(replace(ref, tokens=patches)).score(_token_record(patches[:1]))[0]
    )  # the leading tokens do not count
    with pytest.raises(ValueError, match="first_token=6 leaves no token of the 6 per set"):
        make_monitor("fidel", first_token=6).fit(ref)
    with pytest.raises(ValueError, match="first_token=-1 must be an integer >= 0"):
        make_monitor("fidel", first_token=-1)


# -- data validation -------------------------------------------------------------------------------------------
def test_query_record_refuses_mismatched_q():
    base = record()
    with pytest.raises(ValueError, match=r"obs has 7 rows .* expected 6"):
        replace(base, obs=np.zeros((Q + 1, OBS)))
    with pytest.raises(ValueError, match=r"loss has 5 rows .* expected 6"):
        replace(base, loss=np.zeros(Q - 1))
    with pytest.raises(ValueError, match="samples has shape"):
        replace(base, samples=np.zeros((Q, 1, H, A)))  # M = 1
    with pytest.raises(ValueError, match="samples has shape"):
        replace(base, samples=np.zeros((Q, M, H + 1, A)))  # H differs from the chunk's


def test_query_record_refuses_bad_values():
    base = record()
    with pytest.raises(ValueError, match="condition='both'"):
        replace(base, condition="both")
    obs = base.obs.copy()
    obs[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"obs must be finite, found nan at index \[2, 1\]"):
        replace(base, obs=obs)
    with pytest.raises(ValueError, match="execute=0"):
        replace(base, execute=0)
    with pytest.raises(ValueError, match="query_steps must be a non-empty 1-D integer array"):
        replace(base, query_steps=np.arange(Q) * 2.0)


def test_reference_refuses_mismatched_n():
    ref = reference()
    with pytest.raises(ValueError, match=r"Reference.chunk has 39 rows .* expected 40"):
        replace(ref, chunk=np.zeros((N - 1, H, A)))
    with pytest.raises(ValueError, match=r"Reference.tokens has 41 rows .* expected 40"):
        replace(ref, tokens=np.zeros((N + 1, T, W)))
