"""BayesRiskRegressor: any scikit-learn regressor plus NUQ model uncertainty.

The wrapped regressor gives the prediction (and, when it can, the data
uncertainty); a :class:`~bayesrisk.nuq.NUQKernelRegressor` fitted on the
regressor's embedding (``transform``) or on the input features gives the model
uncertainty: ``tau^2`` of a kernel regression of the targets (docs/algorithms.md
section 3, the paper's OR + KR recipe for any regressor), or, with
``nuq_target="residual"``, the excess risk ``b^2 + tau^2`` of a kernel regression of the
regressor's out-of-fold residuals (section 3, "The excess-risk model part").
"""
from __future__ import annotations

import warnings

import numpy as np
from sklearn.base import BaseEstimator, MetaEstimatorMixin, RegressorMixin, clone
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.frozen import FrozenEstimator
from sklearn.utils.validation import (
    _check_sample_weight,
    check_is_fitted,
    has_fit_parameter,
)

from ._crossfit import N_JOBS, check_cv_splits, fit_out_of_fold
from ._validation import (
    RANDOM_STATE,
    Constraint,
    Interval,
    StrOptions,
    check_confidence_level,
    check_meta_input,
    validate_params,
)
from .decomposition import UncertaintyDecomposition
from ._protocol import _accepts_return_std
from .distribution import BinnedDistribution
from .nuq import NUQKernelRegressor

__all__ = ["BayesRiskRegressor", "default_regressor"]


def is_frozen(estimator) -> bool:
    """Whether ``estimator`` is a ``sklearn.frozen.FrozenEstimator`` (already fitted, used as is)."""
    return isinstance(estimator, FrozenEstimator)


#: a wrapped regressor: anything with ``fit`` and ``predict`` (a ``FrozenEstimator`` too)
_REGRESSORS = Constraint(lambda v: hasattr(v, "fit") and hasattr(v, "predict"),
                         "an estimator with fit and predict")

_EMBEDDINGS = ("auto", "transform", "input")
_DATA_SOURCES = ("auto", "estimator", "nuq")
_NUQ_TARGETS = ("target", "residual")
#: candidate ``n_neighbors`` of NUQ on the residuals (``residual_neighbors``' default)
RESIDUAL_NEIGHBORS = (20, 50, 100, 200)
_NEIGHBOR_LISTS = Constraint(
    lambda v: (not isinstance(v, (str, bytes)) and hasattr(v, "__len__") and len(v) > 0
               and all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 1 for k in v)),
    "a non-empty list of positive integers")


def default_regressor():
    """The regressor of ``BayesRiskRegressor()``: ``HistGradientBoostingRegressor`` with
    ``min_samples_leaf=5`` (scikit-learn's 20 cannot isolate the few extreme targets of a
    data set of a few hundred samples once a part of it calibrates: yacht) and
    ``random_state=0`` (its early stopping, on above 10 000 samples, then splits
    reproducibly). Chosen on the UCI benchmark, docs/uci_benchmark.md."""
    return HistGradientBoostingRegressor(min_samples_leaf=5, random_state=0)


class DefaultEstimatorParamsMixin:
    """``name__param`` parameters of sub-estimators whose ``None`` default stands for an
    estimator (``_default_estimators = {name: factory}``): listed by ``get_params(deep=True)``
    and settable (``set_params``, ``GridSearchCV``) as if the default had been given."""

    _default_estimators: dict = {}

    def get_params(self, deep=True):
        """Parameters; with ``deep=True`` also ``<name>__*`` of the default estimators of the
        sub-estimator parameters left at ``None``."""
        params = super().get_params(deep=deep)
        if deep:
            for name, factory in self._default_estimators.items():
                if getattr(self, name) is None:
                    for key, value in factory().get_params(deep=True).items():
                        params[f"{name}__{key}"] = value
        return params

    def set_params(self, **params):
        """Set parameters; ``<name>__x`` with ``<name>=None`` first sets ``<name>`` to its
        default estimator. Returns self."""
        for name, factory in self._default_estimators.items():
            nested = any(key.startswith(name + "__") for key in params)
            if nested and params.get(name, getattr(self, name)) is None:
                params = {**params, name: factory()}
        return super().set_params(**params)


