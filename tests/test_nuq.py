import math
import pickle
import warnings
from importlib.util import find_spec

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import GridSearchCV
from sklearn.neighbors import NearestNeighbors
from sklearn.utils.estimator_checks import parametrize_with_checks

from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.neighbors import SklearnNeighbors, TorchBruteForce
from bayesrisk.nuq import KNN_RULE_RATIO, NUQKernelRegressor, TruncationWarning

pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


# One expected failure, by design: with a truncated kernel (k neighbours) a repeated
# sample takes several neighbour slots while a weight of 2 takes one, and the "knn"
# bandwidth rule reads neighbour distances that repeats change. (The compact
# Epanechnikov configuration happens to pass: its far neighbours weigh exactly 0.)
SAMPLE_WEIGHT_XFAIL = {
    "check_sample_weight_equivalence_on_dense_data":
        "a repeated sample fills several of the k neighbour slots, a weighted one fills one",
}


@parametrize_with_checks([
    NUQKernelRegressor(),
    NUQKernelRegressor(kernel="epanechnikov", bandwidth="scott", n_neighbors=5),
    NUQKernelRegressor(kernel="poly", degree=2, algorithm="kd_tree"),
], expected_failed_checks=lambda est: {} if est.kernel == "epanechnikov" else SAMPLE_WEIGHT_XFAIL)
def test_sklearn_compatible(estimator, check):
    check(estimator)


