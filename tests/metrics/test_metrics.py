"""Tests for bayesrisk.metrics: hand-computed values, properties, and input errors."""
from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import bayesrisk.metrics.sparsification as metrics_module
from bayesrisk import metrics as M
from bayesrisk.metrics import (
    ause_score,
    coverage_score,
    d1_error,
    epe,
    get_scorer,
    mean_interval_width,
    mean_uncertainty,
    sparsification_curve,
)
from bayesrisk.nuq import NUQKernelRegressor

QUARTERS = [0.0, 0.25, 0.5, 0.75]


@contextmanager
def block_size(n):
    """Force the blocked accumulation path of the sparsification kernel on small inputs."""
    old = metrics_module._BLOCK
    metrics_module._BLOCK = n
    try:
        yield
    finally:
        metrics_module._BLOCK = old


def naive_curves(err, unc, fractions):
    """Per-step reference: remove floor(f n) highest-uncertainty pixels, ties in expectation."""
    err = np.asarray(err, float)
    unc = np.asarray(unc, float)
    n = err.size
    curve, oracle = [], []
    for f in fractions:
        k = n - int(np.floor(round(f * n, 9)))
        for key, out in ((unc, curve), (err, oracle)):
            v = np.sort(key)[k - 1]
            below = key < v
            tied = key == v
            s = err[below].sum() + (k - below.sum()) / tied.sum() * err[tied].sum()
            out.append(s / k)
    curve, oracle = np.array(curve), np.array(oracle)
    scale = err.mean()
    return curve / scale, oracle / scale


def trapz(y, x):
    y, x = np.asarray(y), np.asarray(x)
    return float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2)


# ----------------------------------------------------------------------------- EPE, D1
def test_epe_small_and_mask():
    y = np.array([[1.0, 2.0], [3.0, 4.0]])
    p = np.array([[1.5, 2.0], [1.0, 4.0]])
    assert epe(y, p) == pytest.approx((0.5 + 0 + 2 + 0) / 4)
    assert epe(y, p, mask=np.array([[True, True], [False, True]])) == pytest.approx(0.5 / 3)


def test_d1_small():
    y = np.array([10.0, 100.0, 50.0, 2.0])
    p = np.array([14.0, 104.0, 50.5, 6.0])
    # 10: |e|=4 > 3 and > 0.5 -> bad; 100: 4 > 3 but not > 5 -> good; 50: good; 2: bad
    assert d1_error(y, p) == pytest.approx(0.5)
    assert d1_error(y, p, abs_thresh=5.0) == 0.0
    assert d1_error(y, p, rel_thresh=0.0) == pytest.approx(0.75)
    assert d1_error(y, p, mask=[False, True, True, True]) == pytest.approx(1 / 3)


def test_nan_outside_mask_is_ignored_inside_is_error():
    y = np.array([1.0, np.nan, 3.0])
    p = np.array([1.0, 2.0, 4.0])
    assert epe(y, p, mask=[True, False, True]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="y_true contains NaN"):
        epe(y, p)


# ----------------------------------------------------------------------------- sparsification
def test_sparsification_hand_computed_reversed():
    # errors 1..4, uncertainty reversed: removing the most uncertain removes the smallest error
    fr, curve, oracle = sparsification_curve(
        np.zeros(4), [1.0, 2.0, 3.0, 4.0], [4, 3, 2, 1], fractions=QUARTERS)
    np.testing.assert_allclose(curve, [1.0, 1.2, 1.4, 1.6])
    np.testing.assert_allclose(oracle, [1.0, 0.8, 0.6, 0.4])
    # 0.25 * [(0 + .4) + (.4 + .8) + (.8 + 1.2)] / 2
    assert ause_score(np.zeros(4), [1.0, 2.0, 3.0, 4.0], [4, 3, 2, 1],
                      fractions=QUARTERS) == pytest.approx(0.45)


