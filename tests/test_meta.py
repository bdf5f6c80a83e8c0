import pickle
import warnings
from importlib.util import find_spec

import numpy as np
import pytest
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.exceptions import NotFittedError
from sklearn.frozen import FrozenEstimator
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, WhiteKernel
from sklearn.linear_model import LinearRegression, Ridge
from sklearn.model_selection import GridSearchCV
from sklearn.neighbors import KNeighborsRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.estimator_checks import check_estimator, parametrize_with_checks

from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor

pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


def _small_odr(**kw):
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    params = dict(n_bins=16, max_epochs=20, lr=1e-2, batch_size=32, hidden_layer_sizes=(32,),
                  random_state=0)
    params.update(kw)
    return OrdinalDistributionRegressor(**params)


# One expected failure, for the wrappers whose prediction does not treat a weight of 2 as a
# repeated sample: KNeighborsRegressor takes no sample_weight, ODR trains on mini-batches.
# (The check compares predictions only, so the linear regressors pass.)
# (GaussianProcessRegressor is left out here only for speed; it is exercised below.)
SAMPLE_WEIGHT_XFAIL = {
    "check_sample_weight_equivalence_on_dense_data":
        "the regressor's own prediction is not weight-equals-repeat (no sample_weight, or SGD)",
}


def _xfails(est):
    linear = isinstance(est.estimator, (LinearRegression, Ridge))
    return {} if linear else SAMPLE_WEIGHT_XFAIL


@parametrize_with_checks([
    BayesRiskRegressor(LinearRegression()),  # the default's gradient boosting: test_default_passes_check_estimator
    BayesRiskRegressor(Ridge(), data_uncertainty="nuq"),
    BayesRiskRegressor(KNeighborsRegressor(), nuq=NUQKernelRegressor(bandwidth="scott")),
    BayesRiskRegressor(_small_odr()),
    BayesRiskRegressor(LinearRegression(), nuq_target="residual", random_state=0),
], expected_failed_checks=_xfails)
def test_sklearn_compatible(estimator, check):
    check(estimator)


def _data(n=200, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    y = X @ np.arange(1.0, d + 1) + 0.3 * rng.normal(size=n)
    return X, y


class _WithUncertainty(RegressorMixin, BaseEstimator):
    """Toy regressor with transform, predict_uncertainty and predict_interval."""

    def fit(self, X, y):
        self.coef_ = np.linalg.lstsq(X, y, rcond=None)[0]
        return self

    def predict(self, X):
        return X @ self.coef_

    def transform(self, X):
        return X[:, :1] * 2.0

    def predict_uncertainty(self, X):
        return UncertaintyDecomposition(mean=self.predict(X), data=np.full(len(X), 0.25))

    def predict_interval(self, X, confidence_level=0.95):
        m = self.predict(X)
        return m - 1.0, m + 1.0


def test_ridge_uses_input_embedding_and_nuq_data():
    X, y = _data()
    est = BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor(bandwidth=0.5)).fit(X, y)
    assert est.embedding_ == "input" and est.data_uncertainty_ == "nuq"
    res = est.predict_uncertainty(X[:10])
    np.testing.assert_allclose(res.mean, Ridge().fit(X, y).predict(X[:10]))
    nuq = NUQKernelRegressor(bandwidth=0.5).fit(X, y).predict_uncertainty(X[:10])
    np.testing.assert_allclose(res.data, nuq.data)
    np.testing.assert_allclose(res.model, nuq.model)
    lo, hi = est.predict_interval(X[:10], confidence_level=0.9)
    np.testing.assert_allclose((hi - lo) / 2, 1.6448536269514722 * np.sqrt(res.total))
    with pytest.raises(ValueError, match="confidence_level"):
        est.predict_interval(X, confidence_level=1.5)


def test_gaussian_process_return_std_is_data():
    X, y = _data(80)
    gpr = GaussianProcessRegressor(RBF() + WhiteKernel(), random_state=0)
    est = BayesRiskRegressor(gpr).fit(X, y)
    assert est.data_uncertainty_ == "return_std"
    res = est.predict_uncertainty(X[:7])
    mean, std = est.estimator_.predict(X[:7], return_std=True)
    np.testing.assert_allclose(res.mean, mean)
    np.testing.assert_allclose(res.data, std ** 2)


