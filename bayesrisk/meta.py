"""BayesRiskRegressor: any scikit-learn regressor plus NUQ model uncertainty.

The wrapped regressor gives the prediction (and, when it can, the data
uncertainty); a :class:`~bayesrisk.nuq.NUQKernelRegressor` fitted on the
regressor's embedding (``transform``) or on the input features gives the model
uncertainty ``tau^2`` (ALGORITHMS.md section 3, the paper's OR + KR recipe for
any regressor).
"""
from __future__ import annotations

import inspect

import numpy as np
from scipy.stats import norm
from sklearn.base import BaseEstimator, MetaEstimatorMixin, RegressorMixin, clone
from sklearn.linear_model import LinearRegression
from sklearn.utils.validation import check_is_fitted, validate_data

from .decomposition import UncertaintyDecomposition
from .nuq import NUQKernelRegressor

__all__ = ["BayesRiskRegressor"]

_EMBEDDINGS = ("auto", "transform", "input")
_DATA_SOURCES = ("auto", "regressor", "nuq")


def _accepts_return_std(estimator):
    try:
        return "return_std" in inspect.signature(estimator.predict).parameters
    except (TypeError, ValueError):
        return False


class BayesRiskRegressor(MetaEstimatorMixin, RegressorMixin, BaseEstimator):
    """Wrap a regressor to split its predictive uncertainty into data and model parts.

    Parameters
    ----------
    regressor : estimator, default=None
        Any scikit-learn regressor, fitted (with ``prefit=True``) or not. ``None``
        means ``LinearRegression()``.
    nuq : NUQKernelRegressor or None, default=None
        The kernel regressor for the model uncertainty (cloned at fit). ``None``
        means ``NUQKernelRegressor()``. Its bandwidth is in embedding units, so
        tune it (``GridSearchCV`` with ``nuq__bandwidth``) or use "scott".
    embedding : {"auto", "transform", "input"}, default="auto"
        Features NUQ is fitted on: ``regressor.transform(X)`` ("transform"; "auto"
        when the fitted regressor has ``transform``, e.g.
        ``OrdinalDistributionRegressor``) or ``X`` itself ("input").
    data_uncertainty : {"auto", "regressor", "nuq"}, default="auto"
        Source of the data variance. "regressor": ``regressor.predict_uncertainty(X).data``
        if available, else ``regressor.predict(X, return_std=True)[1] ** 2`` (e.g.
        ``GaussianProcessRegressor``; note that its std is the noise std only when its
        kernel has a ``WhiteKernel``, and otherwise the posterior std of the latent
        function). "nuq": NUQ's local kernel variance. "auto": "regressor" when one
        of those methods exists, else "nuq".
    prefit : bool, default=False
        If True, ``regressor`` is already fitted and used as is (not cloned); only
        NUQ is fitted. ``clone`` keeps the fitted regressor object, so do not refit
        a prefit wrapper on other data expecting the regressor to follow.

    Attributes
    ----------
    regressor_ : estimator
        The fitted regressor.
    nuq_ : NUQKernelRegressor
        The fitted kernel regressor (on the embedding).
    embedding_ : {"transform", "input"}
    data_uncertainty_ : {"predict_uncertainty", "return_std", "nuq"}
        How the data variance is obtained.
    n_features_in_ : int

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.linear_model import Ridge
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(300, 2)); y = X @ [1.0, -2.0] + 0.1 * rng.normal(size=300)
    >>> est = BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor(bandwidth=0.3)).fit(X, y)
    >>> res = est.predict_uncertainty(X[:3])
    >>> res.mean.shape, res.data.shape, res.model.shape
    ((3,), (3,), (3,))
    >>> lo, hi = est.predict_interval(X[:3])
    >>> bool(np.all(lo < hi))
    True
    """

    def __init__(self, regressor=None, nuq=None, embedding="auto", data_uncertainty="auto",
                 prefit=False):
        self.regressor = regressor
        self.nuq = nuq
        self.embedding = embedding
        self.data_uncertainty = data_uncertainty
        self.prefit = prefit

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.input_tags.sparse = False
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        return tags

    def fit(self, X, y, **fit_params):
        """Fit the regressor (unless ``prefit``) and NUQ on ``(embedding(X), y)``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        y : array-like of shape (n_samples,)
        **fit_params : dict
            Passed to ``regressor.fit``.

        Returns
        -------
        self : BayesRiskRegressor
        """
        if self.embedding not in _EMBEDDINGS:
            raise ValueError(f"embedding={self.embedding!r}; expected one of {_EMBEDDINGS}")
        if self.data_uncertainty not in _DATA_SOURCES:
            raise ValueError(
                f"data_uncertainty={self.data_uncertainty!r}; expected one of {_DATA_SOURCES}"
            )
        if self.nuq is not None and not isinstance(self.nuq, NUQKernelRegressor):
            raise TypeError(
                f"nuq must be a NUQKernelRegressor or None, got {type(self.nuq).__name__}"
            )
        X, y = validate_data(self, X, y, y_numeric=True, reset=True)
        regressor = LinearRegression() if self.regressor is None else self.regressor
        if self.prefit:
            check_is_fitted(regressor)
            self.regressor_ = regressor
        else:
            self.regressor_ = clone(regressor).fit(X, y, **fit_params)

        has_transform = hasattr(self.regressor_, "transform")
        if self.embedding == "transform" and not has_transform:
            raise ValueError(
                f"embedding='transform' but {type(self.regressor_).__name__} has no transform "
                "method; use embedding='input'"
            )
        self.embedding_ = (
            "transform" if self.embedding == "transform"
            or (self.embedding == "auto" and has_transform) else "input"
        )
        if hasattr(self.regressor_, "predict_uncertainty"):
            source = "predict_uncertainty"
        elif _accepts_return_std(self.regressor_):
            source = "return_std"
        else:
            source = None
        if self.data_uncertainty == "regressor" and source is None:
            raise ValueError(
                f"data_uncertainty='regressor' but {type(self.regressor_).__name__} has neither "
                "predict_uncertainty nor predict(X, return_std=True); use 'nuq' or 'auto'"
            )
        self.data_uncertainty_ = (
            "nuq" if self.data_uncertainty == "nuq" or source is None else source
        )
        nuq = NUQKernelRegressor() if self.nuq is None else clone(self.nuq)
        self.nuq_ = nuq.fit(self._embed(X), y)
        return self

    def _embed(self, X):
        if self.embedding_ == "transform":
            Z = self.regressor_.transform(X)
            return np.asarray(Z, dtype=np.float64).reshape(len(X), -1)
        return X

    def predict(self, X):
        """Prediction of the wrapped regressor.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        y_pred : ndarray of shape (n_samples,)
        """
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        return np.asarray(self.regressor_.predict(X)).reshape(len(X))

    def predict_uncertainty(self, X):
        """Prediction with data and model variances.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        UncertaintyDecomposition
            ``mean`` from the regressor; ``data`` per ``data_uncertainty_``; ``model``
            NUQ's ``tau^2`` on the embedding. ``data`` and ``model`` are variances
            (target units squared).
        """
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        nuq_res = self.nuq_.predict_uncertainty(self._embed(X))
        if self.data_uncertainty_ == "predict_uncertainty":
            res = self.regressor_.predict_uncertainty(X)
            mean, data = res.mean, res.data
            if data is None:
                data = nuq_res.data
        elif self.data_uncertainty_ == "return_std":
            mean, std = self.regressor_.predict(X, return_std=True)
            data = np.asarray(std, dtype=np.float64) ** 2
        else:
            mean, data = self.regressor_.predict(X), nuq_res.data
        n = len(X)
        return UncertaintyDecomposition(
            mean=np.asarray(mean, dtype=np.float64).reshape(n),
            data=np.asarray(data, dtype=np.float64).reshape(n),
            model=nuq_res.model,
        )

    def predict_interval(self, X, confidence_level=0.95):
        """Central prediction interval.

        The regressor's own ``predict_interval`` when it has one; otherwise the
        Gaussian interval ``mean -+ z sqrt(data + model)``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        confidence_level : float in (0, 1), default=0.95

        Returns
        -------
        lo, hi : ndarrays of shape (n_samples,), target units
        """
        if not (isinstance(confidence_level, (float, int)) and 0 < confidence_level < 1):
            raise ValueError(f"confidence_level must be in (0, 1), got {confidence_level!r}")
        check_is_fitted(self)
        if hasattr(self.regressor_, "predict_interval"):
            X = validate_data(self, X, reset=False)
            lo, hi = self.regressor_.predict_interval(X, confidence_level=confidence_level)
            return np.asarray(lo), np.asarray(hi)
        res = self.predict_uncertainty(X)
        z = norm.ppf(0.5 + confidence_level / 2.0)
        half = z * np.sqrt(res.total)
        return res.mean - half, res.mean + half