def test_sparsification_hand_computed_with_tie():
    # errors 1,2,3,4; uncertainties 0,1,1,2 (errors 2 and 3 tied).
    # keep 2: error 1 + half of (2 + 3) = 3.5 -> mean 1.75; normalised by EPE 2.5 -> 0.7
    y, p, u = np.zeros(4), np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.0, 1.0, 1.0, 2.0])
    res = sparsification_curve(y, p, u, fractions=QUARTERS)
    np.testing.assert_allclose(res.curve, [1.0, 0.8, 0.7, 0.4])
    np.testing.assert_allclose(res.oracle, [1.0, 0.8, 0.6, 0.4])
    assert res.ause == pytest.approx(0.025)
    assert ause_score(y, p, u, fractions=QUARTERS) == pytest.approx(0.025)
    # the tied pair swapped in the input gives the same result
    assert ause_score(y, p[[0, 2, 1, 3]], u, fractions=QUARTERS) == pytest.approx(0.025)


def test_five_elements_unnormalised_squared():
    # errors e = [3, 1, 4, 1, 5] -> squared 9, 1, 16, 1, 25; uncertainty ranks 2, 0, 4, 1, 3
    e = np.array([3.0, 1.0, 4.0, 1.0, 5.0])
    u = np.array([2.0, 0.0, 4.0, 1.0, 3.0])
    fr = [0.0, 0.2, 0.4, 0.6, 0.8]
    res = sparsification_curve(np.zeros(5), e, u, fractions=fr, error="squared", normalize=False)
    # order by u: 1, 1, 9, 25, 16 ; keep 5,4,3,2,1
    np.testing.assert_allclose(res.curve, [52 / 5, 36 / 4, 11 / 3, 2 / 2, 1 / 1])
    # sorted squared errors: 1, 1, 9, 16, 25
    np.testing.assert_allclose(res.oracle, [52 / 5, 27 / 4, 11 / 3, 1.0, 1.0])
    expected = trapz(res.curve - res.oracle, fr)
    assert ause_score(np.zeros(5), e, u, fractions=fr, error="squared",
                      normalize=False) == pytest.approx(expected)
    assert expected == pytest.approx(0.2 * ((9 - 6.75) / 2 + (9 - 6.75) / 2))


def test_default_fractions_and_start_at_one():
    rng = np.random.default_rng(0)
    y, p, u = rng.random(50), rng.random(50), rng.random(50)
    fr, curve, oracle = sparsification_curve(y, p, u)
    np.testing.assert_allclose(fr, np.arange(100) / 100)
    assert curve[0] == 1.0 and oracle[0] == 1.0


def test_fraction_rounding_removes_exact_count():
    # 0.29 * 100 = 28.999999999999996 in floating point: must still remove 29 pixels
    e = np.arange(1.0, 101.0)
    fr, curve, oracle = sparsification_curve(np.zeros(100), e, e, fractions=[0.0, 0.29],
                                             normalize=False)
    assert oracle[1] == pytest.approx(np.mean(e[:71]))


def test_perfect_uncertainty_gives_exact_zero():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(30, 40))
    p = y + rng.normal(size=(30, 40))
    err = np.abs(p - y)
    assert ause_score(y, p, err) == 0.0
    assert ause_score(y, p, np.exp(err)) == 0.0
    # ties in the error (rounded prediction errors) too
    p_round = y + np.round(p - y, 1)
    assert ause_score(y, p_round, np.abs(p_round - y) ** 2) == 0.0


def test_reversed_uncertainty_is_positive_and_worse_than_random():
    rng = np.random.default_rng(2)
    y = rng.normal(size=2000)
    p = y + rng.normal(size=2000)
    err = np.abs(p - y)
    rand = ause_score(y, p, rng.random(2000))
    rev = ause_score(y, p, -err)
    assert rev > rand > 0.0


def test_matches_naive_reference_with_ties():
    rng = np.random.default_rng(3)
    y = np.zeros(257)
    p = rng.integers(0, 6, 257).astype(float)
    u = rng.integers(0, 8, 257).astype(float)
    fr = np.arange(100) / 100
    res = sparsification_curve(y, p, u)
    c_ref, o_ref = naive_curves(np.abs(p), u, fr)
    np.testing.assert_allclose(res.curve, c_ref, rtol=1e-12)
    np.testing.assert_allclose(res.oracle, o_ref, rtol=1e-12)