def test_knn_and_explicit_choices():
    X, y = _data()
    est = BayesRiskRegressor(KNeighborsRegressor(), data_uncertainty="nuq").fit(X, y)
    assert est.data_uncertainty_ == "nuq"
    with pytest.raises(ValueError, match="data_uncertainty='estimator'"):
        BayesRiskRegressor(Ridge(), data_uncertainty="estimator").fit(X, y)
    with pytest.raises(ValueError, match="transform"):
        BayesRiskRegressor(Ridge(), embedding="transform").fit(X, y)
    with pytest.raises(ValueError, match="embedding"):
        BayesRiskRegressor(Ridge(), embedding="pca").fit(X, y)
    with pytest.raises(TypeError, match="nuq"):
        BayesRiskRegressor(Ridge(), nuq=Ridge()).fit(X, y)


def test_regressor_with_transform_and_uncertainty():
    X, y = _data()
    est = BayesRiskRegressor(_WithUncertainty(), nuq=NUQKernelRegressor(bandwidth=0.3)).fit(X, y)
    assert est.embedding_ == "transform" and est.data_uncertainty_ == "predict_uncertainty"
    assert est.nuq_.n_features_in_ == 1
    res = est.predict_uncertainty(X[:5])
    np.testing.assert_allclose(res.data, 0.25)
    lo, hi = est.predict_interval(X[:5])
    # not the regressor's own interval (which has no model part): Gaussian of the total
    np.testing.assert_allclose((hi - lo) / 2, 1.959963984540054 * np.sqrt(res.total))
    est = BayesRiskRegressor(_WithUncertainty(), embedding="input",
                             data_uncertainty="nuq").fit(X, y)
    assert est.nuq_.n_features_in_ == 3 and est.data_uncertainty_ == "nuq"


def test_frozen_estimator_is_used_as_is():
    X, y = _data()
    ridge = Ridge(alpha=3.0).fit(X, y)
    frozen = FrozenEstimator(ridge)
    est = BayesRiskRegressor(frozen).fit(X[:50], y[:50])
    assert est.estimator_ is frozen and est.estimator_.estimator is ridge
    assert clone(est).estimator is frozen  # clone keeps the frozen object
    np.testing.assert_allclose(est.predict(X), ridge.predict(X))
    assert "prefit" not in est.get_params()  # one way to say "already fitted"
    with pytest.raises(NotFittedError):
        BayesRiskRegressor(FrozenEstimator(Ridge())).fit(X, y)


def test_pipeline_grid_search_clone_pickle():
    X, y = _data(240)
    X = X * [1.0, 100.0, 0.01] + 5.0
    pipe = make_pipeline(StandardScaler(), BayesRiskRegressor(Ridge()))
    gs = GridSearchCV(pipe, {"bayesriskregressor__nuq": [NUQKernelRegressor(bandwidth=b)
                                                         for b in (0.3, 1.0)]}, cv=3)
    gs.fit(X, y)
    best = gs.best_estimator_
    assert best.predict(X).shape == (240,) and best.score(X, y) > 0.9
    # Pipeline does not forward predict_uncertainty: call the last step on the
    # transformed features.
    res = best[-1].predict_uncertainty(best[:-1].transform(X))
    assert res.model.shape == (240,) and np.all(np.isfinite(res.total))
    again = pickle.loads(pickle.dumps(best))
    np.testing.assert_array_equal(again[-1].predict_uncertainty(again[:-1].transform(X)).model,
                                  res.model)
    refit = clone(best).fit(X, y)
    np.testing.assert_array_equal(refit.predict(X), best.predict(X))


