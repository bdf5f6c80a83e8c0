"""Selective-prediction metrics: risk--coverage curves, AURC, selective risk.

A selective predictor accepts the samples (pixels) whose uncertainty lies below a threshold
and abstains on the rest. Its quality is the **risk--coverage curve**: for every coverage
``c = k / n`` the mean error of the ``k`` least uncertain samples. The area under it (AURC,
Geifman & El-Yaniv 2017) is the mean of the curve over ``k = 1..n``; the oracle, which
ranks by the error itself, has the smallest possible AURC, and a random ranking has AURC
equal to the mean error. ``excess_aurc_score`` subtracts the oracle's area.

Everything here depends on the uncertainty only through its ranking (and ties), so it is
free of the scale of the uncertainty (a variance, a standard deviation or a NUQ ``tau^2``
with any constant factor give the same curve). Ties are resolved in expectation: inside a
group of equal uncertainties every sample counts with the group's mean error, so a
constant uncertainty gives the flat random curve whatever the input order.

Units: risks are in target units (``error="abs"``) or target units squared
(``error="squared"``); coverages are fractions in (0, 1].
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validation import check_fraction, flat_valid_inputs
from .point import pointwise_errors


class RiskCoverageCurve(NamedTuple):
    """Risk--coverage curve of one ranking.

    Attributes
    ----------
    coverage : ndarray of shape (n,)
        ``k / n`` for ``k = 1..n`` (fraction of accepted samples).
    risk : ndarray of shape (n,)
        Mean error of the ``k`` least uncertain samples (ties in expectation).
    oracle : ndarray of shape (n,)
        The same for the ranking by the error itself (the lower envelope).
    thresholds : ndarray of shape (n,)
        Uncertainty of the ``k``-th least uncertain sample: accepting
        ``uncertainty <= thresholds[k-1]`` keeps at least ``k`` samples.
    """

    coverage: np.ndarray
    risk: np.ndarray
    oracle: np.ndarray
    thresholds: np.ndarray

    @property
    def aurc(self) -> float:
        """Area under the risk curve, ``mean(risk)``."""
        return float(np.mean(self.risk))

    @property
    def excess_aurc(self) -> float:
        """``aurc`` minus the oracle's area (>= 0)."""
        return float(np.mean(self.risk) - np.mean(self.oracle))


def _sorted_expected_errors(err, unc):
    """Errors in ascending-uncertainty order, each replaced by the mean of its tie group."""
    order = np.argsort(unc, kind="stable")
    u, e = unc[order], err[order]
    starts = np.flatnonzero(np.r_[True, u[1:] != u[:-1]])
    sums = np.add.reduceat(e, starts)
    counts = np.diff(np.r_[starts, len(u)])
    return np.repeat(sums / counts, counts), u


def _risk_curve(err, unc):
    e, u = _sorted_expected_errors(err, unc)
    k = np.arange(1, len(e) + 1)
    return np.cumsum(e) / k, u


def risk_coverage_curve(y_true, y_pred, uncertainty, *, error="abs", mask=None) -> RiskCoverageCurve:
    """Risk--coverage curve of accepting the least uncertain samples first.

    Parameters
    ----------
    y_true, y_pred : array-like of any shape (n_samples,), (H, W), (B, H, W), ...
        Targets and predictions, target units.
    uncertainty : array-like of the same shape
        Any score that is larger where the prediction is less trustworthy (a variance,
        a std, ``tau^2``, ...); only its ranking matters.
    error : {"abs", "squared"}, default="abs"
        Per-sample error: ``|y_pred - y_true|`` or its square.
    mask : bool array-like of the same shape, optional
        True for the entries to use (e.g. valid ground-truth pixels).

    Returns
    -------
    RiskCoverageCurve
        Arrays of length ``n`` = number of valid entries.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.metrics.selective import risk_coverage_curve
    >>> y = np.zeros(4); pred = np.array([0.1, 2.0, 0.3, 1.0])
    >>> curve = risk_coverage_curve(y, pred, uncertainty=np.array([1, 4, 2, 3]))
    >>> curve.risk.round(3).tolist()
    [0.1, 0.2, 0.467, 0.85]
    >>> curve.excess_aurc
    0.0
    """
    yt, yp, unc = flat_valid_inputs(y_true, y_pred, uncertainty, mask)
    err = pointwise_errors(yt, yp, error)
    risk, thresholds = _risk_curve(err, unc)
    oracle, _ = _risk_curve(err, err)
    n = len(err)
    return RiskCoverageCurve(np.arange(1, n + 1) / n, risk, oracle, thresholds)


def aurc_score(y_true, y_pred, uncertainty, *, error="abs", mask=None) -> float:
    """Area under the risk--coverage curve (lower is better).

    ``AURC = (1/n) sum_k risk(k/n)``; a random ranking has ``AURC = mean error``, the
    oracle the smallest value. Parameters as in :func:`risk_coverage_curve`.

    Returns
    -------
    float
        Target units (``error="abs"``) or squared units (``"squared"``).

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.metrics.selective import aurc_score
    >>> y, pred = np.zeros(3), np.array([1.0, 2.0, 3.0])
    >>> aurc_score(y, pred, uncertainty=np.ones(3))   # constant: the mean error
    2.0
    """
    return risk_coverage_curve(y_true, y_pred, uncertainty, error=error, mask=mask).aurc


def excess_aurc_score(y_true, y_pred, uncertainty, *, error="abs", mask=None) -> float:
    """AURC minus the oracle's AURC (>= 0, 0 for a perfect ranking); see :func:`aurc_score`."""
    return risk_coverage_curve(y_true, y_pred, uncertainty, error=error, mask=mask).excess_aurc


def selective_risk(y_true, y_pred, uncertainty, coverage, *, error="abs", mask=None) -> float:
    """Mean error of the ``ceil(coverage * n)`` least uncertain samples.

    Parameters
    ----------
    coverage : float in (0, 1]
    Other parameters as in :func:`risk_coverage_curve`.

    Returns
    -------
    float
        Target units (or squared units).
    """
    cov = check_fraction("coverage", coverage)
    curve = risk_coverage_curve(y_true, y_pred, uncertainty, error=error, mask=mask)
    k = max(1, int(np.ceil(cov * len(curve.risk) - 1e-9)))
    return float(curve.risk[k - 1])