@pytest.mark.parametrize("block", [1, 3, 16])
def test_blocked_path_matches_single_block(block):
    rng = np.random.default_rng(7)
    y = np.zeros(101)
    p = rng.integers(0, 5, 101).astype(float)
    u = rng.integers(0, 9, 101).astype(float)
    ref = sparsification_curve(y, p, u)
    c_ref, o_ref = naive_curves(np.abs(p), u, np.arange(100) / 100)
    with block_size(block):
        res = sparsification_curve(y, p, u)
        assert ause_score(y, p, np.abs(p) ** 2) == 0.0
        assert ause_score(y, p, u) == pytest.approx(ref.ause, rel=1e-12)
    np.testing.assert_allclose(res.curve, ref.curve, rtol=1e-12)
    np.testing.assert_allclose(res.oracle, ref.oracle, rtol=1e-12)
    np.testing.assert_allclose(res.curve, c_ref, rtol=1e-12)
    np.testing.assert_allclose(res.oracle, o_ref, rtol=1e-12)


def test_zero_error_gives_zero_curves():
    y = np.ones(10)
    res = sparsification_curve(y, y, np.arange(10))
    assert np.all(res.curve == 0) and np.all(res.oracle == 0)
    assert ause_score(y, y, np.arange(10)) == 0.0


def test_single_pixel():
    assert ause_score([0.0], [1.0], [0.3]) == 0.0


# ----------------------------------------------------------------------------- groups, masks
def test_groups_pixel_weighted_mean_and_none():
    rng = np.random.default_rng(4)
    y1, p1, u1 = rng.random(40), rng.random(40), rng.random(40)
    y2, p2, u2 = rng.random(10), rng.random(10), rng.random(10)
    a1, a2 = ause_score(y1, p1, u1), ause_score(y2, p2, u2)
    y, p, u = (np.concatenate(v) for v in ((y1, y2), (p1, p2), (u1, u2)))
    g = np.repeat([7, 3], [40, 10])
    assert ause_score(y, p, u, groups=g) == pytest.approx((40 * a1 + 10 * a2) / 50)
    assert ause_score(y, p, u, groups=g, reduction="mean") == pytest.approx((a1 + a2) / 2)
    # "none": ascending label order (3 first)
    np.testing.assert_allclose(ause_score(y, p, u, groups=g, reduction="none"), [a2, a1])
    # shuffled input: same per-group values
    perm = rng.permutation(50)
    np.testing.assert_allclose(
        ause_score(y[perm], p[perm], u[perm], groups=g[perm], reduction="none"), [a2, a1])


def test_groups_per_image_of_stack_and_mask():
    rng = np.random.default_rng(5)
    y, p, u = rng.random((3, 6, 7)), rng.random((3, 6, 7)), rng.random((3, 6, 7))
    mask = rng.random((3, 6, 7)) > 0.3
    per = [ause_score(y[i], p[i], u[i], mask=mask[i]) for i in range(3)]
    counts = mask.reshape(3, -1).sum(1)
    got = ause_score(y, p, u, groups=np.arange(3), mask=mask)
    assert got == pytest.approx(np.dot(per, counts) / counts.sum())
    full = np.broadcast_to(np.arange(3)[:, None, None], y.shape)
    assert ause_score(y, p, u, groups=full, mask=mask) == pytest.approx(got)


def test_mask_equals_subset():
    rng = np.random.default_rng(6)
    y, p, u = rng.random((8, 9)), rng.random((8, 9)), rng.random((8, 9))
    mask = rng.random((8, 9)) > 0.5
    y_nan = np.where(mask, y, np.nan)
    assert ause_score(y_nan, p, u, mask=mask) == pytest.approx(
        ause_score(y[mask], p[mask], u[mask]))
    res = sparsification_curve(y, p, u, mask=mask.astype(int))
    np.testing.assert_allclose(res.curve, sparsification_curve(y[mask], p[mask], u[mask]).curve)


# ----------------------------------------------------------------------------- properties


@st.composite
def problems(draw):
    """Errors and uncertainties with many ties (small integer values)."""
    n = draw(st.integers(1, 40))
    elems = st.integers(0, 6).map(float)
    err = draw(arrays(np.float64, n, elements=elems))
    unc = draw(arrays(np.float64, n, elements=elems))
    perm = draw(st.permutations(range(n)))
    steps = draw(st.integers(2, 20))
    return err, unc, np.array(perm, dtype=int), steps


