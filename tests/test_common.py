"""Checks every estimator of the library must pass, beyond scikit-learn's check_estimator: bad
data to fit and predict named, unfitted use refused, single-sample and constant targets finite,
low-precision and object dtypes converted (docs/reliability.md lists the outcomes)."""
import warnings

import numpy as np
import pytest

from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor
from bayesrisk.ordinal import OrdinalDistributionRegressor

RNG = np.random.default_rng(0)


X = RNG.normal(size=(40, 3))


Y = X[:, 0] + 0.1 * RNG.normal(size=40)


def _make(name):
    if name == "odr":
        return OrdinalDistributionRegressor(n_bins=8, max_epochs=2, random_state=0)
    if name == "nuq":
        return NUQKernelRegressor(n_neighbors=5)
    return BayesRiskRegressor(estimator=OrdinalDistributionRegressor(n_bins=8, max_epochs=2, random_state=0),
                              nuq=NUQKernelRegressor(n_neighbors=5))


ESTIMATORS = ["odr", "nuq", "brr"]


def _with(a, idx, value):
    a = np.array(a, dtype=np.float64)
    a[idx] = value
    return a


pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


# --------------------------------------------------------------------------- bad input to every estimator: fit, predict, unfitted, edge cases
@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("X_, y_, match", [
    (_with(X, (0, 0), np.nan), Y, "Input X contains NaN"),
    (_with(X, (3, 1), np.inf), Y, "Input X contains infinity"),
    (_with(X, (3, 1), -np.inf), Y, "Input X contains infinity"),
    (X, _with(Y, 5, np.nan), "Input y contains NaN"),
    (X, _with(Y, 5, np.inf), "Input y contains infinity"),
    (X[:, 0], Y, "Expected 2D array, got 1D array"),
    (X[:, :, None], Y, "Found array with dim 3"),
    (X[:0], Y[:0], "0 sample"),
    (X, np.c_[Y, Y], "y should be a 1d array"),
    (X, Y[:-1], "inconsistent numbers of samples"),
    (np.full((40, 3), "a"), Y, "(could not convert string|not compatible with arrays of bytes/strings)"),
    (X[:, :0], Y, "0 feature"),
])
def test_fit_rejects_bad_data(name, X_, y_, match):
    with pytest.raises(ValueError, match=match):
        _make(name).fit(X_, y_)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_predict_rejects_bad_data(name):
    est = _make(name).fit(X, Y)
    with pytest.raises(ValueError, match="Input X contains NaN"):
        est.predict(_with(X, (1, 1), np.nan))
    with pytest.raises(ValueError, match="X has 2 features, but .* expecting 3 features"):
        est.predict(X[:, :2])
    with pytest.raises(ValueError, match="0 sample"):
        est.predict(X[:0])
    with pytest.raises(ValueError, match="Input X contains NaN"):
        est.predict_uncertainty(_with(X, (1, 1), np.nan))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_unfitted_estimator_raises(name):
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError, match="not fitted"):
        _make(name).predict(X)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_single_sample_is_finite(name):
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        est = _make(name).fit(X[:1], Y[:1])
    u = est.predict_uncertainty(X)
    for part in (u.mean, u.data, u.model):
        if part is not None:
            assert np.isfinite(part).all()
    if name != "odr":  # NUQ shrinks n_neighbors to n_samples and says so
        assert any("larger than n_samples=1" in str(w.message) for w in rec)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_constant_target_is_finite(name):
    est = _make(name).fit(X, np.full(40, 3.0))
    u = est.predict_uncertainty(X)
    assert np.isfinite(u.mean).all() and np.allclose(u.mean, 3.0, atol=0.5)
    for part in (u.data, u.model):
        if part is not None:
            assert np.isfinite(part).all() and (part >= 0).all()


@pytest.mark.parametrize("name", ESTIMATORS)
def test_low_precision_and_object_dtypes_are_converted(name):
    """float16/float32/int/object-of-numbers inputs are converted to float64 (sklearn's check_array);
    the float16 rounding is the only difference."""
    ref = _make(name).fit(X, Y).predict(X)
    for conv in (lambda a: a.astype(np.float16), lambda a: a.astype(object), lambda a: a.astype(np.float32)):
        out = _make(name).fit(conv(X), Y).predict(conv(X))
        assert out.dtype.kind == "f" and np.isfinite(out).all()
        np.testing.assert_allclose(out, ref, atol=0.1 if conv(X).dtype == np.float16 else 1e-5)


def test_odr_y_outside_fixed_range_raises():
    with pytest.raises(ValueError, match=r"y has \d+ value\(s\) outside the target range \[0, 1\].*widen target_range"):
        OrdinalDistributionRegressor(n_bins=8, target_range=(0, 1), max_epochs=1).fit(X, Y)


def test_odr_partial_fit_outside_learned_range_warns():
    est = OrdinalDistributionRegressor(n_bins=8, max_epochs=1, random_state=0).fit(X, Y)
    with pytest.warns(UserWarning, match="outside the target range"):
        est.partial_fit(X, Y * 100)


@pytest.mark.parametrize("params, match", [
    ({"n_bins": 1}, "n_bins"), ({"n_bins": 0}, "n_bins"), ({"lr": -1.0}, "lr"), ({"lr": float("nan")}, "lr"),
    ({"batch_size": 0}, "batch_size"), ({"target_range": (1, 0)}, "target_range"),
    ({"target_range": (0, np.inf)}, "target_range"), ({"spacing": "cubic"}, "spacing"),
])
def test_odr_bad_parameters(params, match):
    with pytest.raises((ValueError, TypeError), match=match):
        OrdinalDistributionRegressor(max_epochs=1, **params).fit(X, Y)


@pytest.mark.parametrize("params, match", [
    ({"bandwidth": -1.0}, "bandwidth"), ({"bandwidth": 0.0}, "bandwidth"), ({"bandwidth": np.nan}, "bandwidth"),
    ({"n_neighbors": 0}, "n_neighbors"), ({"kernel": "cosine"}, "kernel"), ({"prior_count": -1}, "prior_count"),
])
def test_nuq_bad_parameters(params, match):
    with pytest.raises((ValueError, TypeError), match=match):
        NUQKernelRegressor(**params).fit(X, Y)
