"""Shared machinery of the ensemble-type baselines: members -> Bayes-risk decomposition.

Every baseline here produces ``M`` predictive members (refitted models, or stochastic
forward passes). With member means ``mu_m(x)`` and member data variances ``v_m(x)``:

- mean  = (1/M) sum_m mu_m                     (target units)
- data  = (1/M) sum_m v_m                      (target units squared)
- model = (1/M) sum_m (mu_m - mean)**2         (population variance, units squared)

so that ``data + model`` is the variance of the equally weighted mixture of the members
(law of total variance), i.e. ``UncertaintyDecomposition.total`` (docs/algorithms.md section 5).
"""
from __future__ import annotations

import inspect

import numpy as np
from sklearn.utils.validation import check_is_fitted

from .._validation import check_confidence_level
from ..decomposition import UncertaintyDecomposition

__all__ = ["member_seeds", "member_moments", "combine_members", "EnsembleUncertaintyMixin"]


def member_seeds(random_state, n):
    """``n`` independent int seeds derived from ``random_state`` (int, None or RandomState)."""
    if isinstance(random_state, np.random.RandomState):
        entropy = int(random_state.randint(0, 2**31 - 1))
    elif random_state is None:
        entropy = None
    else:
        entropy = int(random_state)
    seq = np.random.SeedSequence(entropy)
    return [int(s.generate_state(1)[0] % (2**31 - 1)) for s in seq.spawn(int(n))]


def _accepts(fn, name):
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind == p.VAR_KEYWORD for p in params.values())


def member_moments(estimator, X):
    """Mean and data variance of one fitted member.

    Returns
    -------
    mean : ndarray (n,)
    data : ndarray (n,) or None
        ``predict_uncertainty(X).data`` when available, else ``predict(X, return_std=True)``
        squared when supported, else None.
    """
    if hasattr(estimator, "predict_uncertainty"):
        res = estimator.predict_uncertainty(X)
        data = None if res.data is None else np.asarray(res.data, dtype=np.float64).ravel()
        return np.asarray(res.mean, dtype=np.float64).ravel(), data
    if _accepts(estimator.predict, "return_std"):
        mean, std = estimator.predict(X, return_std=True)
        return np.asarray(mean, dtype=np.float64).ravel(), np.asarray(std, dtype=np.float64).ravel() ** 2
    return np.asarray(estimator.predict(X), dtype=np.float64).ravel(), None


def combine_members(means, datas=None):
    """Decomposition of ``M`` members.

    Parameters
    ----------
    means : array-like of shape (M, ...)
        Member means, target units.
    datas : array-like of shape (M, ...) or None
        Member data variances, units squared.

    Returns
    -------
    UncertaintyDecomposition
        mean = mean of means; data = mean of data variances (None if ``datas`` is None);
        model = population variance of the means.
    """
    means = np.asarray(means, dtype=np.float64)
    mean = means.mean(axis=0)
    model = np.mean((means - mean) ** 2, axis=0)
    data = None if datas is None else np.asarray(datas, dtype=np.float64).mean(axis=0)
    return UncertaintyDecomposition(mean=mean, data=data, model=model)


class EnsembleUncertaintyMixin:
    """``predict``, ``predict_uncertainty`` and a Gaussian ``predict_interval`` from
    ``self._member_outputs(X) -> (means (M, n), datas (M, n) or None)``.

    Subclasses may set ``self.residual_variance_`` (float, units squared) as the data
    variance used when the members give none.
    """

    def _member_outputs(self, X):  # pragma: no cover - abstract
        raise NotImplementedError

    def predict_uncertainty(self, X):
        """Prediction with data and model variances (see the module docstring).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        UncertaintyDecomposition
            ``mean`` (n_samples,), ``data`` and ``model`` variances (target units squared).
            ``data`` falls back to the constant ``residual_variance_`` when the members give
            no data variance, and is None when ``data_uncertainty=None``.
        """
        check_is_fitted(self)
        means, datas = self._member_outputs(X)
        mode = getattr(self, "data_uncertainty", "auto")
        if mode is None:
            datas = None
        elif datas is None or mode == "residual":
            if mode == "members":
                raise ValueError("data_uncertainty='members' but the members give no data variance")
            datas = np.full_like(np.asarray(means, dtype=np.float64), float(self.residual_variance_))
        return combine_members(means, datas)

    def predict(self, X, return_std=False):
        """Mean of the members' means (and the total std ``sqrt(data + model)``).

        Returns
        -------
        mean : ndarray (n_samples,); std : ndarray (n_samples,) if ``return_std``.
        """
        res = self.predict_uncertainty(X)
        if return_std:
            return res.mean, res.std
        return res.mean

    def predict_interval(self, X, confidence_level=0.95):
        """Gaussian interval ``mean -+ z sqrt(data + model)``, target units.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        confidence_level : float or array-like of floats in (0, 1), default=0.95
            One level, or several (MAPIE-style).

        Returns
        -------
        lo, hi : ndarrays of shape (n_samples,) for one level, (n_samples, n_levels) for a
            list of levels
        """
        levels = check_confidence_level(confidence_level)
        return self.predict_uncertainty(X).interval(levels)


def set_seed(estimator, seed):
    """Set ``random_state`` on ``estimator`` if it has that parameter; returns it."""
    if "random_state" in estimator.get_params(deep=False):
        estimator.set_params(random_state=int(seed))
    return estimator
