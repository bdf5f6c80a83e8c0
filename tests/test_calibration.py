"""Tests for bayesrisk.calibration.CalibratedUncertaintyRegressor (docs/algorithms.md §3b)."""
import pickle
import warnings

import numpy as np
import pytest
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.exceptions import NotFittedError
from sklearn.frozen import FrozenEstimator
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, WhiteKernel
from sklearn.linear_model import BayesianRidge, LinearRegression, Ridge
from sklearn.model_selection import GroupKFold, KFold
from sklearn.neighbors import KNeighborsRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import FunctionTransformer, StandardScaler
from sklearn.utils.estimator_checks import check_estimator, parametrize_with_checks

import bayesrisk.calibration as calibration
from bayesrisk import CalibratedUncertaintyRegressor
from bayesrisk.calibration import InfiniteIntervalWarning, conformal_rank, fit_risk_scales
from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.experimental import ShiftHoldoutCalibratedRegressor
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.metrics import coverage_score
from bayesrisk.nuq import NUQKernelRegressor

pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


class _ToyUncertainty(RegressorMixin, BaseEstimator):
    """Least squares whose data part is ``scale * (0.1 + x0^2)`` (the true noise shape, off by
    a constant) and whose model part is either pure noise (a deterministic hash of x1) or
    ``tiny * x0^2``, with ``tiny`` any positive constant (to test scale invariance)."""

    def __init__(self, data_scale=0.2, model="noise", tiny=1.0):
        self.data_scale = data_scale
        self.model = model
        self.tiny = tiny

    def fit(self, X, y, sample_weight=None):
        X = np.asarray(X, dtype=float)
        A = np.column_stack([X, np.ones(len(X))])
        w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, float)
        sw = np.sqrt(w)[:, None]
        self.coef_ = np.linalg.lstsq(A * sw, y * sw[:, 0], rcond=None)[0]
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, X):
        X = np.asarray(X, dtype=float)
        return np.column_stack([X, np.ones(len(X))]) @ self.coef_

    def predict_uncertainty(self, X):
        X = np.asarray(X, dtype=float)
        data = self.data_scale * (0.1 + X[:, 0] ** 2)
        if self.model == "noise":
            model = 1.0 + np.abs(np.sin(1e4 * X[:, 1]))
        else:
            model = self.tiny * X[:, 0] ** 2
        return UncertaintyDecomposition(mean=self.predict(X), data=data, model=model * self.tiny)


def _hetero(n, seed, noise_factor=1.0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, size=(n, 2))
    sd = np.sqrt(noise_factor * (0.1 + X[:, 0] ** 2))
    y = 1.0 + X @ [1.5, -0.5] + sd * rng.normal(size=n)
    return X, y


# ------------------------------------------------------------------ sklearn contract
@parametrize_with_checks([
    CalibratedUncertaintyRegressor(BayesianRidge(), random_state=0),
    CalibratedUncertaintyRegressor(
        BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor(n_neighbors=5)), cv=3, random_state=0),
    ShiftHoldoutCalibratedRegressor(BayesianRidge(), cv="split", shift_holdout=2, random_state=0),
])
def test_sklearn_compatible(estimator, check):
    check(estimator)


def test_clone_pickle_and_reproducible():
    X, y = _hetero(300, 0)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv="split", random_state=3)
    a = clone(est).fit(X, y)
    b = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(a.predict_interval(X[:20])[0], b.predict_interval(X[:20])[0])
    c = clone(est).fit(X, y)
    np.testing.assert_array_equal(a.calibration_indices_, c.calibration_indices_)
    assert a.data_scale_ == c.data_scale_
    d = clone(est).set_params(random_state=4).fit(X, y)
    assert not np.array_equal(np.sort(a.calibration_indices_), np.sort(d.calibration_indices_))


def test_not_fitted():
    with pytest.raises(NotFittedError):
        CalibratedUncertaintyRegressor(_ToyUncertainty()).predict_interval(np.zeros((2, 2)))


