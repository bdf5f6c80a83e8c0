import pickle
from importlib.util import find_spec

import numpy as np
import pytest
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.exceptions import NotFittedError
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, WhiteKernel
from sklearn.linear_model import Ridge
from sklearn.model_selection import GridSearchCV
from sklearn.neighbors import KNeighborsRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils.estimator_checks import parametrize_with_checks

from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor

pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


# No expected failures. (GaussianProcessRegressor is left out here only for speed;
# it is exercised below.)
@parametrize_with_checks([
    BayesRiskRegressor(),
    BayesRiskRegressor(Ridge(), data_uncertainty="nuq"),
    BayesRiskRegressor(KNeighborsRegressor(), nuq=NUQKernelRegressor(bandwidth="scott")),
])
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
    mean, std = est.regressor_.predict(X[:7], return_std=True)
    np.testing.assert_allclose(res.mean, mean)
    np.testing.assert_allclose(res.data, std ** 2)


def test_knn_and_explicit_choices():
    X, y = _data()
    est = BayesRiskRegressor(KNeighborsRegressor(), data_uncertainty="nuq").fit(X, y)
    assert est.data_uncertainty_ == "nuq"
    with pytest.raises(ValueError, match="data_uncertainty='regressor'"):
        BayesRiskRegressor(Ridge(), data_uncertainty="regressor").fit(X, y)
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
    np.testing.assert_allclose(hi - lo, 2.0)  # delegated to the regressor
    est = BayesRiskRegressor(_WithUncertainty(), embedding="input",
                             data_uncertainty="nuq").fit(X, y)
    assert est.nuq_.n_features_in_ == 3 and est.data_uncertainty_ == "nuq"


def test_prefit():
    X, y = _data()
    ridge = Ridge(alpha=3.0).fit(X, y)
    est = BayesRiskRegressor(ridge, prefit=True).fit(X[:50], y[:50])
    assert est.regressor_ is ridge
    np.testing.assert_allclose(est.predict(X), ridge.predict(X))
    with pytest.raises(NotFittedError):
        BayesRiskRegressor(Ridge(), prefit=True).fit(X, y)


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


@pytest.mark.skipif(find_spec("bayesrisk.scorers") is None, reason="scorers not written yet")
def test_multi_metric_scoring_with_refit():
    from bayesrisk.scorers import make_ause_scorer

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
    own = est.regressor_.predict_uncertainty(X[:20])
    np.testing.assert_allclose(res.data, own.data)
    assert all(np.all(np.isfinite(p)) for p in (res.mean, res.data, res.model))
    lo, hi = est.predict_interval(X[:20])
    assert np.all(lo <= hi)