@pytest.mark.skipif(find_spec("bayesrisk.metrics.scorers") is None, reason="scorers not written yet")
def test_multi_metric_scoring_with_refit():
    from bayesrisk.metrics import make_ause_scorer

    X, y = _data(240)
    est = BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor())
    gs = GridSearchCV(est, {"nuq__bandwidth": [0.3, 1.0]}, cv=3, refit="model",
                      scoring={"model": make_ause_scorer(kind="model"),
                               "data": make_ause_scorer(kind="data"), "r2": "r2"}).fit(X, y)
    assert np.all(np.isfinite(gs.cv_results_["mean_test_model"]))
    assert gs.best_params_["nuq__bandwidth"] in (0.3, 1.0)


@pytest.mark.skipif(find_spec("bayesrisk.ordinal") is None, reason="ordinal not written yet")
def test_with_ordinal_distribution_regressor():
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    X, y = _data(200)
    odr = OrdinalDistributionRegressor(n_bins=16, hidden_layer_sizes=(16,), max_epochs=5,
                                       random_state=0)
    est = BayesRiskRegressor(odr, nuq=NUQKernelRegressor(bandwidth="scott")).fit(X, y)
    assert est.embedding_ == "transform" and est.data_uncertainty_ == "predict_uncertainty"
    res = est.predict_uncertainty(X[:20])
    own = est.estimator_.predict_uncertainty(X[:20])
    np.testing.assert_allclose(res.data, own.data)
    assert all(np.all(np.isfinite(p)) for p in (res.mean, res.data, res.model))
    lo, hi = est.predict_interval(X[:20])
    assert np.all(lo <= hi)


# ---------------------------------------------------------------- predict(return_std=True), the predictive distribution
def test_predict_return_std_is_sqrt_total():
    X, y = _data()
    est = BayesRiskRegressor(Ridge()).fit(X, y)
    mean, std = est.predict(X[:8], return_std=True)
    res = est.predict_uncertainty(X[:8])
    np.testing.assert_array_equal(mean, res.mean)
    np.testing.assert_allclose(std, np.sqrt(res.data + res.model))
    np.testing.assert_array_equal(est.predict(X[:8]), mean)


def test_pipeline_with_gaussian_process_is_seen_as_return_std():
    X, y = _data(60)
    pipe = make_pipeline(StandardScaler(),
                         GaussianProcessRegressor(RBF() + WhiteKernel(), random_state=0))
    est = BayesRiskRegressor(pipe).fit(X, y)
    assert est.data_uncertainty_ == "return_std"
    _, std = est.estimator_.predict(X[:5], return_std=True)
    np.testing.assert_allclose(est.predict_uncertainty(X[:5]).data, std ** 2)
    # a pipeline ending in a regressor without return_std is not
    assert BayesRiskRegressor(make_pipeline(StandardScaler(), Ridge())).fit(
        X, y).data_uncertainty_ == "nuq"


def test_default_nuq_parameters_are_routed():
    est = BayesRiskRegressor(Ridge())
    params = est.get_params()
    assert params["nuq"] is None and params["nuq__bandwidth"] == "knn"
    assert "estimator__alpha" in params and "regressor" not in est.get_params(deep=False)
    est.set_params(nuq__bandwidth=0.3)
    assert isinstance(est.nuq, NUQKernelRegressor) and est.nuq.bandwidth == 0.3
    assert BayesRiskRegressor().set_params(estimator__max_iter=7).estimator.max_iter == 7
    assert BayesRiskRegressor().get_params()["nuq"] is None  # defaults untouched
    X, y = _data(150)
    gs = GridSearchCV(BayesRiskRegressor(_small_odr(max_epochs=3)),
                      {"nuq__bandwidth": [0.5, "knn"]}, cv=2).fit(X, y)
    assert gs.best_params_["nuq__bandwidth"] in (0.5, "knn")
    assert gs.best_estimator_.nuq_.bandwidth == gs.best_params_["nuq__bandwidth"]