@settings(max_examples=80, deadline=None)
@given(problems(), st.sampled_from([2, 5, 1 << 16]))
def test_property_permutation_and_monotone_invariance(prob, block):
    err, unc, perm, steps = prob
    y = np.zeros_like(err)
    base = ause_score(y, err, unc, n_steps=steps)
    with block_size(block):
        assert ause_score(y, err[perm], unc[perm], n_steps=steps) == pytest.approx(
            base, rel=1e-12, abs=1e-12)
    for transform in (lambda u: np.exp(u), lambda u: u ** 3 + 2 * u - 5, lambda u: -1 / (1 + u)):
        assert ause_score(y, err, transform(unc), n_steps=steps) == pytest.approx(
            base, rel=1e-12, abs=1e-12)


@settings(max_examples=80, deadline=None)
@given(problems(), st.sampled_from([3, 1 << 16]))
def test_property_curve_above_oracle_and_ause_nonnegative(prob, block):
    err, unc, _, steps = prob
    y = np.zeros_like(err)
    with block_size(block):
        res = sparsification_curve(y, err, unc, n_steps=steps)
        assert np.all(res.curve >= res.oracle - 1e-12)
        assert ause_score(y, err, unc, n_steps=steps) >= -1e-12
        # the perfect ranking (or a strictly increasing transform of it) is the oracle
        assert ause_score(y, err, err, n_steps=steps) == 0.0
        assert ause_score(y, err, np.sqrt(err) + 1, n_steps=steps) == 0.0


@settings(max_examples=50, deadline=None)
@given(problems())
def test_property_matches_naive(prob):
    err, unc, _, steps = prob
    if err.sum() == 0:
        return
    fr = np.arange(steps) / steps
    res = sparsification_curve(np.zeros_like(err), err, unc, n_steps=steps)
    c_ref, o_ref = naive_curves(err, unc, fr)
    np.testing.assert_allclose(res.curve, c_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res.oracle, o_ref, rtol=1e-10, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 30),
              elements=st.floats(-100, 100, allow_nan=False)),
       st.floats(0, 10), st.floats(0, 10))
def test_property_coverage_in_unit_interval(y, shift, width):
    lo = y - shift
    hi = lo + width
    cov = coverage_score(y, lo, hi)
    assert 0.0 <= cov <= 1.0
    assert mean_interval_width(lo, hi) >= 0.0


# ----------------------------------------------------------------------------- intervals
def test_coverage_ci95_width():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    lo = np.array([0.0, 2.5, 2.0, 4.0])
    hi = np.array([2.0, 3.0, 4.0, 5.0])
    assert coverage_score(y, lo, hi) == 0.75  # bounds inclusive (4 in [4, 5])
    assert coverage_score(y, lo, hi, mask=[False, True, True, True]) == pytest.approx(2 / 3)
    assert coverage_score(y, lo, hi, sample_weight=[1, 3, 0, 0]) == pytest.approx(0.25)
    assert mean_interval_width(lo, hi) == pytest.approx((2 + 0.5 + 2 + 1) / 4)
    assert coverage_score(y, np.full(4, -np.inf), np.full(4, np.inf)) == 1.0


