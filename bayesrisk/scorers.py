"""scikit-learn scorers for uncertainty quality, built on :mod:`bayesrisk.metrics`.

A scorer is a callable ``scorer(estimator, X, y) -> float`` where greater is better, so
it can be passed as ``scoring=`` to ``GridSearchCV``, ``cross_val_score``,
``cross_validate`` or in a multi-metric ``scoring={"name": scorer, ...}`` dict. The
scorers here are instances of small module-level classes: they pickle (``n_jobs > 1``)
and ``clone``-free reuse is safe because they hold only their parameters.

Estimators are expected to follow the library contract (``docs/architecture.md``):
``predict_uncertainty(X) -> UncertaintyDecomposition`` and, optionally,
``predict_interval(X, confidence_level=...) -> (lower, upper)``.

Examples
--------
>>> from bayesrisk.scorers import make_ause_scorer, make_coverage_scorer
>>> make_ause_scorer("model", n_steps=20)
make_ause_scorer(kind='model', n_steps=20)
>>> make_coverage_scorer(0.9)
make_coverage_scorer(confidence_level=0.9)

Typical use::

    GridSearchCV(est, grid, scoring={"ause": ause_total_scorer,
                                     "coverage": coverage95_scorer},
                 refit="ause")
"""
from __future__ import annotations

import inspect

import numpy as np

from ._validation import check_confidence_level
from .decomposition import gaussian_interval
from .metrics import ause_score, coverage_score, crps_score, mean_interval_width, nll_score

__all__ = [
    "AUSEScorer",
    "CoverageScorer",
    "CalibrationScorer",
    "IntervalWidthScorer",
    "ProperScorer",
    "make_ause_scorer",
    "make_coverage_scorer",
    "make_calibration_scorer",
    "make_interval_width_scorer",
    "make_nll_scorer",
    "make_crps_scorer",
    "KINDS",
    "UncertaintyScorer",
    "unwrap_pipeline",
    "predict_uncertainty",
    "check_has_uncertainty",
    "predict_interval",
    "predict_mean_std",
    "get_scorer_dict",
    "get_scorer",
    "ause_total_scorer",
    "ause_data_scorer",
    "ause_model_scorer",
    "coverage95_scorer",
    "calibration95_scorer",
    "interval_width95_scorer",
    "nll_scorer",
    "crps_scorer",
]

#: uncertainty components accepted by ``UncertaintyDecomposition.get``
KINDS = ("total", "data", "model", "model_bound", "total_paper", "std")

# keyword arguments of ause_score that make sense for a scorer (no groups / mask: the
# cross-validation split would not carry them)
_AUSE_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(ause_score).parameters.items()
    if name in ("n_steps", "fractions", "error", "normalize", "reduction")
}


def unwrap_pipeline(estimator, X):
    """For a fitted sklearn Pipeline: its final step and X transformed by the steps before it.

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
    from sklearn.pipeline import Pipeline

    while isinstance(estimator, Pipeline):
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


class UncertaintyScorer:
    """Base of the scorers: repr in the ``make_*`` form, equality, greater-is-better.

    Subclasses set ``_factory`` (the ``make_*`` name of the repr), ``_sign`` (-1 for a
    loss) and implement ``_params()`` and ``__call__(estimator, X, y, sample_weight=None)``.
    """

    _factory = ""
    _sign = 1
    greater_is_better = True

    def _params(self) -> dict:
        raise NotImplementedError

    def _repr_params(self) -> dict:
        return self._params()

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._repr_params().items())
        return f"{self._factory}({args})"

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self._params() == other._params()

    def __hash__(self) -> int:
        return hash((type(self), repr(self)))

    @staticmethod
    def _y(y) -> np.ndarray:
        y = np.asarray(y)
        if y.ndim == 2 and y.shape[1] == 1:
            y = y[:, 0]
        return y


class AUSEScorer(UncertaintyScorer):
    """``-AUSE`` of one uncertainty component (greater is better); see :func:`make_ause_scorer`."""

    _factory = "make_ause_scorer"
    _sign = -1

    def __init__(self, kind="total", **ause_kwargs):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        unknown = set(ause_kwargs) - set(_AUSE_DEFAULTS)
        if unknown:
            raise TypeError(
                f"unexpected AUSE argument(s) {sorted(unknown)}; allowed: {sorted(_AUSE_DEFAULTS)}"
                " (groups and mask cannot follow a cross-validation split)"
            )
        if ause_kwargs.get("reduction") == "none":
            raise ValueError("reduction='none' returns an array; a scorer needs a float")
        if ause_kwargs.get("fractions") is not None:
            ause_kwargs["fractions"] = tuple(float(f) for f in ause_kwargs["fractions"])
        self.kind = kind
        self.ause_kwargs = ause_kwargs

    def _params(self) -> dict:
        return {"kind": self.kind, **self.ause_kwargs}

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        if sample_weight is not None:
            raise ValueError("AUSE scorers do not support sample_weight")
        res = predict_uncertainty(estimator, X)
        unc = res.get(self.kind)
        return -ause_score(self._y(y), res.mean, unc, **self.ause_kwargs)


class CoverageScorer(UncertaintyScorer):
    """Empirical coverage of the estimator's intervals; see :func:`make_coverage_scorer`."""

    _factory = "make_coverage_scorer"

    def __init__(self, confidence_level=0.95):
        self.confidence_level = check_confidence_level(confidence_level, scalar=True)

    def _params(self) -> dict:
        return {"confidence_level": self.confidence_level}

    def _coverage(self, estimator, X, y, sample_weight):
        lo, hi = predict_interval(estimator, X, self.confidence_level)
        return coverage_score(self._y(y), lo, hi, sample_weight=sample_weight)

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        return self._coverage(estimator, X, y, sample_weight)


