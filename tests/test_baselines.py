"""General (non-stereo) baselines: bootstrap family, deep ensemble, MC dropout."""
import pickle

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.linear_model import LinearRegression, Ridge
from sklearn.neighbors import KNeighborsRegressor

from bayesrisk.baselines import BootstrapRegressor, DeepEnsembleRegressor, MCDropoutRegressor, combine_members
from bayesrisk.ordinal import OrdinalDistributionRegressor


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(60, 2))
    y = X[:, 0] + 0.1 * (1 + X[:, 1]) * rng.normal(size=60)
    return X, y


def _odr(**kw):
    return OrdinalDistributionRegressor(n_bins=8, max_epochs=2, hidden_layer_sizes=(8,), random_state=0, **kw)


def test_combine_members_is_law_of_total_variance():
    rng = np.random.default_rng(1)
    means, datas = rng.normal(size=(5, 7)), rng.uniform(0.1, 1, size=(5, 7))
    res = combine_members(means, datas)
    mixture_var = np.mean(datas + means**2, axis=0) - np.mean(means, axis=0) ** 2
    np.testing.assert_allclose(res.total, mixture_var)
    np.testing.assert_array_equal(res.total, res.data + res.model)


@pytest.mark.parametrize("kind", ["wild", "multiplier", "pairs"])
def test_bootstrap_linear(data, kind):
    X, y = data
    bs = BootstrapRegressor(Ridge(), n_estimators=4, kind=kind, random_state=0).fit(X, y)
    res = bs.predict_uncertainty(X[:5])
    assert res.mean.shape == res.data.shape == res.model.shape == (5,)
    assert np.all(np.isfinite(res.total)) and np.all(res.model >= 0)
    np.testing.assert_array_equal(res.total, res.data + res.model)
    np.testing.assert_allclose(res.data, bs.residual_variance_)  # Ridge gives no data variance
    lo, hi = bs.predict_interval(X[:5])
    assert np.all(lo < res.mean) and np.all(res.mean < hi)
    assert bs.multiplier_method_ == ("sample_weight" if kind == "multiplier" else None)


def test_bootstrap_reproducible_and_clonable(data):
    X, y = data
    a = BootstrapRegressor(_odr(), n_estimators=2, kind="wild", random_state=3).fit(X, y)
    b = clone(a).fit(X, y)
    ra, rb = a.predict_uncertainty(X[:4]), b.predict_uncertainty(X[:4])
    np.testing.assert_array_equal(ra.model, rb.model)
    np.testing.assert_array_equal(ra.data, rb.data)
    c = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(c.predict(X[:4]), a.predict(X[:4]))


def test_multiplier_weights_the_odr_loss_and_falls_back_to_resampling(data):
    X, y = data
    # OrdinalDistributionRegressor.fit takes sample_weight (weighted OR loss): the
    # multiplier bootstrap weights each member's loss, as the method prescribes
    bs = BootstrapRegressor(_odr(), n_estimators=2, kind="multiplier", random_state=0).fit(X, y)
    assert bs.multiplier_method_ == "sample_weight"
    assert bs.base_estimator_ is None  # members give their own data variance
    res = bs.predict_uncertainty(X[:3])
    assert np.all(res.data > 0) and np.all(np.isfinite(res.model))
    # a regressor without sample_weight: the weights become resampling probabilities
    knn = BootstrapRegressor(KNeighborsRegressor(), n_estimators=2, kind="multiplier",
                             random_state=0).fit(X, y)
    assert knn.multiplier_method_ == "resample"
    assert np.all(np.isfinite(knn.predict_uncertainty(X[:3]).model))


def test_deep_ensemble(data):
    X, y = data
    ens = DeepEnsembleRegressor(_odr(), n_estimators=3, random_state=0).fit(X, y)
    res = ens.predict_uncertainty(X[:4])
    assert np.all(res.model > 0)
    np.testing.assert_array_equal(res.total, res.data + res.model)
    with pytest.raises(ValueError, match="random_state"):
        DeepEnsembleRegressor(LinearRegression()).fit(X, y)


def test_mc_dropout(data):
    X, y = data
    mc = MCDropoutRegressor(_odr(dropout=0.3), n_samples=5, random_state=0).fit(X, y)
    r1, r2 = mc.predict_uncertainty(X[:4]), mc.predict_uncertainty(X[:4])
    np.testing.assert_array_equal(r1.model, r2.model)  # seeded passes
    assert np.all(r1.model > 0) and np.all(r1.data > 0)
    # the fitted module is back in eval mode: plain predictions are deterministic
    np.testing.assert_array_equal(mc.estimator_.predict(X[:4]), mc.estimator_.predict(X[:4]))
    with pytest.raises(ValueError, match="dropout"):
        MCDropoutRegressor(_odr(), n_samples=3).fit(X, y)


def test_parameter_validation(data):
    X, y = data
    with pytest.raises(ValueError, match="kind"):
        BootstrapRegressor(Ridge(), kind="bayes").fit(X, y)
    with pytest.raises(ValueError, match="n_estimators"):
        BootstrapRegressor(Ridge(), n_estimators=1).fit(X, y)
