"""The uncertainty-from-any-estimator protocol, in one private home.

Estimators of the library answer ``predict_uncertainty(X) -> UncertaintyDecomposition`` and,
optionally, ``predict_interval(X, confidence_level=...)``; scikit-learn regressors such as
``GaussianProcessRegressor`` answer ``predict(X, return_std=True)``. The functions here read
whichever an estimator (or a fitted ``Pipeline``'s final step) offers; the scorers, calibration,
selection, curation and acquisition all go through them.
"""
from __future__ import annotations

import inspect

import numpy as np
from sklearn.pipeline import Pipeline

from ._validation import check_confidence_level
from .decomposition import gaussian_interval


#: uncertainty components accepted by ``UncertaintyDecomposition.get``
KINDS = ("total", "data", "model", "model_bound", "total_paper", "std")


def unwrap_pipeline(estimator, X):
    """For a fitted sklearn Pipeline: its final step and X transformed by the steps before it
    (a ``sklearn.frozen.FrozenEstimator`` is unwrapped too).

    Lets the scorers reach ``predict_uncertainty``/``predict_interval`` of e.g.
    ``make_pipeline(StandardScaler(), BayesRiskRegressor(...))``; any other estimator is
    returned with X unchanged.

    Parameters
    ----------
    estimator : fitted estimator or Pipeline
    X : array-like of shape (n_samples, n_features)

    Returns
    -------
    final : the estimator (the Pipeline's last step, recursively)
    X : X as that estimator receives it
    """
    from sklearn.frozen import FrozenEstimator
    from sklearn.pipeline import Pipeline

    while isinstance(estimator, (Pipeline, FrozenEstimator)):
        if isinstance(estimator, FrozenEstimator):
            estimator = estimator.estimator
            continue
        if len(estimator) > 1:
            X = estimator[:-1].transform(X)
        estimator = estimator[-1]
    return estimator, X


def predict_uncertainty(estimator, X):
    """``predict_uncertainty(X)`` of any estimator with one, a fitted ``Pipeline`` unwrapped.

    Parameters
    ----------
    estimator : fitted estimator (or Pipeline whose last step has ``predict_uncertainty``)
    X : array-like of shape (n_samples, n_features)

    Returns
    -------
    UncertaintyDecomposition

    Raises
    ------
    TypeError
        When the (final) estimator has no ``predict_uncertainty``.
    """
    estimator, X = unwrap_pipeline(estimator, X)
    check_has_uncertainty(estimator)
    return estimator.predict_uncertainty(X)


def check_has_uncertainty(estimator):
    """Refuse an estimator (a Pipeline: its final step) without ``predict_uncertainty``,
    naming it and the wrapper that adds one. Returns the final step."""
    from sklearn.pipeline import Pipeline

    final = estimator
    while isinstance(final, Pipeline):
        final = final[-1]
    if not hasattr(final, "predict_uncertainty"):
        name = type(final).__name__
        raise TypeError(
            f"{name} has no predict_uncertainty(X): this needs an estimator returning a bayesrisk "
            f"UncertaintyDecomposition; wrap it, e.g. BayesRiskRegressor({name}(...)) or "
            f"CalibratedUncertaintyRegressor({name}(...))"
        )
    return final


def predict_interval(estimator, X, confidence_level=0.95):
    """Prediction interval of any estimator, by the first method it supports.

    A fitted ``Pipeline`` is unwrapped: X goes through its transformers, the methods below
    are those of its final step.

    1. ``estimator.predict_interval(X, confidence_level=...)``;
    2. a Gaussian interval ``mean -+ z * sqrt(total)`` from ``predict_uncertainty``;
    3. a Gaussian interval from ``predict(X, return_std=True)`` (GaussianProcessRegressor,
       BayesianRidge, ...).

    Parameters
    ----------
    estimator : fitted estimator
    X : array-like of shape (n_samples, n_features)
    confidence_level : float in (0, 1), default 0.95
        Nominal probability of the central interval.

    Returns
    -------
    lower, upper : ndarray of shape (n_samples,)
        Interval bounds in target units.
    """
    level = check_confidence_level(confidence_level, scalar=True)
    final, Xf = unwrap_pipeline(estimator, X)
    if hasattr(final, "predict_interval"):
        lo, hi = final.predict_interval(Xf, confidence_level=level)
        return np.asarray(lo), np.asarray(hi)
    mean, std = predict_mean_std(estimator, X)
    return gaussian_interval(mean, std, level)


def predict_mean_std(estimator, X):
    """Predictive mean and standard deviation ``sqrt(total)`` of any estimator.

    A fitted ``Pipeline`` is unwrapped as in :func:`predict_interval`. The std is
    ``sqrt(predict_uncertainty(X).total)`` when the estimator has ``predict_uncertainty``,
    else the ``std`` of ``predict(X, return_std=True)``.

    Parameters
    ----------
    estimator : fitted estimator
    X : array-like of shape (n_samples, n_features)

    Returns
    -------
    mean, std : ndarray of shape (n_samples,)
        Target units.
    """
    estimator, X = unwrap_pipeline(estimator, X)
    if hasattr(estimator, "predict_uncertainty"):
        res = estimator.predict_uncertainty(X)
        total = np.asarray(res.get("total"), dtype=np.float64)
        if np.any(total < 0) or np.any(np.isnan(total)):
            raise ValueError(
                f"{type(estimator).__name__}.predict_uncertainty returned a total variance "
                f"with {int(np.sum(~(total >= 0)))} negative or NaN values; it must be >= 0"
            )
        return np.asarray(res.mean), np.sqrt(total)
    try:
        mean, std = estimator.predict(X, return_std=True)
    except TypeError as exc:
        raise TypeError(
            f"{type(estimator).__name__} offers no interval or predictive distribution: it has neither "
            "predict_interval, predict_uncertainty nor predict(X, return_std=True)"
        ) from exc
    return np.asarray(mean), np.asarray(std)


def _accepts_return_std(estimator):
    """Whether ``estimator.predict(X, return_std=True)`` works; a Pipeline forwards
    predict parameters to its last step, so the last step decides."""
    if isinstance(estimator, Pipeline):
        return _accepts_return_std(estimator.steps[-1][1])
    try:
        return "return_std" in inspect.signature(estimator.predict).parameters
    except (TypeError, ValueError):
        return False