class CalibrationScorer(CoverageScorer):
    """``-|coverage - confidence_level|``; see :func:`make_calibration_scorer`."""

    _factory = "make_calibration_scorer"
    _sign = -1

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        cov = self._coverage(estimator, X, y, sample_weight)
        return -abs(cov - self.confidence_level)


class IntervalWidthScorer(CoverageScorer):
    """``-mean interval width``; see :func:`make_interval_width_scorer`."""

    _factory = "make_interval_width_scorer"
    _sign = -1

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        if sample_weight is not None:
            raise ValueError("the interval-width scorer does not support sample_weight")
        lo, hi = predict_interval(estimator, X, self.confidence_level)
        return -mean_interval_width(lo, hi)


class ProperScorer(UncertaintyScorer):
    """Minus a proper score (Gaussian NLL or CRPS) of ``N(mean, total)``; see
    :func:`make_nll_scorer` and :func:`make_crps_scorer`."""

    _sign = -1
    _metrics = {"nll": nll_score, "crps": crps_score}

    def __init__(self, metric="nll"):
        if metric not in self._metrics:
            raise ValueError(f"metric must be one of {sorted(self._metrics)}, got {metric!r}")
        self.metric = metric
        self._factory = f"make_{metric}_scorer"

    def _params(self) -> dict:
        return {"metric": self.metric}

    def _repr_params(self) -> dict:
        return {}

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        mean, std = predict_mean_std(estimator, X)
        return -self._metrics[self.metric](self._y(y), mean, std, sample_weight=sample_weight)


def make_nll_scorer() -> ProperScorer:
    """Scorer returning minus the mean Gaussian NLL of ``y`` under ``N(mean, total)``.

    The mean and ``sqrt(total)`` come from :func:`predict_mean_std`
    (``predict_uncertainty``, else ``predict(X, return_std=True)``). Greater is better.

    Returns
    -------
    ProperScorer

    Examples
    --------
    >>> make_nll_scorer()
    make_nll_scorer()
    """
    return ProperScorer("nll")


def make_crps_scorer() -> ProperScorer:
    """Scorer returning minus the mean Gaussian CRPS of ``N(mean, total)`` (target units).

    Returns
    -------
    ProperScorer

    Examples
    --------
    >>> make_crps_scorer()
    make_crps_scorer()
    """
    return ProperScorer("crps")