def test_sample_weight_reaches_regressor_and_nuq():
    X, y = _data(120)
    sw = np.random.default_rng(0).uniform(0.1, 3.0, size=120)
    est = BayesRiskRegressor(Ridge()).fit(X, y, sample_weight=sw)
    np.testing.assert_allclose(est.estimator_.coef_, Ridge().fit(X, y, sample_weight=sw).coef_)
    nuq = NUQKernelRegressor().fit(X, y, sample_weight=sw)
    np.testing.assert_allclose(est.predict_uncertainty(X[:5]).model,
                               nuq.predict_uncertainty(X[:5]).model)
    with pytest.warns(UserWarning, match="does not accept sample_weight"):
        BayesRiskRegressor(KNeighborsRegressor()).fit(X, y, sample_weight=sw)


def test_pmf_interval_widened_by_the_model_variance():
    X, y = _data(300)
    est = BayesRiskRegressor(_small_odr()).fit(X, y)
    Q = np.vstack([X[:20], X[:5] + 8.0])  # the last five far from the data
    own_lo, own_hi = est.estimator_.predict_interval(Q)
    lo, hi = est.predict_interval(Q)
    assert not np.allclose(lo, own_lo) or not np.allclose(hi, own_hi)
    assert np.all(lo <= own_lo) and np.all(hi >= own_hi)
    assert np.all((hi - lo)[20:] > 2 * (own_hi - own_lo)[20:])  # tau^2 large off the data
    # exact quantiles of PMF (+) N(0, tau^2), checked by Monte Carlo for one row
    tau2 = est.nuq_.predict_uncertainty(est._embed(Q)).model
    dist = est.estimator_.predict_distribution(Q)
    ilo, ihi = est.predict_interval(Q, confidence_level=0.8, interpolate=True)
    rng = np.random.default_rng(0)
    i = 21
    k = rng.choice(dist.n_bins, size=400000, p=dist.pmf[i] / dist.pmf[i].sum())
    draws = (dist.edges[k] + rng.uniform(size=k.size) * dist.widths[k]
             + np.sqrt(tau2[i]) * rng.normal(size=k.size))
    np.testing.assert_allclose([ilo[i], ihi[i]], np.quantile(draws, [0.1, 0.9]),
                               atol=0.02 * (ihi[i] - ilo[i]))
    # several levels: (n_samples, n_levels)
    mlo, mhi = est.predict_interval(Q, confidence_level=[0.8, 0.95])
    assert mlo.shape == mhi.shape == (25, 2)
    np.testing.assert_array_equal(mlo[:, 1], lo)


def test_default_wrapper_runs_without_warning_and_tau2_grows_off_the_data():
    from sklearn.datasets import make_friedman1
    from sklearn.ensemble import RandomForestRegressor

    X, y = make_friedman1(1500, noise=1.0, random_state=0)
    inside = X[:, 0] < 0.7
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = BayesRiskRegressor(RandomForestRegressor(n_estimators=20, random_state=0))
        est.fit(X[inside][:700], y[inside][:700])
        tau_in = np.median(est.predict_uncertainty(X[inside][700:]).model)
        tau_out = np.median(est.predict_uncertainty(X[~inside]).model)
    assert tau_out > 5 * tau_in, (tau_in, tau_out)


def test_default_regressor_is_gradient_boosting():
    X, y = _data(150)
    est = BayesRiskRegressor().fit(X, y)
    assert isinstance(est.estimator_, HistGradientBoostingRegressor)
    assert est.estimator_.min_samples_leaf == 5 and est.estimator is None
    assert est.data_uncertainty_ == "nuq" and est.embedding_ == "input"


@pytest.mark.slow
def test_default_passes_check_estimator():
    check_estimator(BayesRiskRegressor(), expected_failed_checks=SAMPLE_WEIGHT_XFAIL)


