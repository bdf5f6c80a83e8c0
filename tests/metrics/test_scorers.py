"""Tests for bayesrisk.metrics.scorers with a small real estimator exposing predict_uncertainty."""
import pickle

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.linear_model import BayesianRidge, LinearRegression
from sklearn.model_selection import GridSearchCV, KFold, cross_val_score, cross_validate
from sklearn.neighbors import KNeighborsRegressor

from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.metrics import ause_score, coverage_score
from bayesrisk.metrics.scorers import (
    ause_data_scorer,
    ause_model_scorer,
    ause_total_scorer,
    AUSEScorer,
    calibration95_scorer,
    coverage95_scorer,
    get_scorer,
    get_scorer_dict,
    make_ause_scorer,
    make_coverage_scorer,
    make_interval_width_scorer,
)
from bayesrisk._protocol import predict_interval


class KNNUncertaintyRegressor(KNeighborsRegressor):
    """KNN whose data uncertainty is the neighbours' target variance, model = that / k."""

    def predict_uncertainty(self, X):
        _, ind = self.kneighbors(X)
        neigh = np.asarray(self._y)[ind]
        var = neigh.var(axis=1)
        return UncertaintyDecomposition(mean=neigh.mean(axis=1), data=var,
                                        model=var / self.n_neighbors)


class KNNIntervalRegressor(KNNUncertaintyRegressor):
    """Adds predict_interval from the neighbours' empirical quantiles."""

    def predict_interval(self, X, confidence_level=0.95):
        _, ind = self.kneighbors(X)
        neigh = np.asarray(self._y)[ind]
        a = (1 - confidence_level) / 2
        return np.quantile(neigh, a, axis=1), np.quantile(neigh, 1 - a, axis=1)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, size=(240, 1))
    y = np.sin(6 * X[:, 0]) + rng.normal(size=240) * (0.05 + 0.6 * X[:, 0])
    return X, y


def test_ause_scorer_value_matches_metric(data):
    X, y = data
    est = KNNUncertaintyRegressor(n_neighbors=15).fit(X, y)
    res = est.predict_uncertainty(X)
    for kind, scorer in (("total", ause_total_scorer), ("data", ause_data_scorer),
                         ("model", ause_model_scorer)):
        assert scorer(est, X, y) == pytest.approx(-ause_score(y, res.mean, res.get(kind)))
    # model and model_bound rank the same in exact arithmetic; here the KNN variances of
    # identical neighbour sets differ by rounding (summation order) and sqrt can merge
    # such near-ties, so only approximate agreement is expected
    assert make_ause_scorer("model_bound")(est, X, y) == pytest.approx(
        ause_model_scorer(est, X, y), abs=5e-3)
    kw = make_ause_scorer("data", n_steps=20, error="squared")(est, X, y)
    assert kw == pytest.approx(-ause_score(y, res.mean, res.data, n_steps=20, error="squared"))
    # the heteroscedastic noise is learnt: better than a random ranking
    rand = -ause_score(y, res.mean, np.random.default_rng(1).random(len(y)))
    assert ause_data_scorer(est, X, y) > rand


def test_coverage_calibration_width(data):
    X, y = data
    est = KNNUncertaintyRegressor(n_neighbors=15).fit(X, y)
    res = est.predict_uncertainty(X)
    sd = np.sqrt(res.total)
    lo, hi = res.mean - 1.959963984540054 * sd, res.mean + 1.959963984540054 * sd
    cov = coverage_score(y, lo, hi)
    assert coverage95_scorer(est, X, y) == pytest.approx(cov)
    assert calibration95_scorer(est, X, y) == pytest.approx(-abs(cov - 0.95))
    assert make_interval_width_scorer()(est, X, y) == pytest.approx(-np.mean(hi - lo))
    assert 0.0 <= make_coverage_scorer(0.5)(est, X, y) <= cov


def test_interval_sources(data):
    X, y = data
    # 1. predict_interval wins
    est = KNNIntervalRegressor(n_neighbors=15).fit(X, y)
    lo, hi = est.predict_interval(X, confidence_level=0.8)
    assert make_coverage_scorer(0.8)(est, X, y) == pytest.approx(coverage_score(y, lo, hi))
    # 3. predict(X, return_std=True)
    br = BayesianRidge().fit(X, y)
    mean, std = br.predict(X, return_std=True)
    lo, hi = predict_interval(br, X, 0.95)
    np.testing.assert_allclose(hi - lo, 2 * 1.959963984540054 * std)
    assert 0 <= coverage95_scorer(br, X, y) <= 1
    # none available -> clear error
    with pytest.raises(TypeError, match="offers no interval"):
        coverage95_scorer(LinearRegression().fit(X, y), X, y)
    with pytest.raises(TypeError, match="no predict_uncertainty"):
        ause_total_scorer(LinearRegression().fit(X, y), X, y)


def test_grid_search_single_metric(data):
    X, y = data
    gs = GridSearchCV(KNNUncertaintyRegressor(), {"n_neighbors": [3, 20]},
                      scoring=ause_data_scorer, cv=KFold(3))
    gs.fit(X, y)
    scores = gs.cv_results_["mean_test_score"]
    assert np.all(np.isfinite(scores)) and np.all(scores <= 1e-12)
    assert gs.best_params_["n_neighbors"] == [3, 20][int(np.argmax(scores))]
    assert isinstance(gs.best_estimator_, KNNUncertaintyRegressor)