def make_ause_scorer(kind="total", **ause_kwargs) -> AUSEScorer:
    """Scorer returning ``-AUSE`` of one uncertainty component (greater is better).

    The scorer calls ``estimator.predict_uncertainty(X)`` once and ranks the samples by
    ``result.get(kind)``; the error is ``|result.mean - y|``. One validation fold is one
    group (no per-image pooling inside a fold).

    Parameters
    ----------
    kind : {"total", "data", "model", "model_bound", "total_paper", "std"}, default "total"
        Uncertainty component (``UncertaintyDecomposition.get``). ``"model"`` and
        ``"model_bound"`` rank identically, so their AUSE is the same.
    **ause_kwargs
        Passed to :func:`bayesrisk.metrics.ause_score`: ``n_steps``, ``fractions``,
        ``error``, ``normalize``, ``reduction`` (not ``"none"``).

    Returns
    -------
    AUSEScorer
        Picklable callable ``scorer(estimator, X, y) -> float``.

    Examples
    --------
    >>> scorer = make_ause_scorer("data", error="squared")
    >>> scorer
    make_ause_scorer(kind='data', error='squared')
    """
    return AUSEScorer(kind, **ause_kwargs)


def make_coverage_scorer(confidence_level=0.95) -> CoverageScorer:
    """Scorer returning the empirical coverage of ``confidence_level`` intervals.

    Intervals come from :func:`predict_interval` (the estimator's ``predict_interval``,
    else a Gaussian ``mean -+ z sqrt(total)``, else ``predict(X, return_std=True)``).
    Note that "greater is better" is only half true for coverage: wide intervals reach 1.
    Use :func:`make_calibration_scorer` for model selection.

    Parameters
    ----------
    confidence_level : float in (0, 1), default 0.95

    Returns
    -------
    CoverageScorer

    Examples
    --------
    >>> make_coverage_scorer()
    make_coverage_scorer(confidence_level=0.95)
    """
    return CoverageScorer(confidence_level)


def make_calibration_scorer(confidence_level=0.95) -> CalibrationScorer:
    """Scorer returning ``-|coverage - confidence_level|`` (0 is perfectly calibrated).

    Parameters
    ----------
    confidence_level : float in (0, 1), default 0.95

    Returns
    -------
    CalibrationScorer

    Examples
    --------
    >>> make_calibration_scorer(0.9)
    make_calibration_scorer(confidence_level=0.9)
    """
    return CalibrationScorer(confidence_level)


def make_interval_width_scorer(confidence_level=0.95) -> IntervalWidthScorer:
    """Scorer returning minus the mean width of ``confidence_level`` intervals (target units).

    Parameters
    ----------
    confidence_level : float in (0, 1), default 0.95

    Returns
    -------
    IntervalWidthScorer

    Examples
    --------
    >>> make_interval_width_scorer()
    make_interval_width_scorer(confidence_level=0.95)
    """
    return IntervalWidthScorer(confidence_level)


ause_total_scorer = make_ause_scorer("total")
ause_data_scorer = make_ause_scorer("data")
ause_model_scorer = make_ause_scorer("model")
coverage95_scorer = make_coverage_scorer(0.95)
calibration95_scorer = make_calibration_scorer(0.95)
interval_width95_scorer = make_interval_width_scorer(0.95)
nll_scorer = make_nll_scorer()
crps_scorer = make_crps_scorer()


def get_scorer_dict() -> dict:
    """Fresh instances of the predefined scorers, usable as a multi-metric ``scoring``.

    Returns
    -------
    dict of str to scorer
        Keys ``"ause_total"``, ``"ause_data"``, ``"ause_model"``, ``"coverage95"``,
        ``"calibration95"``, ``"interval_width95"``, ``"nll"``, ``"crps"``.

    Examples
    --------
    >>> sorted(get_scorer_dict())[:3]
    ['ause_data', 'ause_model', 'ause_total']
    """
    return {
        "ause_total": make_ause_scorer("total"),
        "ause_data": make_ause_scorer("data"),
        "ause_model": make_ause_scorer("model"),
        "coverage95": make_coverage_scorer(0.95),
        "calibration95": make_calibration_scorer(0.95),
        "interval_width95": make_interval_width_scorer(0.95),
        "nll": make_nll_scorer(),
        "crps": make_crps_scorer(),
    }


def get_scorer(name: str):
    """One predefined scorer by its :func:`get_scorer_dict` name.

    Examples
    --------
    >>> get_scorer("ause_model")
    make_ause_scorer(kind='model')
    """
    scorers = get_scorer_dict()
    if name not in scorers:
        raise ValueError(f"unknown scorer {name!r}; available: {sorted(scorers)}")
    return scorers[name]
