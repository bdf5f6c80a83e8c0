"""Interval quality: coverage of ``[lower, upper]``, mean width, mean uncertainty."""
from __future__ import annotations

import numpy as np

from .._validation import prepare_arrays
from .point import _weighted_mean


def _prepare_interval(y_true, lower, upper, mask):
    arrays = {"lower": lower, "upper": upper} if y_true is None else {
        "y_true": y_true, "lower": lower, "upper": upper}
    flat, _ = prepare_arrays(arrays, mask, allow_inf=("lower", "upper"))
    lo, hi = flat[-2], flat[-1]
    if np.any(lo > hi):
        raise ValueError(
            f"lower > upper at {int(np.sum(lo > hi))} of {lo.size} valid positions; "
            "intervals must satisfy lower <= upper"
        )
    return flat


def coverage_score(y_true, lower, upper, mask=None, sample_weight=None) -> float:
    """Fraction of ground truths inside their interval ``[lower, upper]`` (inclusive).

    Parameters
    ----------
    y_true : array-like
        Ground truth (target units).
    lower, upper : array-like, same shape
        Interval bounds, ``lower <= upper`` (infinite bounds allowed).
    mask : array-like of bool, same shape, optional
        ``True`` marks valid entries.
    sample_weight : array-like, same shape, optional
        Non-negative weights (default equal).

    Returns
    -------
    float
        Empirical coverage in [0, 1]; compare with the nominal confidence level.

    Examples
    --------
    >>> coverage_score([1.0, 2.0, 3.0, 4.0], [0.0, 2.5, 2.0, 4.0], [2.0, 3.0, 4.0, 5.0])
    0.75
    """
    yt, lo, hi = _prepare_interval(y_true, lower, upper, mask)
    inside = (yt >= lo) & (yt <= hi)
    # rounding of the weighted sum can exceed 1 by an ulp: keep the documented [0, 1] range
    return min(1.0, _weighted_mean(inside, sample_weight, mask, np.shape(y_true)))


def mean_interval_width(lower, upper, mask=None) -> float:
    """Mean width ``upper - lower`` of prediction intervals (target units).

    Parameters
    ----------
    lower, upper : array-like of the same shape
        Interval bounds, ``lower <= upper``.
    mask : array-like of bool, optional
        ``True`` marks valid entries.

    Returns
    -------
    float
        Mean width (``inf`` if any valid interval is unbounded).

    Examples
    --------
    >>> mean_interval_width([0.0, 1.0], [2.0, 2.0])
    1.5
    """
    lo, hi = _prepare_interval(None, lower, upper, mask)
    return float(np.mean(hi.astype(np.float64) - lo.astype(np.float64)))


def mean_uncertainty(uncertainty, mask=None) -> float:
    """Plain mean of an uncertainty map over valid pixels (the paper's "balance" columns).

    Parameters
    ----------
    uncertainty : array-like
        Non-negative uncertainty (e.g. a variance, px**2, or ``U_m``, px).
    mask : array-like of bool, optional
        ``True`` marks valid pixels.

    Returns
    -------
    float
        Mean in the units of ``uncertainty``.

    Examples
    --------
    >>> mean_uncertainty([[1.0, 3.0], [0.0, 9.0]], mask=[[True, True], [True, False]])
    1.3333333333333333
    """
    (u,), _ = prepare_arrays({"uncertainty": uncertainty}, mask)
    if np.any(u < 0):
        raise ValueError(
            f"uncertainty has {int(np.sum(u < 0))} negative values; it must be >= 0"
        )
    return float(np.mean(u, dtype=np.float64))