# ------------------------------------------------------------------ scales
def test_fit_risk_scales_recovers_scales_whatever_the_absolute_scale():
    rng = np.random.default_rng(1)
    n = 4000
    u = rng.uniform(0.2, 2.0, size=n)
    t = rng.uniform(0.0, 3.0, size=n) ** 2
    e2 = rng.normal(size=n) ** 2 * (2.0 * u + 0.5 * t)
    for tiny in (1.0, 1e-35, 1e30):
        scales, info = fit_risk_scales(np.column_stack([u, t * tiny]), e2)
        assert scales[0] == pytest.approx(2.0, rel=0.15)
        assert scales[1] * tiny == pytest.approx(0.5, rel=0.15)
        assert info["kept"] == [True, True]


def test_model_scale_zero_when_model_part_is_pure_noise():
    X, y = _hetero(2000, 0, noise_factor=5.0)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(model="noise"), cv="split", random_state=0).fit(X, y)
    assert est.model_scale_ == 0.0
    assert not est.model_part_informative_
    assert "no information" in est.calibration_report_["message"]
    # the data part absorbs the constant: a * 0.2 ~ 5
    assert est.data_scale_ * 0.2 == pytest.approx(5.0, rel=0.15)
    res = est.predict_uncertainty(X[:10])
    np.testing.assert_array_equal(res.model, 0.0)
    # over several seeds the test keeps a pure-noise model part rarely
    kept = [CalibratedUncertaintyRegressor(_ToyUncertainty(model="noise"), cv="split", random_state=s)
            .fit(*_hetero(600, s)).model_part_informative_ for s in range(10)]
    assert sum(kept) <= 3


def test_model_scale_positive_with_a_sparse_region():
    """Few samples in [1, 4]: the nearest-neighbour fit errs there, NUQ's tau^2 grows there."""
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.uniform(0, 1, 1500), rng.uniform(1, 4, 60)])[:, None]
    y = np.sin(4 * X[:, 0]) * (1 + X[:, 0]) + 0.1 * rng.normal(size=len(X))
    base = BayesRiskRegressor(KNeighborsRegressor(10), data_uncertainty="nuq",
                              nuq=NUQKernelRegressor(bandwidth=0.03, n_neighbors=10))
    est = CalibratedUncertaintyRegressor(base, cv="split", calibration_size=0.3, random_state=0).fit(X, y)
    assert est.model_scale_ > 0 and est.model_part_informative_
    Xq = np.array([[0.5], [3.0]])
    sd = est.predict(Xq, return_std=True)[1]
    assert sd[1] > 3 * sd[0]


def test_decomposition_is_scaled_parts():
    X, y = _hetero(400, 2)
    base = _ToyUncertainty(model="signal", tiny=1e-35)
    est = CalibratedUncertaintyRegressor(base, cv="split", random_state=0, test_level=None).fit(X, y)
    ref = est.estimator_.predict_uncertainty(X[:7])
    res = est.predict_uncertainty(X[:7])
    np.testing.assert_allclose(res.data, est.variance_offset_ + est.data_scale_ * ref.data)
    np.testing.assert_allclose(res.model, est.model_scale_ * ref.model)
    np.testing.assert_allclose(res.total, res.data + res.model)
    mean, std = est.predict(X[:7], return_std=True)
    np.testing.assert_allclose(mean, ref.mean)
    np.testing.assert_allclose(std, np.sqrt(res.total))
    lo, hi = est.predict_interval(X[:7], confidence_level=0.9)
    q = np.sort(est.calibration_scores_)[conformal_rank(len(est.calibration_scores_), 0.9) - 1]
    np.testing.assert_allclose(hi - mean, q * std)
    np.testing.assert_allclose(mean - lo, q * std)


def test_components_data_only_and_return_std_base():
    X, y = _hetero(300, 0)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(model="signal"), cv="split", components="data",
                                         random_state=0).fit(X, y)
    assert est.components_ == ("data",) and est.model_scale_ == 0.0
    assert est.predict_uncertainty(X[:3]).model is None
    gp = make_pipeline(StandardScaler(), GaussianProcessRegressor(RBF() + WhiteKernel()))
    est = CalibratedUncertaintyRegressor(gp, cv="split", random_state=0).fit(X[:150], y[:150])
    assert est.uncertainty_method_ == "return_std" and est.components_ == ("data",)
    assert est.data_scale_ > 0
    with pytest.raises(ValueError, match="gives only"):
        CalibratedUncertaintyRegressor(BayesianRidge(), components="model").fit(X, y)