def _data(n=200, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    y = np.sin(X[:, 0]) + 0.5 * X[:, 1] + 0.1 * rng.normal(size=n)
    return X, y


def _naive(X, y, Q, kernel, h, k, prior, degree=3, gamma=None, coef0=1.0,
           scale="effective_count", sw=None):
    """Direct float64 implementation of docs/algorithms.md section 3 (small problems)."""
    d = X.shape[1]
    sw = np.ones(len(y)) if sw is None else np.asarray(sw, dtype=float)
    ybar = np.average(y, weights=sw)
    v = np.average((y - ybar) ** 2, weights=sw)
    out = []
    for q in Q:
        sq = (((X - q) / h) ** 2).sum(1)
        nb = np.argsort(sq, kind="stable")[:k]
        if kernel == "rbf":
            w, c = np.exp(-sq[nb] / 2), 2.0 ** (-d / 2)
        elif kernel == "epanechnikov":
            w, c = np.maximum(0, 1 - sq[nb]), 4.0 / (d + 4)
        else:
            g = 1.0 / d if gamma is None else gamma
            w, c = np.maximum(g * X[nb] @ q + coef0, 0) ** degree, 1.0
        if scale == "effective_count":
            c = 1.0
        w = w * sw[nb]
        S = w.sum() + prior
        mean = (w @ y[nb] + prior * ybar) / S
        var = (w @ (y[nb] - mean) ** 2 + prior * (v + (ybar - mean) ** 2)) / S
        out.append((mean, var, c * var / S))
    return np.array(out).T


@pytest.mark.parametrize("scale", ["effective_count", "asymptotic"])
@pytest.mark.parametrize("kernel,h,k,prior", [
    ("rbf", 0.7, 15, 0.0), ("rbf", 0.3, 40, 1e-3), ("rbf", 2.0, 60, 0.5),
    ("epanechnikov", 1.5, 25, 1e-3), ("epanechnikov", 3.0, 60, 0.0),
    ("poly", 1.0, 10, 1e-3),
])
def test_matches_naive_float64(kernel, h, k, prior, scale):
    X, y = _data(60)
    Q = np.random.default_rng(1).normal(size=(25, 3))
    est = NUQKernelRegressor(kernel=kernel, bandwidth=h, n_neighbors=k, prior_count=prior,
                             degree=2, variance_scale=scale).fit(X, y)
    res = est.predict_uncertainty(Q)
    assert isinstance(res, UncertaintyDecomposition)
    mean, var, tau2 = _naive(X, y, Q, kernel, h, k, prior, degree=2, scale=scale)
    np.testing.assert_allclose(res.mean, mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res.data, var, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.model, tau2, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(res.model_bound, 2 * np.sqrt(2 / np.pi * tau2), rtol=1e-9)
    np.testing.assert_allclose(est.predict(Q), mean, rtol=1e-10, atol=1e-12)
    _, std = est.predict(Q, return_std=True)
    np.testing.assert_allclose(std, np.sqrt(var + tau2), rtol=1e-9)


def test_hand_checked_two_points():
    # two points at 0 and 1, query at 0, h = 1, RBF, d = 1, no prior:
    # w = (1, e^-1/2), S = 1 + e^-1/2, g = e^-1/2 / S, sigma^2 = g (1 - g),
    # tau^2 = sigma^2 / S (default), 2^-1/2 sigma^2 / S (asymptotic constant, d = 1)
    est = NUQKernelRegressor(bandwidth=1.0, n_neighbors=2, prior_count=0.0).fit(
        [[0.0], [1.0]], [0.0, 1.0])
    res = est.predict_uncertainty([[0.0]])
    S = 1 + math.exp(-0.5)
    g = math.exp(-0.5) / S
    assert res.mean[0] == pytest.approx(g)
    assert res.data[0] == pytest.approx(g * (1 - g))
    assert res.model[0] == pytest.approx(g * (1 - g) / S)
    assert est.kernel_mass([[0.0]])[0] == pytest.approx(math.log(S))
    asym = est.set_params(variance_scale="asymptotic").fit([[0.0], [1.0]], [0.0, 1.0])
    assert asym.predict_uncertainty([[0.0]]).model[0] == pytest.approx(
        2 ** -0.5 * g * (1 - g) / S)


def test_per_dimension_bandwidth_and_rules():
    X, y = _data(80)
    h = np.array([0.5, 1.0, 2.0])
    est = NUQKernelRegressor(bandwidth=h, n_neighbors=30, prior_count=0).fit(X, y)
    mean, var, tau2 = _naive(X, y, X[:10] + 0.05, "rbf", h, 30, 0.0)
    np.testing.assert_allclose(est.predict(X[:10] + 0.05), mean, rtol=1e-10)
    for rule in ("scott", "silverman"):
        est = NUQKernelRegressor(bandwidth=rule).fit(X, y)
        assert est.bandwidth_.shape == (3,) and np.all(est.bandwidth_ > 0)
    scott = NUQKernelRegressor(bandwidth="scott").fit(X, y).bandwidth_
    np.testing.assert_allclose(scott, X.std(0, ddof=1) * 80 ** (-1 / 7))


@pytest.mark.parametrize("bandwidth", [1e-3, 1e-2, 1.0, 1e2, 1e3])
def test_finite_in_512_dimensions(bandwidth):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 512)).astype(np.float32)
    y = rng.normal(size=300) * 3 + 10
    Q = np.vstack([rng.normal(size=(20, 512)), X[:5], 1e3 + rng.normal(size=(5, 512))])
    est = NUQKernelRegressor(bandwidth=bandwidth).fit(X, y)
    res = est.predict_uncertainty(Q)
    for part in (res.mean, res.data, res.model, res.model_bound):
        assert np.all(np.isfinite(part))
    assert np.all(res.data >= 0) and np.all(res.model >= 0)
    if bandwidth >= 1e2:  # every weight ~1: mean of the 20 neighbours
        _, idx = est.neighbors_.kneighbors(Q / bandwidth, 20)
        np.testing.assert_allclose(res.mean[:20], y[idx[:20]].mean(1), rtol=1e-3)
    # far queries: prior dominates, model variance at its bound c v / p_N
    far = res.model[-5:]
    bound = math.exp(est.log_variance_constant_) * est.y_var_ / est.prior_count
    assert np.all(far <= bound * (1 + 1e-9)) and np.all(far > 0.5 * bound)


