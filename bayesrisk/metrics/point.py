"""Point accuracy: per-entry errors, EPE, D1 (and the weighted mean the other metrics share).

Conventions: ``docs/algorithms.md`` section 4; masks and NaN as in :mod:`bayesrisk.metrics`.
"""
from __future__ import annotations

import numpy as np

from .._validation import (
    as_numeric_array,
    check_mask,
    check_no_nan,
    check_same_shape,
    prepare_arrays,
    select_valid,
)


#: the per-entry errors of :func:`pointwise_errors` (``error=`` of AUSE and the risk curves)
ERRORS = ("abs", "squared")


def pointwise_errors(y_true, y_pred, error: str = "abs") -> np.ndarray:
    """Per-entry error ``|y_pred - y_true|`` (``error="abs"``) or its square ("squared").

    Parameters
    ----------
    y_true, y_pred : ndarray of the same shape
        Already validated (see :func:`bayesrisk._validation.prepare_arrays`).
    error : {"abs", "squared"}, default="abs"

    Returns
    -------
    ndarray of float64, same shape (an overflow gives inf, reported by the callers that
    need finite errors).
    """
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    with np.errstate(over="ignore"):  # an overflow is reported by the callers that need finite errors
        diff = np.subtract(y_pred, y_true, dtype=np.float64)
    return np.abs(diff, out=diff) if error == "abs" else np.square(diff, out=diff)


def _weighted_mean(values: np.ndarray, sample_weight, mask, shape: tuple) -> float:
    """Mean of the flat valid ``values``, weighted by ``sample_weight`` (same shape as the
    reference, non-negative, finite, positive sum). The weights are divided by their
    maximum first, so weights near 1e308 do not overflow the sum."""
    values = np.asarray(values, dtype=np.float64)
    if sample_weight is None:
        return float(np.mean(values))
    w = as_numeric_array("sample_weight", sample_weight)
    check_same_shape("sample_weight", w, "y_true", shape)
    w = select_valid(w, check_mask(mask, shape)).astype(np.float64)
    check_no_nan("sample_weight", w)
    if np.any(w < 0) or not np.any(w > 0):
        raise ValueError("sample_weight must be non-negative with a positive sum")
    w = w / w.max()
    return float(np.dot(values, w) / w.sum())


def epe(y_true, y_pred, mask=None) -> float:
    """End-point error: mean absolute error over valid pixels.

    Parameters
    ----------
    y_true, y_pred : array-like of the same shape (any, e.g. ``(H, W)``)
        Ground truth and prediction, target units (px for disparity).
    mask : array-like of bool, same shape, optional
        ``True`` marks valid pixels; default all.

    Returns
    -------
    float
        ``mean |y_pred - y_true|`` in target units.

    Examples
    --------
    >>> epe([1.0, 2.0, 3.0], [1.5, 2.0, 1.0])
    0.8333333333333334
    >>> epe([1.0, 2.0, 3.0], [1.5, 2.0, 1.0], mask=[True, True, False])
    0.25
    """
    (yt, yp), _ = prepare_arrays({"y_true": y_true, "y_pred": y_pred}, mask)
    return float(np.mean(pointwise_errors(yt, yp, "abs")))


def d1_error(y_true, y_pred, mask=None, abs_thresh=3.0, rel_thresh=0.05) -> float:
    """D1 outlier rate (KITTI): fraction of pixels with a large absolute *and* relative error.

    A pixel is an outlier when ``|e| > abs_thresh`` and ``|e| > rel_thresh * |y_true|``,
    ``e = y_pred - y_true``.

    Parameters
    ----------
    y_true, y_pred : array-like of the same shape
        Ground truth and prediction (px).
    mask : array-like of bool, same shape, optional
        ``True`` marks valid pixels.
    abs_thresh : float, default 3.0
        Absolute threshold (px).
    rel_thresh : float, default 0.05
        Relative threshold (fraction of the true value; 0 disables the relative test).

    Returns
    -------
    float
        Outlier fraction in [0, 1] (KITTI tables print it in percent).

    Examples
    --------
    >>> d1_error([10.0, 100.0, 50.0], [14.0, 104.0, 50.5])
    0.3333333333333333
    """
    if not (abs_thresh >= 0 and rel_thresh >= 0):  # also refuses NaN
        raise ValueError(
            f"abs_thresh and rel_thresh must be non-negative numbers (not NaN), got "
            f"abs_thresh={abs_thresh!r}, rel_thresh={rel_thresh!r}")
    (yt, yp), _ = prepare_arrays({"y_true": y_true, "y_pred": y_pred}, mask)
    err = pointwise_errors(yt, yp, "abs")
    bad = (err > abs_thresh) & (err > rel_thresh * np.abs(yt.astype(np.float64, copy=False)))
    return float(np.mean(bad))