class BayesRiskRegressor(DefaultEstimatorParamsMixin, MetaEstimatorMixin, RegressorMixin, BaseEstimator):
    """Wrap a regressor to split its predictive uncertainty into data and model parts.

    Parameters
    ----------
    estimator : estimator, default=None
        Any scikit-learn regressor, cloned and fitted by ``fit``. An already fitted one is
        passed as ``sklearn.frozen.FrozenEstimator(fitted)`` (scikit-learn's way to say
        "already fitted", used by every estimator of the library): it is used as is and only
        NUQ is fitted (``clone`` keeps the frozen object, so a refit on other data does not
        refit it). ``None`` means :func:`default_regressor`, ``HistGradientBoostingRegressor(min_samples_leaf=5,
        random_state=0)`` (the best of the recipes measured on the UCI benchmark,
        docs/uci_benchmark.md); pass ``LinearRegression()`` for a linear model.
    nuq : NUQKernelRegressor or None, default=None
        The kernel regressor for the model uncertainty (cloned at fit). ``None``
        means ``NUQKernelRegressor()``, whose default bandwidth rule ("knn") adapts
        to the embedding. ``nuq__<param>`` (and ``estimator__<param>``) parameters
        work with the ``None`` defaults too, e.g.
        ``GridSearchCV(BayesRiskRegressor(ODR), {"nuq__bandwidth": [...]})``: setting
        one replaces ``None`` by the default estimator with that parameter set.
    embedding : {"auto", "transform", "input"}, default="auto"
        Features NUQ is fitted on: ``estimator.transform(X)`` ("transform"; "auto"
        when the fitted estimator has ``transform``, e.g.
        ``OrdinalDistributionRegressor``) or ``X`` itself ("input").
    data_uncertainty : {"auto", "estimator", "nuq"}, default="auto"
        Source of the data variance. "estimator": ``estimator.predict_uncertainty(X).data``
        if available, else ``estimator.predict(X, return_std=True)[1] ** 2`` (e.g.
        ``GaussianProcessRegressor``; note that its std is the noise std only when its
        kernel has a ``WhiteKernel``, and otherwise the posterior std of the latent
        function). "nuq": NUQ's local kernel variance. "auto": "estimator" when one
        of those methods exists, else "nuq".
    nuq_target : {"target", "residual"}, default="target"
        What NUQ regresses on the embedding, and so what the model part is
        (docs/algorithms.md section 3):

        - "target": the targets ``y``; the model part is NUQ's ``tau^2 = sigma^2 / (S + p_N)``,
          the variance of the kernel mean of ``y``.
        - "residual": the regressor's out-of-fold residuals ``r = g_hat(x) - y``
          (``residual_cv`` folds; with a ``FrozenEstimator`` its own residuals on the
          data passed to ``fit``, which it must not have been fitted on). NUQ's kernel mean
          ``b(x)`` estimates the regressor's local bias ``E[r | x] = g_hat(x) - g*(x)``, and the
          model part is the posterior expected squared bias ``b^2 + tau_r^2`` (target units
          squared), ``tau_r^2`` NUQ's variance of ``b``: an estimate of the excess risk
          ``E[(g_hat - g*)^2]``, large where nearby training points were wrong in the same
          direction and, through ``tau_r^2``, far from the data. The "nuq" data part is then
          NUQ's local variance of the residuals around ``b`` (the noise left once the bias is
          removed). Costs ``residual_cv`` extra fits of the regressor.
    residual_cv : int >= 2, default=5
        Folds (shuffled ``KFold``, seeded by ``random_state``) of the out-of-fold residuals
        of ``nuq_target="residual"`` (not with a ``FrozenEstimator``) and of the choice of
        ``residual_neighbors``; unused with "target".
    residual_neighbors : list of int >= 1 or None, default=(20, 50, 100, 200)
        ``nuq_target="residual"``: candidate ``n_neighbors`` of NUQ on the residuals (with
        the "knn" bandwidth rule they set the bandwidth too). The candidate whose kernel
        mean ``b`` predicts held-out residuals best (mean squared error over the
        ``residual_cv`` folds of the training data) is used: the best estimate of the local
        bias. Residuals are noisier than targets (noise plus the fold models' variance around
        a bias that is often small), so they usually need a wider average than the 20
        neighbours of NUQ's default. ``None``: the ``nuq``'s own ``n_neighbors``. Unused with
        "target".
    n_jobs : int or None, default=None
        ``nuq_target="residual"``: the ``residual_cv`` fold models (and NUQ's fits of the
        ``residual_neighbors`` choice) fitted in parallel (joblib, threads preferred;
        ``joblib.parallel_config`` chooses another backend); unused with "target". NUQ's own
        search threads are its ``n_jobs``. Results do not depend on it.
    random_state : int, RandomState instance or None, default=None
        Seeds the folds of ``residual_cv``; unused otherwise.

    Attributes
    ----------
    estimator_ : estimator
        The fitted regressor (the ``FrozenEstimator`` itself when one was passed).
    nuq_ : NUQKernelRegressor
        The fitted kernel regressor (on the embedding).
    embedding_ : {"transform", "input"}
    data_uncertainty_ : {"predict_uncertainty", "return_std", "nuq"}
        How the data variance is obtained.
    residuals_ : ndarray of shape (n_samples,) or None
        ``nuq_target="residual"``: the residuals ``g_hat(x_i) - y_i`` NUQ was fitted on
        (out-of-fold; target units); ``None`` otherwise.
    residual_scores_ : dict or None
        ``nuq_target="residual"`` with ``residual_neighbors``: ``{n_neighbors: held-out mean
        squared error of b}`` (target units squared); ``nuq_.n_neighbors`` is the minimiser.
    n_features_in_ : int

    Notes
    -----
    ``predict(X, return_std=True)`` returns ``sqrt(total) = sqrt(data + model)``, the
    meaning ``return_std`` has on every estimator of the library.

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.linear_model import Ridge
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(300, 2)); y = X @ [1.0, -2.0] + 0.1 * rng.normal(size=300)
    >>> est = BayesRiskRegressor(Ridge()).fit(X, y)
    >>> res = est.predict_uncertainty(X[:3])
    >>> res.mean.shape, res.data.shape, res.model.shape
    ((3,), (3,), (3,))
    >>> lo, hi = est.predict_interval(X[:3])
    >>> bool(np.all(lo < hi))
    True
    """

    def __init__(self, estimator=None, *, nuq=None, embedding="auto", data_uncertainty="auto",
                 nuq_target="target", residual_cv=5,
                 residual_neighbors=RESIDUAL_NEIGHBORS, n_jobs=None, random_state=None):
        self.estimator = estimator
        self.nuq = nuq
        self.embedding = embedding
        self.data_uncertainty = data_uncertainty
        self.nuq_target = nuq_target
        self.residual_cv = residual_cv
        self.residual_neighbors = residual_neighbors
        self.n_jobs = n_jobs
        self.random_state = random_state

    _param_constraints = {
        "estimator": [None, _REGRESSORS],
        "embedding": [StrOptions(_EMBEDDINGS)],
        "data_uncertainty": [StrOptions(_DATA_SOURCES)],
        "nuq": [None, NUQKernelRegressor],
        "nuq_target": [StrOptions(_NUQ_TARGETS)],
        "residual_cv": [Interval("int", 2, None)],
        "residual_neighbors": [None, _NEIGHBOR_LISTS],
        "n_jobs": N_JOBS,
        "random_state": RANDOM_STATE,
    }
    #: the estimators that ``estimator=None`` and ``nuq=None`` stand for
    _default_estimators = {"estimator": default_regressor, "nuq": NUQKernelRegressor}

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.input_tags.sparse = False
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        tags.non_deterministic = (self.nuq_target == "residual" and not is_frozen(self.estimator)
                                  and self.random_state is None)
        return tags

    def fit(self, X, y, sample_weight=None, **fit_params):
        """Fit the estimator (unless a ``FrozenEstimator``) and NUQ on ``(embedding(X), y)``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features) or DataFrame
            A DataFrame reaches the regressor untouched (columns by name); NUQ's
            ``embedding="input"`` needs numeric columns.
        y : array-like of shape (n_samples,)
        sample_weight : array-like of shape (n_samples,) or None, default=None
            Passed to ``regressor.fit`` when it accepts ``sample_weight`` (a
            ``UserWarning`` says so when it does not; not with a ``FrozenEstimator``) and always
            to ``NUQKernelRegressor.fit`` (weighted kernel sums). With
            ``nuq_target="residual"`` also to the fold models (their rows' weights) and to
            the held-out error that chooses ``residual_neighbors`` (weighted mean).
        **fit_params : dict
            Passed to ``regressor.fit`` (and to the fold models of ``nuq_target="residual"``,
            per-sample arrays subset to the fold's rows).

        Returns
        -------
        self : BayesRiskRegressor
        """
        validate_params(self)
        X, y = check_meta_input(self, X, y, reset=True)
        if sample_weight is not None:
            sample_weight = _check_sample_weight(sample_weight, X, dtype=np.float64,
                                                 ensure_non_negative=True)
        regressor = default_regressor() if self.estimator is None else self.estimator
        if is_frozen(regressor):
            check_is_fitted(regressor)
            self.estimator_ = regressor
        else:
            fit_params = self._with_sample_weight(regressor, fit_params, sample_weight)
            self.estimator_ = clone(regressor).fit(X, y, **fit_params)

        has_transform = hasattr(self.estimator_, "transform")
        if self.embedding == "transform" and not has_transform:
            raise ValueError(
                f"embedding='transform' but {type(self.estimator_).__name__} has no transform "
                "method; use embedding='input'"
            )
        self.embedding_ = (
            "transform" if self.embedding == "transform"
            or (self.embedding == "auto" and has_transform) else "input"
        )
        if hasattr(self.estimator_, "predict_uncertainty"):
            source = "predict_uncertainty"
        elif _accepts_return_std(self.estimator_):
            source = "return_std"
        else:
            source = None
        if self.data_uncertainty == "estimator" and source is None:
            raise ValueError(
                f"data_uncertainty='estimator' but {type(self.estimator_).__name__} has neither "
                "predict_uncertainty nor predict(X, return_std=True); use 'nuq' or 'auto'"
            )
        self.data_uncertainty_ = (
            "nuq" if self.data_uncertainty == "nuq" or source is None else source
        )
        nuq = NUQKernelRegressor() if self.nuq is None else clone(self.nuq)
        Z = self._embed(X)
        self.residual_scores_ = None
        if self.nuq_target == "residual":
            self.residuals_ = target = self._residuals(regressor, X, y, fit_params)
            if self.residual_neighbors is not None:
                nuq = self._choose_neighbors(nuq, Z, target, sample_weight)
        else:
            self.residuals_ = None
            target = y
        self.nuq_ = nuq.fit(Z, target, sample_weight=sample_weight)
        return self

    def _folds(self, n):
        if n < self.residual_cv:
            raise ValueError(f"nuq_target='residual' with residual_cv={self.residual_cv} folds needs at "
                             f"least {self.residual_cv} samples, got n_samples={n}")
        return check_cv_splits(self.residual_cv, np.zeros((n, 1)), random_state=self.random_state)

    def _choose_neighbors(self, nuq, Z, r, sample_weight):
        """``nuq`` with the ``residual_neighbors`` candidate of least held-out squared error of
        its kernel mean on the residuals ``r`` (``residual_scores_``); candidates above the
        smallest fold's size are clipped to it."""
        folds = self._folds(len(r))
        top = min(len(train) for train, _ in folds)
        weights = np.ones(len(r)) if sample_weight is None else sample_weight
        fit_params = None if sample_weight is None else {"sample_weight": sample_weight}
        scores = {}
        for k in sorted({min(int(k), top) for k in self.residual_neighbors}):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the final fit warns, once
                _, preds = fit_out_of_fold(clone(nuq).set_params(n_neighbors=k), Z, r, folds,
                                           fit_params=fit_params, n_jobs=self.n_jobs)
            err = sum(float(np.sum(weights[test] * (r[test] - pred) ** 2)) for (_, test), pred in zip(folds, preds))
            scores[k] = err / float(np.sum(weights))
        self.residual_scores_ = scores
        return clone(nuq).set_params(n_neighbors=min(scores, key=scores.get))

    @staticmethod
    def _with_sample_weight(regressor, fit_params, sample_weight):
        """``fit_params`` with ``sample_weight`` added when the regressor takes it (a
        ``UserWarning`` when it does not: the weights then reach NUQ only)."""
        if sample_weight is None:
            return fit_params
        if has_fit_parameter(regressor, "sample_weight"):
            return {**fit_params, "sample_weight": sample_weight}
        warnings.warn(
            f"{type(regressor).__name__}.fit does not accept sample_weight: the "
            "weights reach only NUQ (the model uncertainty), not the regressor",
            UserWarning,
            stacklevel=3,
        )
        return fit_params

    def _residuals(self, regressor, X, y, fit_params):
        """Residuals ``g_hat(x_i) - y_i`` (n,) by models not fitted on sample ``i``: out of
        fold over ``residual_cv`` shuffled folds (the per-sample ``fit_params``, with
        ``sample_weight`` if the regressor takes it, subset per fold), or a frozen
        regressor's own."""
        n = len(y)
        if is_frozen(self.estimator_):
            return np.asarray(self.estimator_.predict(X), dtype=np.float64).reshape(n) - y
        folds = self._folds(n)
        _, preds = fit_out_of_fold(regressor, X, y, folds, fit_params=fit_params, n_jobs=self.n_jobs)
        pred = np.empty(n)
        for (_, test), p in zip(folds, preds):
            pred[test] = np.asarray(p, dtype=np.float64).reshape(len(test))
        return pred - y

    def _embed(self, X):
        if self.embedding_ == "transform":
            Z = self.estimator_.transform(X)
            return np.asarray(Z, dtype=np.float64).reshape(len(X), -1)
        if not isinstance(X, np.ndarray):  # a DataFrame, passed untouched to the regressor
            try:
                return np.asarray(X, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(
                    "embedding='input' fits NUQ on X itself, but X has non-numeric columns; put the "
                    "preprocessing in front of the wrapper instead, make_pipeline(ColumnTransformer(...), "
                    "BayesRiskRegressor(estimator)), or use a regressor with transform") from None
        return X

    def predict(self, X, return_std=False):
        """Prediction of the wrapped regressor (and the total standard deviation).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        return_std : bool, default=False
            Also return ``sqrt(data + model)`` (target units), see :meth:`predict_uncertainty`.

        Returns
        -------
        y_pred : ndarray of shape (n_samples,)
        y_std : ndarray of shape (n_samples,), only if ``return_std``
        """
        if return_std:
            res = self.predict_uncertainty(X)
            return res.mean, res.std
        check_is_fitted(self)
        X = check_meta_input(self, X, reset=False)
        return np.asarray(self.estimator_.predict(X)).reshape(len(X))

    def predict_uncertainty(self, X):
        """Prediction with data and model variances.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        UncertaintyDecomposition
            ``mean`` from the regressor; ``data`` per ``data_uncertainty_``; ``model``
            NUQ's ``tau^2`` on the embedding (``nuq_target="residual"``: ``b^2 + tau_r^2``,
            the squared kernel mean of the residuals plus its variance). ``data`` and
            ``model`` are variances (target units squared).
        """
        check_is_fitted(self)
        X = check_meta_input(self, X, reset=False)
        nuq_res = self.nuq_.predict_uncertainty(self._embed(X))
        model = self._model_part(nuq_res)
        if self.data_uncertainty_ == "predict_uncertainty":
            res = self.estimator_.predict_uncertainty(X)
            mean, data = res.mean, res.data
            if data is None:
                data = nuq_res.data
        elif self.data_uncertainty_ == "return_std":
            mean, std = self.estimator_.predict(X, return_std=True)
            data = np.asarray(std, dtype=np.float64) ** 2
        else:
            mean, data = self.estimator_.predict(X), nuq_res.data
        n = len(X)
        return UncertaintyDecomposition(
            mean=np.asarray(mean, dtype=np.float64).reshape(n),
            data=np.asarray(data, dtype=np.float64).reshape(n),
            model=model,
        )

    def _model_part(self, nuq_res):
        """The model variance (n,) from NUQ's output: ``tau^2`` ("target"), or the
        posterior expected squared bias ``b^2 + tau_r^2`` ("residual"; ``b`` NUQ's kernel
        mean of the residuals). Target units squared."""
        if getattr(self, "residuals_", None) is None:
            return nuq_res.model
        return np.square(nuq_res.mean) + nuq_res.model

    def predict_interval(self, X, confidence_level=0.95, interpolate=False):
        """Central prediction interval of the total (data + model) uncertainty.

        - A regressor with a PMF over bins (``predict_distribution`` returning a
          :class:`~bayesrisk.distribution.BinnedDistribution`, e.g.
          ``OrdinalDistributionRegressor``): the interval of the PMF widened by the
          model variance, i.e. of ``Y + E`` with ``Y`` the piecewise-uniform PMF and
          ``E ~ N(0, tau^2)`` (:meth:`BinnedDistribution.widened_interval`; bounds inside
          the bin range rounded outwards to bin edges unless ``interpolate``). With
          ``tau^2 = 0`` it is the regressor's own interval.
        - Any other regressor: the Gaussian interval ``mean -+ z sqrt(data + model)``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        confidence_level : float or array-like of floats in (0, 1), default=0.95
            One level, or several (MAPIE-style).
        interpolate : bool, default=False
            PMF regressors only: exact quantiles instead of bin-edge bounds.

        Returns
        -------
        lo, hi : ndarrays of shape (n_samples,) for one level, (n_samples, n_levels)
            for a list or array of levels; target units.
        """
        levels = check_confidence_level(confidence_level)
        check_is_fitted(self)
        if hasattr(self.estimator_, "predict_distribution"):
            X = check_meta_input(self, X, reset=False)
            dist = self.estimator_.predict_distribution(X)
            if isinstance(dist, BinnedDistribution):
                tau2 = self._model_part(self.nuq_.predict_uncertainty(self._embed(X)))
                return dist.widened_interval(tau2, levels, interpolate=interpolate)
        return self.predict_uncertainty(X).interval(levels)