def test_mean_uncertainty():
    assert mean_uncertainty([[1.0, 3.0], [2.0, 9.0]], mask=[[1, 1], [1, 0]]) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="negative"):
        mean_uncertainty([1.0, -1.0])


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: epe(np.zeros(3), np.zeros(4)), "shape mismatch: y_pred"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), np.zeros(4)), "shape mismatch: uncertainty"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), [0, np.nan, 1]), "uncertainty contains NaN"),
        (lambda: ause_score(np.zeros(3), [0, np.inf, 1], np.zeros(3)), "y_pred contains"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), np.zeros(3), mask=np.zeros(3, bool)),
         "mask selects nothing"),
        (lambda: epe([], []), "empty"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), np.zeros(3), mask=np.ones(4, bool)),
         "shape mismatch: mask"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), np.zeros(3), reduction="sum"), "reduction"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), np.zeros(3), error="l1"), "error must"),
        (lambda: ause_score(np.zeros(3), np.zeros(3), np.zeros(3), n_steps=1), "n_steps"),
        (lambda: sparsification_curve(np.zeros(3), np.zeros(3), np.zeros(3), fractions=[0, 1.0]),
         r"\[0, 1\)"),
        (lambda: sparsification_curve(np.zeros(3), np.zeros(3), np.zeros(3),
                                      fractions=[0.5, 0.2]), "increasing"),
        (lambda: ause_score(np.zeros(4), np.zeros(4), np.zeros(4), groups=[0, 1]),
         "shape mismatch: groups"),
        (lambda: coverage_score([1.0, 2.0], [0.0, 3.0], [2.0, 2.5]), "lower > upper"),
        (lambda: mean_interval_width([0.0], [1.0, 2.0]), "shape mismatch: upper"),
        (lambda: d1_error([1.0], [1.0], abs_thresh=-1), "non-negative"),
        (lambda: coverage_score([1.0], [0.0], [2.0], sample_weight=[-1.0]), "sample_weight"),
    ],
)
def test_clear_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_type_errors():
    with pytest.raises(TypeError, match="uncertainty must be a numeric"):
        ause_score([0.0, 1.0], [0.0, 1.0], ["a", "b"])
    with pytest.raises(TypeError, match="mask must be a boolean"):
        epe([0.0], [0.0], mask=[0.5])


RNG = np.random.default_rng(0)


X = RNG.normal(size=(40, 3))


Y = X[:, 0] + 0.1 * RNG.normal(size=40)


def _with(a, idx, value):
    a = np.array(a, dtype=np.float64)
    a[idx] = value
    return a


pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


# --------------------------------------------------------------------------- bad inputs to the metrics and scorers
A = RNG.normal(size=50)
B = A + 0.1
U = np.abs(RNG.normal(size=50)) + 0.01
NAN_A = _with(A, 0, np.nan)


@pytest.mark.parametrize("fn", [M.epe, M.d1_error])
def test_error_metrics_bad_inputs(fn):
    with pytest.raises(ValueError, match="y_pred contains NaN or infinite values at 1 of 50"):
        fn(A, NAN_A)
    with pytest.raises(ValueError, match="y_true contains NaN or infinite"):
        fn(_with(A, 3, np.inf), B)
    with pytest.raises(ValueError, match=r"shape mismatch: y_pred has shape \(49,\) but y_true has shape \(50,\)"):
        fn(A, B[:-1])
    with pytest.raises(ValueError, match="no valid entries: y_true is empty"):
        fn(A[:0], B[:0])
    with pytest.raises(ValueError, match="no valid entries: mask selects nothing"):
        fn(A, B, mask=np.zeros(50, bool))
    with pytest.raises(TypeError, match="y_true must be a numeric array, got dtype object"):
        fn(A.astype(object), B)
    with pytest.raises(TypeError, match="y_true must be a numeric array, got dtype <U1"):
        fn(np.array(["a"] * 50), B)
    with pytest.raises(TypeError, match="mask must be a boolean array"):
        fn(A, B, mask=np.ones(50))
    # NaN under a False mask is fine: the documented way to exclude unknown ground truth
    assert np.isfinite(fn(NAN_A, B, mask=~np.isnan(NAN_A)))
    assert np.isfinite(fn(A.astype(np.float16), B.astype(np.float16)))


def test_ause_bad_inputs():
    with pytest.raises(ValueError, match="uncertainty contains NaN at 1 of 50"):
        M.ause_score(A, B, NAN_A)
    with pytest.raises(ValueError, match=r"shape mismatch: uncertainty has shape \(3,\)"):
        M.ause_score(A, B, U[:3])
    with pytest.raises(ValueError, match="no valid entries"):
        M.ause_score(A[:0], B[:0], U[:0])
    # documented: +inf uncertainty is allowed (ranked most uncertain); one sample and constant errors give 0
    assert np.isfinite(M.ause_score(A, B + RNG.normal(size=50), _with(U, 0, np.inf)))
    assert M.ause_score(A[:1], B[:1], U[:1]) == 0.0
    assert M.ause_score(A, A, U) == 0.0


