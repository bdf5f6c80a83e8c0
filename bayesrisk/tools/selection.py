"""Selective prediction in practice: accept masks, rejection, thresholds for a coverage or a risk.

A selective predictor accepts the samples (pixels) whose uncertainty lies below a threshold
and abstains on the rest; the curves that score it are in :mod:`bayesrisk.metrics.selective`.
Everything here depends on the uncertainty only through its ranking (and ties).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validation import as_numeric_array, check_fraction, check_mask, check_no_nan, flat_valid_inputs
from ..metrics.point import pointwise_errors

__all__ = [
    "accept_mask",
    "reject_fraction",
    "SelectiveThreshold",
    "threshold_for_coverage",
    "threshold_for_risk",
    "accepted_pixels",
]


def accept_mask(uncertainty, coverage, *, mask=None, per_image=False) -> np.ndarray:
    """Boolean mask accepting the least uncertain share ``coverage`` of the entries.

    Exactly ``round(coverage * n)`` entries are accepted (``n`` valid entries); ties at
    the cut are broken by position (flattened order), so the density is exact.

    Parameters
    ----------
    uncertainty : array-like of any shape
        Larger = less trustworthy; only the ranking matters. NaN is allowed outside
        ``mask`` only.
    coverage : float in [0, 1]
        Target share of accepted entries (the density, for disparity maps).
    mask : bool array-like of the same shape, optional
        Valid entries; invalid ones are never accepted and do not count in ``n``.
    per_image : bool, default=False
        Apply the coverage to each slice ``uncertainty[i]`` along the first axis
        separately (a batch of maps), instead of to the whole array.

    Returns
    -------
    ndarray of bool, same shape as ``uncertainty``

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.tools.selection import accept_mask
    >>> accept_mask(np.array([0.3, 0.1, 0.9, 0.2]), coverage=0.5).tolist()
    [False, True, False, True]
    """
    cov = check_fraction("coverage", coverage, closed_low=True)
    unc = as_numeric_array("uncertainty", uncertainty)
    valid = check_mask(mask, unc.shape, "uncertainty")
    if per_image:
        if unc.ndim < 2:
            raise ValueError(f"per_image=True needs a batch of maps (ndim >= 2), got shape {unc.shape}")
        return np.stack([accept_mask(unc[i], cov, mask=None if valid is None else valid[i])
                         for i in range(len(unc))])
    flat = np.asarray(unc, dtype=np.float64).ravel()
    keep = np.ones(flat.shape, bool) if valid is None else valid.ravel()
    values = flat[keep]
    check_no_nan("uncertainty", values, allow_inf=True)
    n_accept = int(round(cov * len(values)))
    chosen = np.argsort(values, kind="stable")[:n_accept]
    out = np.zeros(flat.shape, bool)
    out[np.flatnonzero(keep)[chosen]] = True
    return out.reshape(unc.shape)


def reject_fraction(uncertainty, fraction, *, mask=None, per_image=False) -> np.ndarray:
    """Accepted mask after rejecting the most uncertain share ``fraction`` of the entries.

    Same as ``accept_mask(uncertainty, 1 - fraction, ...)``.

    Parameters
    ----------
    uncertainty : array-like of any shape
    fraction : float in [0, 1]
        Share of the valid entries to reject.
    mask, per_image : see :func:`accept_mask`.

    Returns
    -------
    ndarray of bool, same shape as ``uncertainty`` (True = accepted)

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.tools.selection import reject_fraction
    >>> reject_fraction(np.array([5.0, 1.0, 3.0, 2.0]), 0.25).tolist()
    [False, True, True, True]
    """
    frac = check_fraction("fraction", fraction, closed_low=True)
    return accept_mask(uncertainty, 1.0 - frac, mask=mask, per_image=per_image)


class SelectiveThreshold(NamedTuple):
    """An uncertainty threshold and what accepting ``uncertainty <= threshold`` gives.

    Attributes
    ----------
    threshold : float
        Uncertainty units (``-inf`` when nothing can be accepted).
    coverage : float
        Share of the calibration samples accepted.
    risk : float
        Their mean error (NaN when none is accepted).
    """

    threshold: float
    coverage: float
    risk: float

    def accept(self, uncertainty) -> np.ndarray:
        """Boolean mask ``uncertainty <= threshold`` for new data (any shape)."""
        return np.asarray(as_numeric_array("uncertainty", uncertainty)) <= self.threshold


def _threshold_table(y_true, y_pred, uncertainty, error, mask):
    """Candidate thresholds (distinct uncertainties), their coverage and exact risk."""
    yt, yp, unc = flat_valid_inputs(y_true, y_pred, uncertainty, mask)
    err = pointwise_errors(yt, yp, error)
    order = np.argsort(unc, kind="stable")
    u, e = unc[order], err[order]
    ends = np.flatnonzero(np.r_[u[1:] != u[:-1], True])  # last index of each tie group
    cum = np.cumsum(e)[ends]
    k = ends + 1
    return u[ends], k / len(u), cum / k


def threshold_for_coverage(y_true, y_pred, uncertainty, coverage, *, error="abs",
                           mask=None) -> SelectiveThreshold:
    """Largest threshold whose accepted share on calibration data is at most ``coverage``.

    Parameters
    ----------
    y_true, y_pred, uncertainty : array-like of the same shape
        Held-out calibration data (see :func:`risk_coverage_curve`).
    coverage : float in (0, 1]
    error, mask : see :func:`risk_coverage_curve`.

    Returns
    -------
    SelectiveThreshold
        Apply to new data with ``.accept(new_uncertainty)``.
    """
    cov = check_fraction("coverage", coverage)
    thr, covs, risks = _threshold_table(y_true, y_pred, uncertainty, error, mask)
    ok = np.flatnonzero(covs <= cov + 1e-12)
    if len(ok) == 0:
        return SelectiveThreshold(-np.inf, 0.0, float("nan"))
    i = ok[-1]
    return SelectiveThreshold(float(thr[i]), float(covs[i]), float(risks[i]))


def threshold_for_risk(y_true, y_pred, uncertainty, target_risk, *, error="abs",
                       mask=None) -> SelectiveThreshold:
    """Threshold of largest coverage whose selective risk on calibration data is <= target.

    The risk is not monotone in the threshold, so this scans all thresholds (distinct
    uncertainty values) and keeps the one with the largest coverage meeting the target.
    It is an empirical choice on the calibration set, not a guarantee on new data.

    Parameters
    ----------
    y_true, y_pred, uncertainty : array-like of the same shape
        Held-out calibration data.
    target_risk : float >= 0
        Largest acceptable mean error, target units (squared for ``error="squared"``).
    error, mask : see :func:`risk_coverage_curve`.

    Returns
    -------
    SelectiveThreshold
        ``threshold=-inf``, ``coverage=0`` when even the most certain group exceeds the
        target.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.tools.selection import threshold_for_risk
    >>> y = np.zeros(4); pred = np.array([0.1, 0.2, 1.0, 3.0]); unc = np.array([1, 2, 3, 4])
    >>> t = threshold_for_risk(y, pred, unc, target_risk=0.5)
    >>> t.threshold, t.coverage
    (3.0, 0.75)
    >>> t.accept(np.array([0.5, 3.5])).tolist()
    [True, False]
    """
    try:
        target = float(target_risk)
    except (TypeError, ValueError):
        raise TypeError(f"target_risk must be a number, got {target_risk!r}") from None
    if not target >= 0:
        raise ValueError(f"target_risk must be >= 0, got {target_risk!r}")
    thr, covs, risks = _threshold_table(y_true, y_pred, uncertainty, error, mask)
    ok = np.flatnonzero(risks <= target)
    if len(ok) == 0:
        return SelectiveThreshold(-np.inf, 0.0, float("nan"))
    i = ok[-1]
    return SelectiveThreshold(float(thr[i]), float(covs[i]), float(risks[i]))


def accepted_pixels(prediction, density, *, kind="total", mask=None) -> np.ndarray:
    """Accepted-pixel mask of a stereo prediction for a target density.

    Parameters
    ----------
    prediction : StereoPrediction or UncertaintyDecomposition
        Maps of shape (H, W) or (B, H, W) (a ``StereoPrediction`` is used through its
        ``decomposition``).
    density : float in [0, 1]
        Share of pixels to keep, per image: the least uncertain ones.
    kind : {"total", "data", "model", "model_bound", "total_paper", "std"}, default="total"
        Which uncertainty ranks the pixels.
    mask : bool array-like of the maps' shape, optional
        Pixels eligible at all (e.g. inside the image after cropping).

    Returns
    -------
    ndarray of bool, shape of the maps; per image exactly ``round(density * n)`` pixels.

    Raises
    ------
    ValueError
        When an image's map is constant over its eligible pixels and ``0 < density < 1``:
        a constant map cannot rank pixels (e.g. ``kind="model"`` of a calibrated pipeline
        with ``b = 0``, whose ``b tau^2`` is 0 everywhere; rank by ``prediction.tau2``).

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.decomposition import UncertaintyDecomposition
    >>> from bayesrisk.tools.selection import accepted_pixels
    >>> res = UncertaintyDecomposition(mean=np.zeros((2, 4, 4)), data=np.random.rand(2, 4, 4),
    ...                                model=np.random.rand(2, 4, 4))
    >>> accepted_pixels(res, 0.25).sum(axis=(1, 2)).tolist()
    [4, 4]
    """
    decomposition = getattr(prediction, "decomposition", prediction)
    if not hasattr(decomposition, "get"):
        raise TypeError(
            f"prediction must be a StereoPrediction or UncertaintyDecomposition, got "
            f"{type(prediction).__name__}"
        )
    unc = np.asarray(decomposition.get(kind))
    if unc.ndim not in (2, 3):
        raise ValueError(f"expected (H, W) or (B, H, W) maps, got shape {unc.shape}")
    cov = check_fraction("density", density, closed_low=True)
    valid = check_mask(mask, unc.shape, "the maps")
    maps, masks = (unc, valid) if unc.ndim == 3 else (unc[None], None if valid is None else valid[None])
    for i, m in enumerate(maps):
        values = np.asarray(m if masks is None else m[masks[i]], dtype=np.float64)
        n_accept = int(round(cov * values.size))
        if 0 < n_accept < values.size and np.all(values == values.flat[0]):
            hint = (" A calibrated pipeline whose model scale is b = 0 (the shipped model) predicts b tau^2 = 0 "
                    "everywhere: rank by the raw tau^2, accept_mask(prediction.tau2, density), or use "
                    "kind='total'." if kind == "model" else "")
            raise ValueError(
                f"the {kind!r} uncertainty of image {i} is constant ({values.flat[0]:g} on all {values.size} "
                f"eligible pixels): it cannot rank pixels, and accepting {n_accept} of them would follow "
                f"raster order.{hint}")
    return accept_mask(unc, density, mask=mask, per_image=unc.ndim == 3)
