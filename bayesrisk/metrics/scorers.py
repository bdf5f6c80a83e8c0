"""scikit-learn scorers for uncertainty quality, built on :mod:`bayesrisk.metrics`.

A scorer is a callable ``scorer(estimator, X, y) -> float`` where greater is better, so
it can be passed as ``scoring=`` to ``GridSearchCV``, ``cross_val_score``,
``cross_validate`` or in a multi-metric ``scoring={"name": scorer, ...}`` dict. The
scorers here are instances of small module-level classes: they pickle (``n_jobs > 1``)
and ``clone``-free reuse is safe because they hold only their parameters.

Estimators are expected to follow the library contract (``docs/architecture.md``):
``predict_uncertainty(X) -> UncertaintyDecomposition`` and, optionally,
``predict_interval(X, confidence_level=...) -> (lower, upper)``; the protocol that
reads them from any estimator is :mod:`bayesrisk._protocol`.

Examples
--------
>>> from bayesrisk.metrics.scorers import make_ause_scorer, make_coverage_scorer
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
from __future__ import annotations

import inspect

import numpy as np

from .._protocol import KINDS, predict_interval, predict_mean_std, predict_uncertainty
from .._validation import check_confidence_level, check_fraction
from .intervals import coverage_score, mean_interval_width
from .point import ERRORS
from .proper import crps_score, nll_score
from .selective import risk_coverage_curve, selective_risk
from .sparsification import ause_score

__all__ = [
    "UncertaintyScorer",
    "AUSEScorer",
    "CoverageScorer",
    "CalibrationScorer",
    "IntervalWidthScorer",
    "ProperScorer",
    "AURCScorer",
    "SelectiveRiskScorer",
    "make_ause_scorer",
    "make_coverage_scorer",
    "make_calibration_scorer",
    "make_interval_width_scorer",
    "make_nll_scorer",
    "make_crps_scorer",
    "make_aurc_scorer",
    "make_selective_risk_scorer",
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


# keyword arguments of ause_score that make sense for a scorer (no groups / mask: the
# cross-validation split would not carry them)
_AUSE_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(ause_score).parameters.items()
    if name in ("n_steps", "fractions", "error", "normalize", "reduction")
}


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


class AURCScorer(UncertaintyScorer):
    """``-AURC`` (or ``-excess AURC``) of one uncertainty component; see :func:`make_aurc_scorer`."""

    _factory = "make_aurc_scorer"
    _sign = -1

    def __init__(self, kind="total", error="abs", excess=False):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if error not in ERRORS:
            raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
        self.kind, self.error, self.excess = kind, error, bool(excess)

    def _params(self) -> dict:
        return {"kind": self.kind, "error": self.error, "excess": self.excess}

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        if sample_weight is not None:
            raise ValueError("AURC scorers do not support sample_weight")
        res = predict_uncertainty(estimator, X)
        curve = risk_coverage_curve(self._y(y), res.mean, res.get(self.kind), error=self.error)
        return -(curve.excess_aurc if self.excess else curve.aurc)


class SelectiveRiskScorer(UncertaintyScorer):
    """``-selective risk`` at a fixed coverage; see :func:`make_selective_risk_scorer`."""

    _factory = "make_selective_risk_scorer"
    _sign = -1

    def __init__(self, coverage=0.8, kind="total", error="abs"):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if error not in ERRORS:
            raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
        self.coverage = check_fraction("coverage", coverage)
        self.kind, self.error = kind, error

    def _params(self) -> dict:
        return {"coverage": self.coverage, "kind": self.kind, "error": self.error}

    def __call__(self, estimator, X, y, sample_weight=None) -> float:
        if sample_weight is not None:
            raise ValueError("selective-risk scorers do not support sample_weight")
        res = predict_uncertainty(estimator, X)
        return -selective_risk(self._y(y), res.mean, res.get(self.kind), self.coverage,
                               error=self.error)


def make_aurc_scorer(kind="total", error="abs", excess=False) -> AURCScorer:
    """Scorer returning ``-AURC`` of one uncertainty component (greater is better).

    Calls ``estimator.predict_uncertainty(X)`` once (a fitted ``Pipeline`` is unwrapped)
    and ranks the samples by ``kind``. Use it in ``GridSearchCV``/``cross_val_score``.

    Parameters
    ----------
    kind : {"total", "data", "model", "model_bound", "total_paper", "std"}, default="total"
    error : {"abs", "squared"}, default="abs"
    excess : bool, default=False
        Score ``-(AURC - oracle AURC)`` instead, which removes the effect of the
        prediction's overall error and measures the ranking only.

    Returns
    -------
    AURCScorer

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.ensemble import RandomForestRegressor
    >>> from sklearn.model_selection import cross_val_score
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> from bayesrisk.metrics.scorers import make_aurc_scorer
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-2, 2, (200, 1)); y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=200)
    >>> est = BayesRiskRegressor(RandomForestRegressor(10, random_state=0),
    ...                          nuq=NUQKernelRegressor(bandwidth="scott"))
    >>> scores = cross_val_score(est, X, y, cv=3, scoring=make_aurc_scorer("total"))
    >>> bool(np.all(scores <= 0))
    True
    """
    return AURCScorer(kind=kind, error=error, excess=excess)


def make_selective_risk_scorer(coverage=0.8, kind="total", error="abs") -> SelectiveRiskScorer:
    """Scorer returning ``-(mean error of the least uncertain share coverage)``.

    Parameters
    ----------
    coverage : float in (0, 1], default=0.8
    kind : str, default="total"
        Uncertainty component that ranks the samples.
    error : {"abs", "squared"}, default="abs"

    Returns
    -------
    SelectiveRiskScorer
    """
    return SelectiveRiskScorer(coverage=coverage, kind=kind, error=error)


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