def test_interval_metrics_bad_inputs():
    with pytest.raises(ValueError, match="y_true contains NaN or infinite"):
        M.coverage_score(NAN_A, B - 1, B + 1)
    with pytest.raises(ValueError, match="lower > upper at 50 of 50"):
        M.coverage_score(A, B + 1, B - 1)
    with pytest.raises(ValueError, match=r"shape mismatch: upper has shape \(2,\)"):
        M.coverage_score(A, B, B[:2])
    with pytest.raises(ValueError, match="lower contains NaN"):
        M.mean_interval_width(NAN_A, B)
    with pytest.raises(ValueError, match="uncertainty has 50 negative values"):
        M.mean_uncertainty(-U)
    with pytest.raises(ValueError, match="uncertainty contains NaN"):
        M.mean_uncertainty(NAN_A)


@pytest.mark.parametrize("scorer", ["ause_total", "ause_model", "coverage95", "calibration95", "interval_width95"])
def test_scorers_reject_nan_targets(scorer):
    try:
        s = get_scorer(scorer)
    except (KeyError, ValueError):
        pytest.skip(f"no scorer {scorer!r}")
    est = NUQKernelRegressor(n_neighbors=5).fit(X, Y)
    if scorer.startswith("interval_width"):  # documented: y is not used by the width scorer
        assert np.isfinite(s(est, X, _with(Y, 0, np.nan)))
        return
    with pytest.raises(ValueError, match="NaN"):
        s(est, X, _with(Y, 0, np.nan))
    with pytest.raises(ValueError, match="shape mismatch|inconsistent"):
        s(est, X, Y[:-1])


# --------------------------------------------------------------------------- properties on continuous data: invariance, bounds, weighted coverage
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def continuous_problems(draw):
    n = draw(st.integers(2, 60))
    y = draw(arrays(np.float64, n, elements=finite))
    p = draw(arrays(np.float64, n, elements=finite))
    # uncertainties on a grid: transforms that are strictly monotone in exact arithmetic stay
    # strictly monotone in floating point (no two values collapse to one)
    u = draw(arrays(np.float64, n, elements=st.integers(-400, 400).map(lambda k: k / 8)))
    perm = np.array(draw(st.permutations(range(n))))
    return y, p, u, perm


@settings(max_examples=60, deadline=None)
@given(continuous_problems())
def test_ause_invariant_to_monotone_transforms_and_permutations(prob):
    y, p, u, perm = prob
    base = ause_score(y, p, u)
    assert np.isfinite(base)
    assert ause_score(y[perm], p[perm], u[perm]) == pytest.approx(base, rel=1e-9, abs=1e-12)
    for f in (lambda v: np.exp(v / 10), lambda v: 3 * v + 7, lambda v: np.arctan(v / 10), lambda v: v ** 3):
        assert ause_score(y, p, f(u)) == pytest.approx(base, rel=1e-9, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(continuous_problems(), st.booleans())
def test_ause_bounds(prob, normalize):
    """0 <= AUSE <= the area under the curve itself, which is <= max|e| / mean|e| when normalised."""
    y, p, u, _ = prob
    err = np.abs(p - y)
    res = sparsification_curve(y, p, u, normalize=normalize)
    ause = ause_score(y, p, u, normalize=normalize)
    assert ause >= -1e-12
    assert np.all(res.curve >= res.oracle - 1e-9)
    if err.max() > 0:
        bound = err.max() / err.mean() if normalize else err.max()
        assert ause <= bound + 1e-9
        assert np.all(res.curve <= bound * (1 + 1e-9))
        if normalize:
            assert res.curve[0] == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 30), elements=finite), st.floats(0, 100), st.floats(0, 100),
       st.integers(0, 2**31 - 1))
def test_weighted_coverage_in_unit_interval(y, shift, width, seed):
    w = np.random.default_rng(seed).random(len(y)) + 1e-3
    cov = coverage_score(y, y - shift, y - shift + width, sample_weight=w)
    assert 0.0 <= cov <= 1.0