def test_offset_gives_constant_width_when_parts_are_noise():
    """Homoscedastic errors, noise-only parts: c is kept, a = b = 0, MAPIE-like widths."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, size=(1500, 2))
    y = X @ [1.0, 1.0] + rng.normal(size=1500)

    class Noisy(_ToyUncertainty):
        def predict_uncertainty(self, X):
            X = np.asarray(X, dtype=float)
            noise = 0.01 + 5 * np.abs(np.sin(1e4 * X[:, 0])) ** 4  # spread out, unrelated to y
            return UncertaintyDecomposition(mean=self.predict(X), data=noise, model=noise[::-1])

    est = CalibratedUncertaintyRegressor(Noisy(), cv="split", random_state=0).fit(X, y)
    assert est.variance_offset_ == pytest.approx(1.0, rel=0.2)
    assert est.data_scale_ == 0.0 and est.model_scale_ == 0.0
    lo, hi = est.predict_interval(X[:50], confidence_level=0.9)
    np.testing.assert_allclose(hi - lo, (hi - lo)[0])
    off = CalibratedUncertaintyRegressor(Noisy(), cv="split", fit_offset=False, random_state=0).fit(X, y)
    assert off.variance_offset_ == 0.0 and off.data_scale_ + off.model_scale_ > 0


def test_frozen_estimator_uses_all_samples_for_calibration():
    X, y = _hetero(400, 0)
    base = _ToyUncertainty().fit(X[:200], y[:200])
    frozen = FrozenEstimator(base)
    est = CalibratedUncertaintyRegressor(frozen).fit(X[200:], y[200:])
    assert est.estimator_ is frozen and est.cv_ == "frozen" and est.calibration_scores_.shape == (200,)
    np.testing.assert_allclose(est.predict(X[:5]), base.predict(X[:5]))
    # the same numbers through a Pipeline inside the FrozenEstimator
    piped = CalibratedUncertaintyRegressor(FrozenEstimator(make_pipeline(FunctionTransformer(), base).fit(
        X[:200], y[:200]))).fit(X[200:], y[200:])
    np.testing.assert_allclose(piped.calibration_scores_, est.calibration_scores_)
    assert "prefit" not in CalibratedUncertaintyRegressor._param_constraints["cv"][0].options
    with pytest.raises(NotFittedError):
        CalibratedUncertaintyRegressor(FrozenEstimator(_ToyUncertainty())).fit(X, y)
    with pytest.raises(ValueError, match="FrozenEstimator fits nothing"):
        CalibratedUncertaintyRegressor(frozen).fit(X, y, sample_weight=np.ones(400))
    with pytest.raises(ValueError, match="cv must be left at 'auto', got cv='split'"):
        CalibratedUncertaintyRegressor(frozen, cv="split").fit(X, y)
    with pytest.raises(ValueError, match="cv must be one of"):
        CalibratedUncertaintyRegressor(base, cv="prefit").fit(X, y)


def test_explicit_splits_as_cv():
    X, y = _hetero(90, 0)
    splits = [(np.arange(30, 90), np.arange(30)), (np.arange(60), np.arange(60, 90)),
              (np.r_[0:30, 60:90], np.arange(30, 60))]
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv=splits).fit(X, y)
    assert len(est.estimators_) == 3
    np.testing.assert_array_equal(np.sort(est.calibration_indices_), np.arange(90))
    overlapping = [(np.arange(50, 90), np.arange(50)), (np.arange(40), np.arange(40, 90))]
    with pytest.raises(ValueError, match="overlap"):
        CalibratedUncertaintyRegressor(_ToyUncertainty(), cv=overlapping).fit(X, y)


def test_sample_weight_reaches_the_base():
    X, y = _hetero(300, 0)
    w = np.ones(300)
    w[:100] = 0.0
    a = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv="split", random_state=0).fit(X, y, sample_weight=w)
    b = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv="split", random_state=0).fit(X, y)
    assert not np.allclose(a.estimator_.coef_, b.estimator_.coef_)
    with pytest.raises(TypeError, match="sample_weight"):
        CalibratedUncertaintyRegressor(GaussianProcessRegressor()).fit(X, y, sample_weight=w)


def _line_off_the_data(seed, n=800):
    """1-d training inputs in [0, 1]; test inputs inside and in [1, 1.5] (extrapolation)."""
    rng = np.random.default_rng(seed)
    f = (lambda x: np.sin(4 * x) * (1 + x))
    X, Xi, Xo = rng.uniform(0, 1, (n, 1)), rng.uniform(0, 1, (400, 1)), rng.uniform(1, 1.5, (400, 1))
    noisy = (lambda A: f(A[:, 0]) + 0.1 * rng.normal(size=len(A)))
    return X, noisy(X), (Xi, noisy(Xi)), (Xo, noisy(Xo))


def test_shift_holdout_widens_intervals_off_the_data():
    """Calibrated in distribution, the intervals do not grow in [1, 1.5] (coverage ~15 %);
    with the scales also fitted on out-of-region predictions they do, and in range they
    keep their coverage."""
    base = BayesRiskRegressor(KNeighborsRegressor(10), data_uncertainty="nuq",
                              nuq=NUQKernelRegressor(bandwidth=0.03, n_neighbors=10))
    cov = {None: [], 5: []}
    for seed in range(3):
        X, y, inside, outside = _line_off_the_data(seed)
        for shift in cov:
            est = (CalibratedUncertaintyRegressor(base, cv="split", random_state=seed) if shift is None else
                   ShiftHoldoutCalibratedRegressor(base, cv="split", shift_holdout=shift, random_state=seed)).fit(X, y)
            cov[shift].append([coverage_score(Y, *est.predict_interval(A, 0.9)) for A, Y in (inside, outside)])
    plain, shifted = np.mean(cov[None], axis=0), np.mean(cov[5], axis=0)
    assert plain[1] < 0.3 and shifted[1] > 0.75, (plain, shifted)
    assert shifted[0] > 0.85 and plain[0] > 0.85
    # the conformal scores are still the calibration samples' only
    assert est.calibration_scores_.shape == (200,)
    assert est.calibration_report_["n_shift"] == 600 and est.shift_regions_.shape == (600,)
    assert set(np.unique(est.shift_regions_)) == set(range(5))


def test_shift_holdout_with_cross_fitting_and_reproducible():
    X, y, _, (Xo, _) = _line_off_the_data(0, n=300)
    base = BayesRiskRegressor(KNeighborsRegressor(10), nuq=NUQKernelRegressor(n_neighbors=10))
    a = ShiftHoldoutCalibratedRegressor(base, cv=3, shift_holdout=3, random_state=1, n_jobs=2).fit(X, y)
    assert a.calibration_report_["n_shift"] == 300 and a.calibration_scores_.shape == (300,)
    b = clone(a).fit(X, y)
    np.testing.assert_array_equal(a.shift_regions_, b.shift_regions_)
    np.testing.assert_array_equal(a.predict_interval(Xo)[1], b.predict_interval(Xo)[1])
    plain = CalibratedUncertaintyRegressor(base, cv=3, random_state=1).fit(X, y)
    assert not hasattr(plain, "shift_regions_") and "n_shift" not in plain.calibration_report_
    # n_jobs=2 fitted the folds and the regions in threads: the same as one at a time
    np.testing.assert_array_equal(a.predict_interval(Xo)[1], clone(a).set_params(n_jobs=None).fit(X, y)
                                  .predict_interval(Xo)[1])
    # same folds with and without: shift_holdout draws its seed after the splits
    np.testing.assert_array_equal(plain.calibration_indices_, a.calibration_indices_)


def test_shift_holdout_refused_with_frozen_or_too_few_samples():
    X, y = _hetero(50, 0)
    fitted = _ToyUncertainty().fit(X, y)
    with pytest.raises(ValueError, match="a FrozenEstimator does not have"):
        ShiftHoldoutCalibratedRegressor(FrozenEstimator(fitted), shift_holdout=3).fit(X, y)
    with pytest.raises(ValueError, match="shift_holdout=20 regions need at least 40"):
        ShiftHoldoutCalibratedRegressor(_ToyUncertainty(), cv="split", shift_holdout=20).fit(X, y)
    with pytest.raises(ValueError, match="shift_holdout must be an integer >= 2"):
        ShiftHoldoutCalibratedRegressor(_ToyUncertainty(), cv="split", shift_holdout=1).fit(X, y)
    # not a parameter of the default calibrator: it lives in bayesrisk.experimental
    with pytest.raises(TypeError, match="shift_holdout"):
        CalibratedUncertaintyRegressor(_ToyUncertainty(), shift_holdout=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # k-means: fewer distinct points than clusters
        with pytest.raises(ValueError, match="a single region"):
            ShiftHoldoutCalibratedRegressor(_ToyUncertainty(), cv="split", shift_holdout=3,
                                            random_state=0).fit(np.zeros_like(X), y)


# ------------------------------------------------------------------ coverage (over many seeds: tests/long/)
def test_cv_plus_bounds_match_definition():
    X, y = _hetero(60, 1)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv=KFold(4), test_level=None).fit(X, y)
    Xq = X[:3] + 0.1
    lo, hi = est.predict_interval(Xq, confidence_level=0.8)
    n = 60
    k = conformal_rank(n, 0.8)
    for j in range(3):
        ups, lows = [], []
        for i in range(n):
            e = est.estimators_[est.calibration_folds_[i]]
            r = e.predict_uncertainty(Xq[j:j + 1])
            sd = np.sqrt(est.data_scale_ * r.data + est.model_scale_ * r.model)[0]
            ups.append(r.mean[0] + est.calibration_scores_[i] * sd)
            lows.append(r.mean[0] - est.calibration_scores_[i] * sd)
        assert hi[j] == pytest.approx(np.sort(ups)[k - 1])
        assert lo[j] == pytest.approx(np.sort(lows)[::-1][k - 1])


# ------------------------------------------------------------------ levels and errors
def test_level_types_and_shapes():
    X, y = _hetero(300, 0)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv="split", random_state=0).fit(X, y)
    lo, hi = est.predict_interval(X[:4], confidence_level=np.float32(0.9))
    assert lo.shape == (4,)
    # a list of levels: the library's (lo, hi) pair of (n, L) arrays, as NUQ, ODR and
    # BayesRiskRegressor give (docs/api.md)
    lo3, hi3 = est.predict_interval(X[:4], confidence_level=[0.5, 0.9, 0.97])
    assert lo3.shape == hi3.shape == (4, 3)
    np.testing.assert_allclose(lo3[:, 1], lo, rtol=1e-6)
    assert np.all(np.diff(hi3 - lo3, axis=1) > 0)  # wider with the level
    lo1, hi1 = est.predict_interval(X[:4], confidence_level=np.array([0.9]))
    assert lo1.shape == hi1.shape == (4, 1)


@pytest.mark.parametrize("level, exc", [(0.0, ValueError), (1.0, ValueError), (1.5, ValueError),
                                         (np.nan, ValueError), ([0.9, 2.0], ValueError),
                                         ([], ValueError), ("0.9", TypeError), (True, TypeError),
                                         (None, TypeError)])
def test_bad_levels(level, exc):
    X, y = _hetero(100, 0)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv="split", random_state=0).fit(X, y)
    with pytest.raises(exc, match="confidence_level"):
        est.predict_interval(X[:2], confidence_level=level)


def test_too_few_calibration_samples_gives_infinite_interval():
    X, y = _hetero(40, 0)
    est = CalibratedUncertaintyRegressor(_ToyUncertainty(), cv="split", calibration_size=10, random_state=0).fit(X, y)
    with pytest.warns(InfiniteIntervalWarning, match="n >= 19"):
        lo, hi = est.predict_interval(X[:3], confidence_level=0.95)
    assert np.all(np.isinf(lo)) and np.all(np.isinf(hi))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lo, hi = est.predict_interval(X[:3], confidence_level=0.9)  # k = 10 <= 10
    assert np.all(np.isfinite(hi))


@pytest.mark.parametrize("params, match", [
    ({"cv": 1}, "cv must be >= 2"),
    ({"cv": "loo"}, "cv must be .*got 'loo'"),
    ({"calibration_size": 1.0}, "calibration_size"),
    ({"calibration_size": 1}, "calibration_size"),
    ({"components": "both"}, "components"),
    ({"test_level": 0.7}, "test_level"),
    ({"fit_offset": "yes"}, "fit_offset"),
    ({"n_jobs": 0}, "n_jobs must be None or a non-zero integer"),
])
def test_bad_params(params, match):
    X, y = _hetero(50, 0)
    with pytest.raises(ValueError, match=match):
        CalibratedUncertaintyRegressor(_ToyUncertainty(), **{"cv": "split", **params}).fit(X, y)


def test_base_without_uncertainty_is_refused():
    X, y = _hetero(50, 0)
    with pytest.raises(TypeError, match="predict_uncertainty"):
        CalibratedUncertaintyRegressor(LinearRegression()).fit(X, y)


def test_conformal_rank_rounding():
    assert conformal_rank(99, 0.9) == 90
    assert conformal_rank(19, 0.95) == 19
    assert conformal_rank(18, 0.95) == 19


# ------------------------------------------------------------------ the default
def test_default_is_cross_fitted_gradient_boosting(monkeypatch):
    X, y = _hetero(120, 0)
    est = CalibratedUncertaintyRegressor(random_state=0).fit(X, y)
    assert est.cv == "auto" and est.cv_ == 10 and len(est.estimators_) == 10
    reg = est.estimators_[0].estimator_
    assert isinstance(reg, HistGradientBoostingRegressor) and reg.min_samples_leaf == 5
    again = pickle.loads(pickle.dumps(clone(est).fit(X, y)))
    np.testing.assert_array_equal(est.predict_interval(X[:5])[0], again.predict_interval(X[:5])[0])
    monkeypatch.setattr(calibration, "AUTO_CV_MAX_SAMPLES", 100)
    big = CalibratedUncertaintyRegressor(_ToyUncertainty(), random_state=0).fit(X, y)
    assert big.cv_ == "split" and len(big.estimators_) == 1 and big.estimator_ is big.estimators_[0]


def test_default_beats_the_old_linear_default_on_a_nonlinear_problem():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, size=(400, 2))
    y = np.sin(3 * X[:, 0]) + 0.1 * rng.normal(size=400)
    new = CalibratedUncertaintyRegressor(random_state=0).fit(X[:300], y[:300])
    old = CalibratedUncertaintyRegressor(BayesRiskRegressor(LinearRegression()), cv="split",
                                         random_state=0).fit(X[:300], y[:300])
    rmse = {name: np.sqrt(np.mean((est.predict(X[300:]) - y[300:]) ** 2))
            for name, est in (("new", new), ("old", old))}
    assert rmse["new"] < 0.5 * rmse["old"]


@pytest.mark.slow
def test_default_passes_check_estimator():
    # like any tree ensemble (and any split of the rows into folds), not weight-equals-repeat
    check_estimator(CalibratedUncertaintyRegressor(random_state=0), expected_failed_checks={
        "check_sample_weight_equivalence_on_dense_data":
            "gradient boosting and the folds are not weight-equals-repeat"})


# ------------------------------------------------------------------ seams with other components
def test_cv_plus_low_levels_never_give_lower_above_upper():
    """Finding S2: at low levels the two CV+ bounds cross (an empty CV+ set); the interval is
    then their midpoint, and it still nests inside the higher levels' intervals."""
    X, y = _hetero(80, 3)
    est = CalibratedUncertaintyRegressor(BayesianRidge(), cv=5, random_state=0).fit(X, y)
    lo, hi = est.predict_interval(X, confidence_level=[0.05, 0.5, 0.9])
    assert np.all(lo <= hi)
    assert np.all(lo[:, 2] <= lo[:, 0]) and np.all(hi[:, 0] <= hi[:, 2])
    lo1, hi1 = est.predict_interval(X, confidence_level=0.05)
    np.testing.assert_array_equal(lo1, lo[:, 0])
    assert np.any(lo1 == hi1)  # some points do collapse at 5 %


