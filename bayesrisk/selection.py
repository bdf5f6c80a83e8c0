"""Selective prediction: answer only where the uncertainty is low.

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

from ._validation import as_numeric_array, check_mask, check_no_nan, prepare_arrays
from .metrics import ERRORS, pointwise_errors
from .scorers import KINDS, UncertaintyScorer, predict_uncertainty

__all__ = [
    "RiskCoverageCurve",
    "risk_coverage_curve",
    "aurc_score",
    "excess_aurc_score",
    "selective_risk",
    "accept_mask",
    "reject_fraction",
    "SelectiveThreshold",
    "threshold_for_coverage",
    "threshold_for_risk",
    "accepted_pixels",
    "AURCScorer",
    "SelectiveRiskScorer",
    "make_aurc_scorer",
    "make_selective_risk_scorer",
]

# --------------------------------------------------------------------------- validation
def _flat_inputs(y_true, y_pred, uncertainty, mask):
    """Validated flat float64 ``(y_true, y_pred, uncertainty)`` of the valid entries.

    ``uncertainty`` may be ``+inf`` (e.g. NUQ without prior far from the data); NaN is an
    error inside the mask."""
    flat, _ = prepare_arrays({"y_true": y_true, "y_pred": y_pred, "uncertainty": uncertainty}, mask,
                          allow_inf=("uncertainty",))
    return [np.asarray(a, dtype=np.float64) for a in flat]


def _check_fraction(name, value, *, closed_low=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number in (0, 1], got {value!r}") from None
    ok = (0.0 <= v <= 1.0) if closed_low else (0.0 < v <= 1.0)
    if not ok:
        interval = "[0, 1]" if closed_low else "(0, 1]"
        raise ValueError(f"{name} must lie in {interval}, got {value!r}")
    return v


# --------------------------------------------------------------------------- curves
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
    >>> from bayesrisk.selection import risk_coverage_curve
    >>> y = np.zeros(4); pred = np.array([0.1, 2.0, 0.3, 1.0])
    >>> curve = risk_coverage_curve(y, pred, uncertainty=np.array([1, 4, 2, 3]))
    >>> curve.risk.round(3).tolist()
    [0.1, 0.2, 0.467, 0.85]
    >>> curve.excess_aurc
    0.0
    """
    yt, yp, unc = _flat_inputs(y_true, y_pred, uncertainty, mask)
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
    >>> from bayesrisk.selection import aurc_score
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
    cov = _check_fraction("coverage", coverage)
    curve = risk_coverage_curve(y_true, y_pred, uncertainty, error=error, mask=mask)
    k = max(1, int(np.ceil(cov * len(curve.risk) - 1e-9)))
    return float(curve.risk[k - 1])


# --------------------------------------------------------------------------- decisions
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
    >>> from bayesrisk.selection import accept_mask
    >>> accept_mask(np.array([0.3, 0.1, 0.9, 0.2]), coverage=0.5).tolist()
    [False, True, False, True]
    """
    cov = _check_fraction("coverage", coverage, closed_low=True)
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
    >>> from bayesrisk.selection import reject_fraction
    >>> reject_fraction(np.array([5.0, 1.0, 3.0, 2.0]), 0.25).tolist()
    [False, True, True, True]
    """
    frac = _check_fraction("fraction", fraction, closed_low=True)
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
    yt, yp, unc = _flat_inputs(y_true, y_pred, uncertainty, mask)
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
    cov = _check_fraction("coverage", coverage)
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
    >>> from bayesrisk.selection import threshold_for_risk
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
    >>> from bayesrisk.selection import accepted_pixels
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
    cov = _check_fraction("density", density, closed_low=True)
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


# --------------------------------------------------------------------------- scorers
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
        self.coverage = _check_fraction("coverage", coverage)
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
    >>> from bayesrisk.selection import make_aurc_scorer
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