def test_far_queries_finite_and_uncertain():
    X, y = _data(300, d=2)
    for kernel in ("rbf", "epanechnikov", "poly"):
        est = NUQKernelRegressor(kernel=kernel, bandwidth=0.5).fit(X, y)
        far = est.predict_uncertainty(np.array([[1e6, -1e6], [50.0, 50.0]]))
        near = est.predict_uncertainty(X[:20])
        assert all(np.all(np.isfinite(p)) for p in (far.mean, far.data, far.model))
        if kernel != "poly":  # the polynomial kernel is not local
            np.testing.assert_allclose(far.mean, y.mean(), rtol=1e-6)
            assert far.model.min() > 100 * np.median(near.model)
    # zero mass with no prior (compact kernel): documented fallback
    est = NUQKernelRegressor(kernel="epanechnikov", bandwidth=0.5, prior_count=0).fit(X, y)
    res = est.predict_uncertainty([[50.0, 50.0]])
    assert res.mean[0] == pytest.approx(y.mean()) and np.isinf(res.model[0])


def test_model_uncertainty_detects_far_points():
    rng = np.random.default_rng(0)
    d = 8
    X = rng.normal(size=(2000, d))
    y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=2000)
    Xin = rng.normal(size=(300, d))
    Xout = rng.normal(size=(300, d))
    Xout[:, 0] += 6.0
    est = NUQKernelRegressor(bandwidth="scott").fit(X, y)
    u = np.concatenate([est.predict_uncertainty(Xin).model, est.predict_uncertainty(Xout).model])
    auroc = roc_auc_score(np.r_[np.zeros(300), np.ones(300)], u)
    assert auroc >= 0.95, auroc  # measured 0.9997


def _tau2_slope(h, k_of_n):
    ns = [500, 1000, 2000, 4000, 8000]
    med = []
    q = np.linspace(0.2, 0.8, 100)[:, None]
    for n in ns:
        rng = np.random.default_rng(n)
        X = rng.uniform(0, 1, (n, 1))
        y = np.sin(6 * X[:, 0]) + 0.2 * rng.normal(size=n)
        est = NUQKernelRegressor(bandwidth=h, n_neighbors=k_of_n(n), prior_count=0).fit(X, y)
        med.append(np.median(est.predict_uncertainty(q).model))
    return np.polyfit(np.log(ns), np.log(med), 1)[0]


def test_model_variance_shrinks_like_one_over_n():
    # k grows with N so the k-th neighbour (at ~k/(2N) = 5h) carries negligible weight
    slope = _tau2_slope(0.02, lambda n: int(10 * 0.02 * n) + 1)
    assert -1.15 < slope < -0.85, slope  # measured -0.99
    # with a fixed k = 20 truncation dominates: tau^2 -> c sigma^2 / 20, slope ~ 0
    slope_fixed = _tau2_slope(0.02, lambda n: 20)
    assert slope_fixed > -0.3, slope_fixed  # measured -0.08


def test_truncation_warning_and_ratio():
    X, y = _data(500)
    with pytest.warns(TruncationWarning, match="n_neighbors"):
        est = NUQKernelRegressor(bandwidth=10.0).fit(X, y)
    assert est.truncation_ratio_ > 0.9
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncationWarning)
        est = NUQKernelRegressor(bandwidth=0.05, n_neighbors=10).fit(X, y)
    assert est.truncation_ratio_ < 0.05


def test_clone_pickle_roundtrip():
    X, y = _data(150)
    est = NUQKernelRegressor(bandwidth=np.array([0.5, 1.0, 2.0]), n_neighbors=7).fit(X, y)
    est2 = pickle.loads(pickle.dumps(est))
    r1, r2 = est.predict_uncertainty(X), est2.predict_uncertainty(X)
    np.testing.assert_array_equal(r1.mean, r2.mean)
    np.testing.assert_array_equal(r1.model, r2.model)
    c = clone(est)
    assert not hasattr(c, "bandwidth_")
    np.testing.assert_array_equal(c.fit(X, y).predict(X), r1.mean)