def test_custom_splits_are_checked():
    """Findings S9 and C7: overlapping train/test, out-of-range or float indices, a generator."""
    X, y = _hetero(40, 0)
    idx = np.arange(40)
    overlap = [(idx[:30], idx[20:]), (idx[20:], idx[:20])]
    with pytest.raises(ValueError, match="in both train and test"):
        CalibratedUncertaintyRegressor(BayesianRidge(), cv=overlap).fit(X, y)
    with pytest.raises(ValueError, match="outside the 40 samples"):
        CalibratedUncertaintyRegressor(BayesianRidge(), cv=[(idx[:20], idx[20:] + 5)]).fit(X, y)
    with pytest.raises(ValueError, match="integer row indices"):
        CalibratedUncertaintyRegressor(BayesianRidge(), cv=[(idx[:20], idx[20:] + 0.5)]).fit(X, y)
    gen = (split for split in KFold(4).split(X))
    with pytest.raises(ValueError, match="iterator.*list of \\(train, test\\) pairs"):
        CalibratedUncertaintyRegressor(BayesianRidge(), cv=gen).fit(X, y)
    # a list of disjoint splits works and can be refitted through clone
    good = list(KFold(4).split(X))
    est = CalibratedUncertaintyRegressor(BayesianRidge(), cv=good).fit(X, y)
    clone(est).fit(X, y)
    assert len(est.estimators_) == 4