def test_grid_search_multi_metric_refit_and_n_jobs(data):
    X, y = data
    scoring = {"ause": ause_total_scorer, "calibration": calibration95_scorer,
               "coverage": coverage95_scorer, "width": make_interval_width_scorer()}
    gs = GridSearchCV(KNNUncertaintyRegressor(), {"n_neighbors": [5, 30]},
                      scoring=scoring, refit="calibration", cv=3, n_jobs=2)
    gs.fit(X, y)
    for name in scoring:
        assert np.all(np.isfinite(gs.cv_results_[f"mean_test_{name}"]))
    cal = gs.cv_results_["mean_test_calibration"]
    assert gs.best_index_ == int(np.argmax(cal))
    assert gs.score(X, y) == pytest.approx(calibration95_scorer(gs.best_estimator_, X, y))


def test_cross_val_score_and_scorer_dict(data):
    X, y = data
    est = KNNUncertaintyRegressor(n_neighbors=10)
    s = cross_val_score(est, X, y, scoring=ause_model_scorer, cv=3)
    assert s.shape == (3,) and np.all(s <= 1e-12)
    out = cross_validate(est, X, y, scoring=get_scorer_dict(), cv=3)
    assert {"test_ause_total", "test_coverage95", "test_interval_width95"} <= set(out)
    assert np.all((out["test_coverage95"] >= 0) & (out["test_coverage95"] <= 1))


def test_repr_pickle_equality():
    s = make_ause_scorer("data", n_steps=20, fractions=np.array([0.0, 0.5]))
    assert repr(s) == "make_ause_scorer(kind='data', n_steps=20, fractions=(0.0, 0.5))"
    assert repr(ause_total_scorer) == "make_ause_scorer(kind='total')"
    assert repr(calibration95_scorer) == "make_calibration_scorer(confidence_level=0.95)"
    assert repr(make_interval_width_scorer(0.8)) == "make_interval_width_scorer(confidence_level=0.8)"
    for scorer in [s, *get_scorer_dict().values()]:
        back = pickle.loads(pickle.dumps(scorer))
        assert back == scorer and repr(back) == repr(scorer)
        assert hash(back) == hash(scorer)
    assert get_scorer("coverage95") == coverage95_scorer
    assert make_ause_scorer("data") != make_ause_scorer("model")
    assert isinstance(clone(KNNUncertaintyRegressor()), KNNUncertaintyRegressor)


def test_scorer_argument_errors(data):
    X, y = data
    with pytest.raises(ValueError, match="kind must be one of"):
        make_ause_scorer("aleatoric")
    with pytest.raises(TypeError, match="groups and mask"):
        AUSEScorer("total", groups=[0, 1])
    with pytest.raises(ValueError, match="reduction='none'"):
        make_ause_scorer(reduction="none")
    with pytest.raises(ValueError, match="confidence_level"):
        make_coverage_scorer(95)
    with pytest.raises(ValueError, match="unknown scorer"):
        get_scorer("ause")
    est = KNNUncertaintyRegressor(n_neighbors=5).fit(X, y)
    with pytest.raises(ValueError, match="shape mismatch"):
        ause_total_scorer(est, X, y[:-1])
    y_nan = y.copy()
    y_nan[3] = np.nan
    with pytest.raises(ValueError, match="y_true contains NaN"):
        ause_total_scorer(est, X, y_nan)


def test_missing_component_is_clear(data):
    X, y = data

    class DataOnly(KNNUncertaintyRegressor):
        def predict_uncertainty(self, X):
            res = super().predict_uncertainty(X)
            return UncertaintyDecomposition(mean=res.mean, data=res.data)

    est = DataOnly(n_neighbors=5).fit(X, y)
    assert np.isfinite(ause_total_scorer(est, X, y))
    with pytest.raises(ValueError, match="no 'model' uncertainty"):
        ause_model_scorer(est, X, y)


def test_negative_variance_is_clear(data):
    X, y = data

    class Broken(KNNUncertaintyRegressor):
        def predict_uncertainty(self, X):
            res = super().predict_uncertainty(X)
            return UncertaintyDecomposition(mean=res.mean, data=res.data - 1.0)

    est = Broken(n_neighbors=5).fit(X, y)
    with pytest.raises(ValueError, match="negative or NaN"):
        coverage95_scorer(est, X, y)
    # AUSE only ranks, so a shifted (negative) score is still accepted
    assert np.isfinite(ause_total_scorer(est, X, y))


def test_scorers_reach_through_a_pipeline_with_a_scaler():
    """make_pipeline(StandardScaler(), BayesRiskRegressor(...)) can be scored and grid-searched."""
    from sklearn.model_selection import GridSearchCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from bayesrisk.meta import BayesRiskRegressor
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.metrics import make_ause_scorer, make_coverage_scorer

    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 3)) * [1.0, 10.0, 100.0]
    y = X[:, 0] + rng.normal(scale=0.1 + 0.5 * (X[:, 1] > 0), size=300)
    pipe = make_pipeline(StandardScaler(), BayesRiskRegressor(nuq=NUQKernelRegressor(bandwidth=0.5, n_neighbors=30)))
    pipe.fit(X, y)
    assert np.isfinite(make_ause_scorer(kind="total")(pipe, X, y))
    assert 0.0 <= make_coverage_scorer()(pipe, X, y) <= 1.0
    search = GridSearchCV(pipe, {"bayesriskregressor__nuq__bandwidth": [0.3, 1.0]},
                          scoring={"ause": make_ause_scorer(kind="total"), "cov": make_coverage_scorer()},
                          refit="ause", cv=2).fit(X, y)
    assert search.best_params_["bayesriskregressor__nuq__bandwidth"] in (0.3, 1.0)