def test_backends_chunks_and_jobs_agree():
    X, y = _data(3000, d=5)
    Q = np.random.default_rng(3).normal(size=(257, 5))
    ref = NUQKernelRegressor(n_neighbors=9, algorithm="brute").fit(X, y).predict_uncertainty(Q)
    for params in [dict(algorithm="torch", batch_size=50, n_jobs=2), dict(algorithm="auto"),
                   dict(algorithm="kd_tree"), dict(algorithm="ball_tree"),
                   dict(algorithm=NearestNeighbors(algorithm="kd_tree")),
                   dict(algorithm=TorchBruteForce(index_block=512, query_block=64))]:
        res = NUQKernelRegressor(n_neighbors=9, **params).fit(X, y).predict_uncertainty(Q)
        np.testing.assert_allclose(res.mean, ref.mean, rtol=1e-12)
        np.testing.assert_allclose(res.model, ref.model, rtol=1e-10)


def test_torch_backend_exact_selection():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20000, 16)) + 100.0  # far from the origin: centring matters
    Q = X[:300] + 1e-3 * rng.normal(size=(300, 16))
    sq, idx = TorchBruteForce(index_block=4096, query_block=128).fit(X).kneighbors(Q, 12)
    sq2, idx2 = SklearnNeighbors("brute").fit(X).kneighbors(Q, 12)
    np.testing.assert_array_equal(idx, idx2)
    np.testing.assert_allclose(sq, sq2, rtol=1e-12)
    assert np.all(np.diff(sq, axis=1) >= 0) and np.all(idx[:, 0] == np.arange(300))


@pytest.mark.parametrize("params,match", [
    (dict(bandwidth=0.0), "bandwidth"), (dict(bandwidth=-1.0), "bandwidth"),
    (dict(bandwidth=np.inf), "bandwidth"), (dict(bandwidth=[1.0, 2.0]), "bandwidth"),
    (dict(bandwidth=[1.0, -2.0, 1.0]), "bandwidth"), (dict(bandwidth="auto"), "bandwidth"),
    (dict(n_neighbors=0), "n_neighbors"), (dict(n_neighbors=2.5), "n_neighbors"),
    (dict(prior_count=-1.0), "prior_count"), (dict(batch_size=0), "batch_size"),
    (dict(kernel="cosine"), "kernel"), (dict(algorithm="lsh"), "algorithm"),
    (dict(variance_scale="paper"), "variance_scale"), (dict(n_jobs="x"), "n_jobs"),
    (dict(n_jobs=0), "n_jobs"), (dict(n_jobs=1.5), "n_jobs"), (dict(device="bogus"), "device"),
    (dict(kernel="poly", degree=np.nan), "degree"), (dict(kernel="poly", degree=np.inf), "degree"),
    (dict(kernel="poly", gamma=np.nan), "gamma"), (dict(kernel="poly", gamma=np.inf), "gamma"),
    (dict(kernel="poly", coef0=np.inf), "coef0"),
])
def test_bad_parameters(params, match):
    X, y = _data(30)
    with pytest.raises(ValueError, match=match):
        NUQKernelRegressor(**params).fit(X, y)