def test_groups_reach_the_splitter_not_the_base():
    """Finding C5: fit(X, y, groups=g) with cv=GroupKFold splits by group."""
    from sklearn.model_selection import GroupKFold

    X, y = _hetero(60, 0)
    g = np.repeat(np.arange(6), 10)
    est = CalibratedUncertaintyRegressor(BayesianRidge(), cv=GroupKFold(3)).fit(X, y, groups=g)
    for k, e in enumerate(est.estimators_):
        test = est.calibration_indices_[est.calibration_folds_ == k]
        assert len(np.unique(g[test])) == 2
    with pytest.raises(ValueError, match="GroupKFold"):
        CalibratedUncertaintyRegressor(BayesianRidge(), cv=3).fit(X, y, groups=g)
    with pytest.raises(ValueError, match="group-aware"):
        CalibratedUncertaintyRegressor(BayesianRidge()).fit(X, y, groups=g)


def test_nested_params_of_the_default_estimator():
    """Finding C2: estimator=None exposes and accepts estimator__* (GridSearchCV)."""
    from sklearn.model_selection import GridSearchCV

    est = CalibratedUncertaintyRegressor().set_params(estimator__nuq__n_neighbors=7)
    assert est.estimator.nuq.n_neighbors == 7
    assert "estimator__nuq__n_neighbors" in CalibratedUncertaintyRegressor().get_params()
    # the default in get_params is the estimator fit uses when estimator=None
    X, y = _hetero(120, 0)
    fitted = CalibratedUncertaintyRegressor(random_state=0).fit(X, y)
    assert type(fitted.estimators_[0]) is CalibratedUncertaintyRegressor._default_estimators["estimator"]
    grid = GridSearchCV(CalibratedUncertaintyRegressor(random_state=0),
                        {"estimator__nuq__n_neighbors": [5, 20]}, cv=2).fit(X, y)
    assert grid.best_params_["estimator__nuq__n_neighbors"] in (5, 20)