def test_dataframe_reaches_a_wrapped_pipeline_untouched():
    """(docs/reliability.md C1) a ColumnTransformer selecting columns by name gets the DataFrame."""
    pd = pytest.importorskip("pandas")
    from sklearn.compose import ColumnTransformer
    from sklearn.linear_model import BayesianRidge
    from sklearn.preprocessing import OneHotEncoder

    rng = np.random.default_rng(0)
    X = rng.normal(size=(80, 2))
    y = X @ [1.0, -1.0] + 0.1 * rng.normal(size=80)
    df = pd.DataFrame({"a": X[:, 0], "b": X[:, 1]})
    pipe = make_pipeline(ColumnTransformer([("n", StandardScaler(), ["a", "b"])]), BayesianRidge())
    est = BayesRiskRegressor(pipe, nuq=NUQKernelRegressor(n_neighbors=5)).fit(df, y)
    res = est.predict_uncertainty(df.iloc[:4])
    assert res.model.shape == (4,) and list(est.feature_names_in_) == ["a", "b"]
    # NUQ on the input needs numbers: string columns are named, not a numpy conversion error
    dfc = df.assign(c=np.where(X[:, 0] > 0, "hi", "lo"))
    cat = make_pipeline(ColumnTransformer([("n", StandardScaler(), ["a", "b"]), ("c", OneHotEncoder(), ["c"])]),
                        BayesianRidge())
    with pytest.raises(ValueError, match="non-numeric columns"):
        BayesRiskRegressor(cat).fit(dfc, y)