def test_bad_inputs():
    X, y = _data(30)
    Xn = X.copy()
    Xn[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        NUQKernelRegressor().fit(Xn, y)
    Xn[0, 0] = np.inf
    with pytest.raises(ValueError, match="infinity"):
        NUQKernelRegressor().fit(Xn, y)
    est = NUQKernelRegressor().fit(X, y)
    with pytest.raises(ValueError, match="features"):
        est.predict(X[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        est.predict(Xn[:1] * np.nan)
    # n_neighbors > n_samples: clipped with a warning (documented)
    with pytest.warns(UserWarning, match="n_neighbors=20 is larger than n_samples=5"):
        small = NUQKernelRegressor().fit(X[:5], y[:5])
    assert small.n_neighbors_ == 5 and np.all(np.isfinite(small.predict(X)))


def test_grid_search_bandwidth():
    X, y = _data(200)
    gs = GridSearchCV(NUQKernelRegressor(), {"bandwidth": [0.1, 0.5, 2.0]}, cv=3).fit(X, y)
    assert gs.best_params_["bandwidth"] in (0.1, 0.5, 2.0)
    assert gs.predict(X).shape == (200,)


@pytest.mark.skipif(find_spec("bayesrisk.metrics.scorers") is None, reason="scorers not written yet")
def test_grid_search_with_ause_scorers():
    from bayesrisk.metrics import make_ause_scorer

    X, y = _data(240)
    scoring = {"ause_model": make_ause_scorer(kind="model"),
               "ause_total": make_ause_scorer(kind="total"), "r2": "r2"}
    gs = GridSearchCV(NUQKernelRegressor(), {"bandwidth": [0.2, 1.0]}, cv=3,
                      scoring=scoring, refit="ause_model").fit(X, y)
    assert np.all(np.isfinite(gs.cv_results_["mean_test_ause_model"]))
    assert np.all(np.isfinite(gs.cv_results_["mean_test_r2"]))
    assert gs.best_estimator_.predict_uncertainty(X).model.shape == (240,)
    gs1 = GridSearchCV(NUQKernelRegressor(), {"bandwidth": [0.2, 1.0]}, cv=3,
                       scoring=make_ause_scorer(kind="model")).fit(X, y)
    assert gs1.best_params_["bandwidth"] in (0.2, 1.0)


# ---------------------------------------------------------------- tau^2 scale, bandwidth rule
def test_asymptotic_scale_is_the_kernel_constant_times_the_default():
    X, y = _data(200, d=4)
    Q = X[:30] + 0.1
    base = NUQKernelRegressor(bandwidth=0.8).fit(X, y).predict_uncertainty(Q)
    asym = NUQKernelRegressor(bandwidth=0.8, variance_scale="asymptotic").fit(X, y)
    np.testing.assert_allclose(asym.predict_uncertainty(Q).model, 2.0 ** -2 * base.model,
                               rtol=1e-12)
    np.testing.assert_allclose(asym.predict_uncertainty(Q).model_bound,
                               2 * np.sqrt(2 / np.pi * 2.0 ** -2 * base.model), rtol=1e-12)
    # effective count: sigma^2 / n_neighbors <= tau^2 near the data
    assert np.all(base.model >= base.data / 20 * (1 - 1e-12))


def test_knn_rule_sets_the_truncation_ratio_and_never_warns():
    rng = np.random.default_rng(0)
    for d, n in [(1, 3000), (3, 500), (10, 1000), (64, 800)]:
        X = rng.normal(size=(n, d)) * rng.uniform(0.1, 10, size=d)
        y = X[:, 0] + rng.normal(size=n)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            est = NUQKernelRegressor().fit(X, y)
        assert est.truncation_ratio_ == pytest.approx(KNN_RULE_RATIO, rel=1e-3), d
        # per-feature: proportional to each feature's spread
        ratio = est.bandwidth_ / X.std(0, ddof=1)
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-10)
    # the former default (bandwidth 1.0) warns on the same kind of data
    X = rng.normal(size=(3000, 1)) * 5
    with pytest.warns(TruncationWarning):
        NUQKernelRegressor(bandwidth=1.0).fit(X, X[:, 0])


def test_default_tau2_grows_off_the_data_friedman1():
    from sklearn.datasets import make_friedman1

    X, y = make_friedman1(2000, noise=1.0, random_state=0)
    inside = X[:, 0] < 0.7
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = NUQKernelRegressor().fit(X[inside][:1000], y[inside][:1000])
    tau_in = np.median(est.predict_uncertainty(X[inside][1000:]).model)
    tau_out = np.median(est.predict_uncertainty(X[~inside]).model)
    assert tau_out > 3 * tau_in, (tau_in, tau_out)  # measured 5.0x


# ---------------------------------------------------------------- sample_weight
def test_sample_weight_matches_naive_and_repeats():
    X, y = _data(40)
    Q = np.random.default_rng(2).normal(size=(15, 3))
    sw = np.random.default_rng(3).integers(1, 4, size=40).astype(float)
    est = NUQKernelRegressor(bandwidth=0.7, n_neighbors=12, prior_count=1e-3).fit(
        X, y, sample_weight=sw)
    mean, var, tau2 = _naive(X, y, Q, "rbf", 0.7, 12, 1e-3, sw=sw)
    res = est.predict_uncertainty(Q)
    np.testing.assert_allclose(res.mean, mean, rtol=1e-10)
    np.testing.assert_allclose(res.data, var, rtol=1e-9)
    np.testing.assert_allclose(res.model, tau2, rtol=1e-9)
    # integer weights == repeated samples when every point is a neighbour
    reps = sw.astype(int)
    rep = NUQKernelRegressor(bandwidth=0.7, n_neighbors=int(reps.sum())).fit(
        np.repeat(X, reps, 0), np.repeat(y, reps))
    wtd = NUQKernelRegressor(bandwidth=0.7, n_neighbors=40).fit(X, y, sample_weight=sw)
    for a, b in zip(rep._compute(Q)[:3], wtd._compute(Q)[:3]):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    # zero weight == removal, also for the bandwidth rule
    sw0 = np.ones(40)
    sw0[::3] = 0
    keep = sw0 > 0
    a = NUQKernelRegressor(n_neighbors=10).fit(X, y, sample_weight=sw0)
    b = NUQKernelRegressor(n_neighbors=10).fit(X[keep], y[keep])
    np.testing.assert_allclose(a.bandwidth_, b.bandwidth_)
    np.testing.assert_allclose(a.predict(Q), b.predict(Q))
    with pytest.raises(ValueError, match="sample_weight"):
        NUQKernelRegressor().fit(X, y, sample_weight=-sw)
    with pytest.raises(ValueError, match="(?i)sample.weight"):
        NUQKernelRegressor().fit(X, y, sample_weight=np.zeros(40))


# ---------------------------------------------------------------- intervals
def test_predict_interval_one_and_several_levels():
    X, y = _data(200)
    est = NUQKernelRegressor().fit(X, y)
    res = est.predict_uncertainty(X[:9])
    lo, hi = est.predict_interval(X[:9], confidence_level=np.float32(0.9))
    np.testing.assert_allclose((hi - lo) / 2, 1.6448536 * np.sqrt(res.total), rtol=1e-6)
    lo2, hi2 = est.predict_interval(X[:9], confidence_level=[0.5, 0.9, 0.99])
    assert lo2.shape == hi2.shape == (9, 3)
    np.testing.assert_allclose(lo2[:, 1], lo, rtol=1e-6)
    assert np.all(np.diff(hi2 - lo2, axis=1) > 0)
    for bad in (1.0, 0.0, [0.5, 1.2], [], np.nan, [[0.9]]):
        with pytest.raises(ValueError, match="confidence_level"):
            est.predict_interval(X[:2], confidence_level=bad)
    for bad in ("0.9", True, None):
        with pytest.raises(TypeError, match="confidence_level"):
            est.predict_interval(X[:2], confidence_level=bad)


# ---------------------------------------------------------------- bad kernels, overflow
def test_kernels_with_infinite_weights_are_refused():
    X, y = _data(50)
    with pytest.raises(ValueError, match="infinite"):
        NUQKernelRegressor(kernel=lambda s: np.full_like(s, np.inf)).fit(X, y)
    from bayesrisk.kernels import CallableKernel, PolynomialKernel

    with pytest.raises(ValueError, match=r"\+inf"):
        NUQKernelRegressor(kernel=CallableKernel(lambda s: np.inf + s, log=True)).fit(X, y)
    with pytest.raises(ValueError, match="degree"):
        NUQKernelRegressor(kernel=PolynomialKernel(degree=np.nan)).fit(X, y)
    # a huge but finite degree overflows the weights: refused rather than tau^2 = inf
    with pytest.raises(ValueError, match="infinite weight"):
        NUQKernelRegressor(kernel="poly", degree=1e308, gamma=10.0).fit(X, y)


@pytest.mark.parametrize("algorithm", ["auto", "torch"])
def test_float32_overflowing_scaled_features(algorithm):
    # |x/h| ~ 1e20: the float32 ranking key would overflow
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 3))
    y = X[:, 0] + 0.1 * rng.normal(size=300)
    Q = X[:40] + 0.01 * rng.normal(size=(40, 3))
    kw = dict(bandwidth=1e-20, prior_count=0.0, n_neighbors=5)
    ref = NUQKernelRegressor(algorithm="brute", **kw).fit(X, y).predict_uncertainty(Q)
    est = NUQKernelRegressor(algorithm=algorithm, **kw).fit(X, y)
    res = est.predict_uncertainty(Q)
    np.testing.assert_array_equal(res.mean, ref.mean)
    np.testing.assert_array_equal(res.model, ref.model)
    # the nearest neighbour carries all the weight: the mean is its target
    _, idx = SklearnNeighbors("brute").fit(X).kneighbors(Q, 1)
    np.testing.assert_array_equal(res.mean, y[idx[:, 0]])
    with pytest.raises(ValueError, match="overflow float64"):
        NUQKernelRegressor(bandwidth=1e-300).fit(X, y)
    # the torch search alone on features ~1e19: every block ranked in float64
    big = 1e19 * X
    sq, ii = TorchBruteForce().fit(big).kneighbors(1e19 * Q, 4)
    sq2, ii2 = SklearnNeighbors("brute").fit(big).kneighbors(1e19 * Q, 4)
    np.testing.assert_array_equal(ii, ii2)
    np.testing.assert_allclose(sq, sq2, rtol=1e-12)