def test_dataframe_reaches_a_wrapped_pipeline_untouched():
    """Finding C1: columns by name and string categoricals reach the base's ColumnTransformer."""
    pd = pytest.importorskip("pandas")
    from sklearn.compose import ColumnTransformer
    from sklearn.preprocessing import OneHotEncoder

    X, y = _hetero(120, 0)
    df = pd.DataFrame({"a": X[:, 0], "b": X[:, 1], "c": np.where(X[:, 0] > 0, "hi", "lo")})
    pipe = make_pipeline(ColumnTransformer([("n", StandardScaler(), ["a", "b"]),
                                            ("c", OneHotEncoder(), ["c"])]), BayesianRidge())
    for cv in ("split", 3):
        est = CalibratedUncertaintyRegressor(pipe, cv=cv, random_state=0).fit(df, y)
        lo, hi = est.predict_interval(df.iloc[:5], 0.9)
        assert lo.shape == (5,) and np.all(lo < hi)
        assert list(est.feature_names_in_) == ["a", "b", "c"]
    with pytest.raises(ValueError, match="feature names"):
        est.predict(df[["b", "a", "c"]])


def test_bad_targets_and_base_outputs_are_named():
    """Finding C8 and the weak message on negative sample_weight."""
    X, y = _hetero(40, 0)
    with pytest.raises(ValueError, match="y must hold numbers"):
        CalibratedUncertaintyRegressor(BayesianRidge()).fit(X, np.array(["a"] * 40))
    with pytest.raises(ValueError, match="Negative values.*sample_weight"):
        CalibratedUncertaintyRegressor(BayesianRidge()).fit(X, y, sample_weight=-np.ones(40))

    class _ShortVariance(_ToyUncertainty):
        def predict_uncertainty(self, X):
            res = super().predict_uncertainty(X)
            return UncertaintyDecomposition(mean=res.mean, data=np.ones(len(X) + 1))

    with pytest.raises(ValueError, match="data of 11 values .* for 10 samples"):
        CalibratedUncertaintyRegressor(_ShortVariance(), cv="split", calibration_size=10).fit(X, y)