# --------------------------------------------------------------------------- nuq_target="residual"
def _quadratic(n=600, seed=0):
    """y = x^2 + noise on [-1, 1]: a straight line is biased by about +1/3 at x = 0 and
    -2/3 at the ends (its least-squares fit is the constant 1/3)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 1))
    return X, X[:, 0] ** 2 + 0.05 * rng.normal(size=n)


def test_residual_model_part_is_the_squared_local_bias():
    X, y = _quadratic()
    nuq = NUQKernelRegressor(bandwidth=0.05, n_neighbors=50)
    est = BayesRiskRegressor(LinearRegression(), nuq=nuq, nuq_target="residual", random_state=0).fit(X, y)
    res = est.predict_uncertainty(np.array([[0.0], [-0.95], [0.95]]))
    # U_m = b^2 + tau^2 with b the local mean of the residuals g_hat - y: (1/3)^2 at 0, (2/3)^2 near
    # the ends (minus the 0.95 offset), the line's squared bias; tau^2 is small inside the data
    np.testing.assert_allclose(res.model, [1 / 9, (0.95**2 - 1 / 3) ** 2, (0.95**2 - 1 / 3) ** 2], rtol=0.2)
    # the data part is the residuals' local variance around b: the noise, 0.05^2, where the
    # residual is flat (x = 0; near the ends its slope within the window adds to it)
    np.testing.assert_allclose(res.data[0], 0.05**2, rtol=0.5)
    # NUQ on the targets instead: its tau^2 is the variance of a kernel mean, blind to the line's bias
    plain = BayesRiskRegressor(LinearRegression(), nuq=nuq).fit(X, y)
    assert np.all(plain.predict_uncertainty(np.array([[0.0]])).model < 0.01 * res.model[0])
    assert est.residuals_.shape == (600,) and plain.residuals_ is None


def test_residual_model_part_widens_far_from_the_training_data():
    from sklearn.ensemble import RandomForestRegressor

    X, y = _quadratic(400)
    est = BayesRiskRegressor(RandomForestRegressor(n_estimators=20, min_samples_leaf=3, random_state=0),
                             nuq_target="residual", random_state=0).fit(X, y)
    inside = est.predict_uncertainty(np.linspace(-0.8, 0.8, 9)[:, None]).model
    outside = est.predict_uncertainty(np.array([[1.5], [2.0], [3.0]])).model
    assert outside[0] > 10 * inside.max() and outside[1:].min() > 1000 * inside.max(), (inside, outside)
    # and the intervals with it
    lo, hi = est.predict_interval(np.array([[0.0], [2.0]]))
    assert hi[1] - lo[1] > 10 * (hi[0] - lo[0])


def test_residuals_are_out_of_fold_and_seeded():
    X, y = _quadratic(300)
    knn = KNeighborsRegressor(1)  # in-sample residuals of 1-NN are exactly 0
    a = BayesRiskRegressor(knn, nuq_target="residual", random_state=0).fit(X, y)
    b = BayesRiskRegressor(knn, nuq_target="residual", random_state=0).fit(X, y)
    c = BayesRiskRegressor(knn, nuq_target="residual", random_state=1).fit(X, y)
    assert np.all(a.residuals_ != 0)
    np.testing.assert_array_equal(a.residuals_, b.residuals_)
    assert not np.array_equal(a.residuals_, c.residuals_)
    # each residual comes from a model without that sample: 1-NN on the other folds
    train = np.abs(a.residuals_ + y - knn.fit(X, y).predict(X))
    assert np.all(train > 0)
    again = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(again.predict_uncertainty(X[:20]).model, a.predict_uncertainty(X[:20]).model)
    refit = clone(a).fit(X, y)
    np.testing.assert_array_equal(refit.residuals_, a.residuals_)
    assert clone(a).get_params()["nuq_target"] == "residual"


def test_residuals_of_a_frozen_regressor_are_its_own():
    X, y = _quadratic(300)
    line = LinearRegression().fit(X[:150], y[:150])
    est = BayesRiskRegressor(FrozenEstimator(line), nuq_target="residual").fit(X[150:], y[150:])
    np.testing.assert_allclose(est.residuals_, line.predict(X[150:]) - y[150:])


class _RecordsWeights(RegressorMixin, BaseEstimator):
    def fit(self, X, y, sample_weight=None):
        self.n_weights_ = None if sample_weight is None else len(sample_weight)
        self.mean_ = float(np.average(y, weights=sample_weight))
        return self

    def predict(self, X):
        return np.full(len(X), self.mean_)


def test_residual_folds_get_their_sample_weights():
    X, y = _quadratic(100)
    w = np.ones(100)
    w[:50] = 0.0
    est = BayesRiskRegressor(_RecordsWeights(), nuq_target="residual", residual_cv=4,
                             random_state=0).fit(X, y, sample_weight=w)
    assert est.estimator_.n_weights_ == 100
    # a fold model fitted on weighted rows predicts their weighted mean: residuals of ~ mean(y[50:])
    assert abs(np.mean(est.residuals_ + y) - np.mean(y[50:])) < 0.05


@pytest.mark.parametrize("params, match", [
    (dict(nuq_target="disparity"), "nuq_target"),
    (dict(nuq_target="residual", residual_cv=1), "residual_cv"),
    (dict(nuq_target="residual", residual_cv=2.5), "residual_cv"),
    (dict(nuq_target="residual", residual_neighbors=[]), "residual_neighbors"),
    (dict(nuq_target="residual", residual_neighbors=[20, 0]), "residual_neighbors"),
    (dict(nuq_target="residual", residual_neighbors=20), "residual_neighbors"),
])
def test_residual_parameters_are_validated(params, match):
    X, y = _quadratic(50)
    with pytest.raises(ValueError, match=match):
        BayesRiskRegressor(LinearRegression(), **params).fit(X, y)


def test_residual_neighbors_are_chosen_by_held_out_error():
    X, y = _quadratic(400)
    est = BayesRiskRegressor(LinearRegression(), nuq_target="residual", random_state=0,
                             residual_neighbors=[5, 40, 300]).fit(X, y)
    scores = est.residual_scores_
    assert sorted(scores) == [5, 40, 300]  # 300 <= the 320 rows of a training fold
    assert est.nuq_.n_neighbors == min(scores, key=scores.get)
    # the line's residual is a smooth parabola: 5 neighbours are noisy, 300 blur it
    assert scores[40] < scores[5] and scores[40] < scores[300]
    fixed = BayesRiskRegressor(LinearRegression(), nuq=NUQKernelRegressor(n_neighbors=7), nuq_target="residual",
                               residual_neighbors=None, random_state=0).fit(X, y)
    assert fixed.nuq_.n_neighbors == 7 and fixed.residual_scores_ is None
    # candidates above a training fold's size are clipped to it
    small = BayesRiskRegressor(LinearRegression(), nuq_target="residual", random_state=0).fit(X[:60], y[:60])
    assert max(small.residual_scores_) == 48


def test_residual_folds_need_enough_samples():
    X, y = _quadratic(4)
    with pytest.raises(ValueError, match="at least 5 samples"):
        BayesRiskRegressor(LinearRegression(), nuq_target="residual").fit(X, y)