# ---------------------------------------------------------------- joblib process backends
@pytest.mark.parametrize("backend", ["loky", "multiprocessing"])
def test_torch_search_inside_process_backends(backend):
    from joblib import parallel_config

    X, y = _data(3000, d=24)
    Q = np.random.default_rng(4).normal(size=(700, 24))
    ref = NUQKernelRegressor(algorithm="brute", bandwidth=2.0).fit(X, y).predict_uncertainty(Q)
    with parallel_config(backend=backend, n_jobs=2):
        est = NUQKernelRegressor(algorithm="torch", bandwidth=2.0, n_jobs=2,
                                 batch_size=300).fit(X, y)
        res = est.predict_uncertainty(Q)
    np.testing.assert_allclose(res.mean, ref.mean, rtol=1e-12)
    np.testing.assert_allclose(res.model, ref.model, rtol=1e-10)


# --------------------------------------------------------------------------- numerics: high dimension, extreme bandwidths, duplicates
@pytest.fixture(scope="module")
def embeddings512():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 512)).astype(np.float32)
    y = X[:, 0] * 2 + rng.normal(size=300) * 0.1
    return X, y


@pytest.mark.parametrize("kernel", ["rbf", "epanechnikov"])
@pytest.mark.parametrize("bandwidth", [1e-3, 1e-1, 1.0, 10.0, 1e3])
def test_nuq_finite_high_dim_all_bandwidths(embeddings512, kernel, bandwidth):
    X, y = embeddings512
    rng = np.random.default_rng(1)
    queries = np.concatenate([X[:5] + 1e-4, rng.normal(size=(5, 512)), 1e6 * rng.normal(size=(3, 512)),
                              np.full((1, 512), 1e9)]).astype(np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nuq = NUQKernelRegressor(kernel=kernel, bandwidth=bandwidth, n_neighbors=20).fit(X, y)
        u = nuq.predict_uncertainty(queries)
    for part in (u.mean, u.data, u.model):
        assert np.isfinite(part).all(), (kernel, bandwidth)
    assert (u.data >= 0).all() and (u.model >= 0).all()
    # far from every training point: shrunk to the training mean, large but bounded model variance
    far = slice(10, 14)
    assert np.allclose(u.mean[far], y.mean(), atol=1e-6 + 1e-6 * abs(y.mean()))
    near_model = u.model[:5].max()
    assert (u.model[far] >= near_model - 1e-9).all()


def test_nuq_per_dimension_bandwidth_and_polynomial_finite(embeddings512):
    X, y = embeddings512
    q = np.concatenate([X[:3], 1e6 * np.ones((2, 512))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bw = np.geomspace(1e-3, 1e3, 512)
        u = NUQKernelRegressor(bandwidth=bw, n_neighbors=10).fit(X, y).predict_uncertainty(q)
        assert np.isfinite(u.mean).all() and np.isfinite(u.model).all()
        u = NUQKernelRegressor(kernel="polynomial", degree=3, n_neighbors=10).fit(X, y).predict_uncertainty(q)
        assert np.isfinite(u.mean).all() and np.isfinite(u.model).all() and (u.model >= 0).all()


def test_nuq_duplicate_points_and_constant_target():
    X = np.zeros((50, 64))
    y = np.full(50, 4.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        u = NUQKernelRegressor(bandwidth=1e-3).fit(X, y).predict_uncertainty(np.vstack([X[:2], X[:2] + 1]))
    assert np.allclose(u.mean, 4.0) and np.isfinite(u.model).all() and (u.model >= 0).all()


# --------------------------------------------------------------------------- a stored fit state (model files)
@pytest.mark.parametrize("algorithm", ["torch-ivf", "torch"])
def test_fit_state_restores_the_same_estimator(algorithm, monkeypatch):
    from bayesrisk.neighbors import TorchIVF

    rng = np.random.default_rng(3)
    X = rng.normal(size=(3000, 8)) * rng.uniform(0.5, 2.0, size=8)
    y = X[:, 0] + 0.1 * rng.normal(size=len(X))
    Q = rng.normal(size=(500, 8))
    fitted = NUQKernelRegressor(algorithm=algorithm).fit(X, y)
    state = fitted._fit_state()
    assert state["knn_factor"] > 0 and (state["index"] is None) == (algorithm == "torch")
    restored = clone(fitted)
    monkeypatch.setattr(NUQKernelRegressor, "_knn_factor", lambda self: pytest.fail("the bandwidth search ran"))
    monkeypatch.setattr(TorchIVF, "_kmeans", lambda self, *a: pytest.fail("the k-means ran"))
    restored._fit(X, y, state=state)
    np.testing.assert_array_equal(restored.bandwidth_, fitted.bandwidth_)
    assert restored.truncation_ratio_ == fitted.truncation_ratio_
    a, b = fitted.predict_uncertainty(Q), restored.predict_uncertainty(Q)
    np.testing.assert_array_equal(a.model, b.model)
    np.testing.assert_array_equal(a.mean, b.mean)
    if algorithm == "torch-ivf":
        np.testing.assert_array_equal(fitted.neighbors_._slots, restored.neighbors_._slots)


def test_fit_state_of_other_data_or_broken_is_refused():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(2000, 6))
    y = X[:, 0]
    fitted = NUQKernelRegressor(algorithm="torch-ivf").fit(X, y)
    state = fitted._fit_state()
    with pytest.raises(ValueError, match="fitted on other data"):
        clone(fitted)._fit(2.0 * X, y, state=state)
    slots = state["index"]["slots"].copy()
    slots[0, 0] = slots[0, 1]                                   # one point twice, one missing
    with pytest.raises(ValueError, match="does not partition"):
        clone(fitted)._fit(X, y, state=dict(state, index=dict(state["index"], slots=slots)))
    with pytest.raises(ValueError, match="unsupported NUQ fit state"):
        clone(fitted)._fit(X, y, state=dict(state, version=99))
    with pytest.raises(ValueError, match="unsupported TorchIVF index state"):
        clone(fitted)._fit(X, y, state=dict(state, index=dict(state["index"], version=99)))