# --------------------------------------------------------------------------- interval rules (issue 21)
def _interval_problem(n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    return X, X @ [1.0, -2.0, 0.5] + rng.normal(size=n) * (0.5 + np.abs(X[:, 0]))


def test_averaged_interval_is_the_fold_average_with_the_spread_taken_out():
    X, y = _interval_problem()
    est = CalibratedUncertaintyRegressor(BayesianRidge(), cv=5, interval="averaged", random_state=0).fit(X, y)
    assert est.interval_ == "averaged" and est.interval_coverage_ is None
    Xq = X[:20] + 0.3
    means = np.stack([e.predict(Xq) for e in est.estimators_])
    total = est.predict_uncertainty(Xq).total
    var = np.maximum(total - (1 - 1 / 5) * means.var(axis=0, ddof=1), total / 5)
    q = np.sort(est.calibration_scores_)[conformal_rank(len(y), 0.9) - 1]
    lo, hi = est.predict_interval(Xq, confidence_level=0.9)
    np.testing.assert_allclose(lo, means.mean(0) - q * np.sqrt(var))
    np.testing.assert_allclose(hi, means.mean(0) + q * np.sqrt(var))
    # narrower than CV+ on the same folds and scores
    cv_plus = clone(est).set_params(interval="cv+").fit(X, y)
    lo_c, hi_c = cv_plus.predict_interval(Xq, confidence_level=0.9)
    assert np.mean(hi - lo) < np.mean(hi_c - lo_c)


def test_auto_interval_chooses_on_two_inner_halves_reproducibly():
    X, y = _interval_problem()
    est = CalibratedUncertaintyRegressor(BayesianRidge(), cv=5, interval="auto", random_state=0).fit(X, y)
    assert est.interval_ in ("cv+", "averaged")
    cov = est.interval_coverage_
    assert set(cov) == {"cv+", "averaged"} and all(0 <= v <= 1 for v in cov.values())
    assert est.interval_ == min(cov, key=lambda r: abs(cov[r] - 0.95))
    again = clone(est).fit(X, y)
    assert again.interval_coverage_ == cov
    fixed = clone(est).set_params(interval=est.interval_).fit(X, y)
    for a, b in zip(est.predict_interval(X[:10]), fixed.predict_interval(X[:10])):
        np.testing.assert_allclose(a, b)


@pytest.mark.parametrize("cv, inner", [("auto", calibration.AUTO_INTERVAL_FOLDS), (10, calibration.AUTO_INTERVAL_FOLDS), (3, 3),
                                       (KFold(4), 4)])
def test_auto_interval_inner_clones_use_the_documented_folds(cv, inner, monkeypatch):
    # "auto" is a str, whose .split method once made the inner clones take the outer 10 folds
    fits = []
    original = BayesianRidge.fit
    monkeypatch.setattr(BayesianRidge, "fit", lambda self, X, y, **kw: fits.append(len(y)) or original(self, X, y, **kw))
    X, y = _interval_problem()
    est = CalibratedUncertaintyRegressor(BayesianRidge(), cv=cv, interval="auto", random_state=0).fit(X, y)
    outer = len(est.estimators_)
    assert len(fits) == outer + 2 * inner


def test_auto_interval_falls_back_to_cv_plus_and_split_has_one_rule():
    assert CalibratedUncertaintyRegressor().interval == "auto"  # the default (docs/uci_benchmark.md)
    X, y = _interval_problem(n=80)
    small = CalibratedUncertaintyRegressor(BayesianRidge(), cv=5, interval="auto", random_state=0).fit(X, y)
    assert small.interval_ == "cv+" and small.interval_coverage_ is None  # < AUTO_INTERVAL_MIN_SAMPLES
    X, y = _interval_problem()
    groups = np.arange(len(y)) % 7
    grouped = CalibratedUncertaintyRegressor(BayesianRidge(), cv=GroupKFold(5), interval="auto").fit(X, y, groups=groups)
    assert grouped.interval_ == "cv+"
    split = CalibratedUncertaintyRegressor(BayesianRidge(), cv="split", interval="averaged", random_state=0).fit(X, y)
    assert split.interval_ == "split"
