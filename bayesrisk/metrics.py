"""Accuracy and uncertainty-quality metrics: EPE, D1, sparsification, AUSE, coverage, NLL, CRPS.

All functions take numpy array-likes of any shape (a 1-D vector of samples, an
``(H, W)`` disparity map, a ``(N, H, W)`` stack of maps, ...) and an optional boolean
``mask`` of the same shape (``True`` = valid pixel / sample). Values outside the mask
are ignored, NaN included; a NaN *inside* the mask is an error. Sums are accumulated in
float64.

Conventions follow ``docs/algorithms.md`` section 4 (which wins over the paper's text):

* EPE = mean ``|y_pred - y_true|`` over valid pixels (target units, px for disparity).
* D1 = fraction of valid pixels with ``|e| > abs_thresh`` **and** ``|e| > rel_thresh * |y|``.
* Sparsification: for ``f = 0, 0.01, ..., 0.99`` remove the ``floor(f * n)`` pixels with
  the highest uncertainty and record the mean error of the rest; the oracle removes the
  pixels with the highest error. Both curves are divided by the image's mean error
  (its EPE) so that they start at 1.
* AUSE = trapezoid integral over ``f`` of ``curve - oracle``, computed per image
  (``groups``) and then averaged with weights equal to the images' valid-pixel counts.

Ties in the uncertainty are resolved *in expectation*: when the cut between kept and
removed pixels falls inside a group of pixels with equal uncertainty, each pixel of that
group counts as kept with the same fraction. The result therefore does not depend on
the order of the input, nor on any strictly increasing transform of the uncertainty
(only the ranking and the tie structure enter). The oracle is treated the same way.

See ``docs/metrics.md`` for the protocol and how other implementations differ.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._validation import (
    as_numeric_array,
    check_mask,
    check_no_nan,
    check_same_shape,
    prepare_arrays,
    select_valid,
)

__all__ = [
    "epe",
    "d1_error",
    "SparsificationCurve",
    "sparsification_curve",
    "ause_score",
    "coverage_score",
    "ci95_score",
    "mean_interval_width",
    "mean_uncertainty",
    "nll_score",
    "crps_score",
    "ERRORS",
    "pointwise_errors",
]

#: the per-entry errors of :func:`pointwise_errors` (``error=`` of AUSE and the risk curves)
ERRORS = ("abs", "squared")
_REDUCTIONS = ("pixel_weighted", "mean", "none")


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


def _fractions(fractions, n_steps) -> np.ndarray:
    if fractions is None:
        n_steps = int(n_steps)
        if n_steps < 2:
            raise ValueError(f"n_steps must be >= 2, got {n_steps}")
        return np.arange(n_steps, dtype=np.float64) / n_steps
    f = np.asarray(fractions, dtype=np.float64)
    if f.ndim != 1 or f.size < 2:
        raise ValueError(f"fractions must be a 1-D array of at least 2 values, got shape {f.shape}")
    if not np.all(np.isfinite(f)) or f.min() < 0 or f.max() >= 1:
        raise ValueError("fractions must be finite and lie in [0, 1)")
    if np.any(np.diff(f) <= 0):
        raise ValueError("fractions must be strictly increasing")
    return f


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


# --------------------------------------------------------------------------- accuracy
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


# --------------------------------------------------------------------------- sparsification
def _n_kept(fractions: np.ndarray, n: int) -> np.ndarray:
    """Pixels kept after removing ``floor(f * n)`` (robust to ``0.29 * 100 = 28.999...``)."""
    x = fractions * n
    r = np.rint(x)
    removed = np.where(np.abs(x - r) <= 1e-9 * np.maximum(1.0, x), r, np.floor(x))
    removed = np.minimum(removed.astype(np.int64), n - 1)
    return n - removed


#: pixels per block in :func:`_kept_sums`; blocks this size sort inside the CPU cache
_BLOCK = 1 << 16


def _kept_sums(keys: np.ndarray, err: np.ndarray, n_kept: np.ndarray) -> np.ndarray:
    """Sum of the errors of the ``k`` pixels with the lowest key, for each ``k`` in ``n_kept``.

    ``keys`` and ``err`` are flat arrays in any order (``keys is err`` for the oracle).
    With ``t_k`` the k-th smallest key, ``a``/``b`` the numbers of keys ``< t_k`` and
    ``<= t_k``, and ``S_<``/``S_<=`` the error sums over those pixels, the tied run
    ``[a, b)`` is removed in expectation::

        sum = S_< + (k - a) / (b - a) * (S_<= - S_<)

    which is the plain sum of the k lowest when there is no tie (``b = k = a + 1``).
    The sums are accumulated block by block (each block sorted on its own, so the sort
    stays in cache); only the thresholds need the global sort of the keys.
    """
    n = keys.size
    oracle = keys is err
    if n <= _BLOCK:
        keys_sorted = None  # the single block is the global sort
    else:
        keys_sorted = np.sort(keys)
    below = np.zeros(n_kept.size)
    upto = np.zeros(n_kept.size)
    csum = np.zeros(min(n, _BLOCK) + 1)  # csum[0] = 0 stays
    thresholds = a = b = None
    for lo in range(0, n, _BLOCK):
        kb = keys[lo:lo + _BLOCK]
        if oracle:
            kb = eb = np.sort(kb)
        else:
            order = np.argsort(kb)
            kb, eb = kb[order], err[lo:lo + _BLOCK][order]
        if keys_sorted is None:
            keys_sorted = kb
        if thresholds is None:
            thresholds = keys_sorted[n_kept - 1]
            a = np.searchsorted(keys_sorted, thresholds, side="left")
            b = np.searchsorted(keys_sorted, thresholds, side="right")
        np.cumsum(eb, out=csum[1:eb.size + 1])
        below += csum[np.searchsorted(kb, thresholds, side="left")]
        upto += csum[np.searchsorted(kb, thresholds, side="right")]
    return below + (n_kept - a) / (b - a) * (upto - below)


#: error sums above this are computed on errors divided by their maximum (no overflow)
_SAFE_SUM = 1e300


def _curves(abs_err: np.ndarray, unc: np.ndarray, fractions: np.ndarray, normalize: bool,
            squared: bool = False):
    """Sparsification and oracle curves for one image (flat, valid, checked arrays).

    ``abs_err`` are absolute errors; ``squared`` squares them. When their sum could overflow
    float64 (errors near 1e308, or squares of errors above 1e150) the curves are computed on
    errors divided by their maximum and scaled back at the end (normalised curves need no
    scaling back: they do not depend on the error unit).
    """
    n = abs_err.size
    peak = float(abs_err.max())
    limit = np.sqrt(_SAFE_SUM / n) if squared else _SAFE_SUM / n
    unit = peak if peak > limit else 1.0
    err = abs_err / unit if unit != 1.0 else abs_err
    if squared:
        err = err * err
    n_kept = _n_kept(fractions, n)
    curve = _kept_sums(unc, err, n_kept)
    oracle = _kept_sums(err, err, n_kept)
    total = float(np.sum(err))
    # f = 0 keeps everything; use one total for both curves
    full = n_kept == n
    curve[full] = total
    oracle[full] = total
    curve /= n_kept
    oracle /= n_kept
    if normalize:
        scale = total / n
        if scale > 0:
            curve /= scale
            oracle /= scale
        else:  # perfect prediction: no error left to sparsify
            curve[:] = 0.0
            oracle[:] = 0.0
    elif unit != 1.0:
        factor = unit * unit if squared else unit
        curve *= factor
        oracle *= factor
    return curve, oracle


def _trapezoid(y: np.ndarray, x: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


class SparsificationCurve(NamedTuple):
    """Result of :func:`sparsification_curve`; unpacks as ``(fractions, curve, oracle)``.

    Attributes
    ----------
    fractions : ndarray of shape (n_steps,)
        Fraction of pixels removed at each step.
    curve : ndarray of shape (n_steps,)
        Mean error of the kept pixels, removal ordered by the uncertainty.
    oracle : ndarray of shape (n_steps,)
        Same with removal ordered by the true error (the best possible ranking).
    """

    fractions: np.ndarray
    curve: np.ndarray
    oracle: np.ndarray

    @property
    def sparsification_error(self) -> np.ndarray:
        """``curve - oracle`` at each fraction (>= 0 up to rounding)."""
        return self.curve - self.oracle

    @property
    def ause(self) -> float:
        """Trapezoid integral of ``curve - oracle`` over the fractions."""
        return _trapezoid(self.curve - self.oracle, self.fractions)


def _prepare_sparsification(y_true, y_pred, uncertainty, mask, error):
    (yt, yp, unc), m = prepare_arrays(
        {"y_true": y_true, "y_pred": y_pred, "uncertainty": uncertainty},
        mask,
        allow_inf=("uncertainty",),
    )
    if unc.dtype == np.float16:
        unc = unc.astype(np.float32)
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    err = pointwise_errors(yt, yp, "abs")
    if not np.all(np.isfinite(err)):
        raise ValueError(
            "y_pred - y_true overflows float64 at "
            f"{int(np.sum(~np.isfinite(err)))} valid positions; rescale the targets")
    return err, unc, m


def sparsification_curve(
    y_true,
    y_pred,
    uncertainty,
    *,
    fractions=None,
    n_steps=100,
    error="abs",
    normalize=True,
    mask=None,
) -> SparsificationCurve:
    """Sparsification curve of an uncertainty map and its oracle.

    For each fraction ``f`` the ``floor(f * n)`` valid pixels with the highest uncertainty
    are removed and the mean error of the remaining ones is recorded. The oracle removes
    the pixels with the highest error. Ties are removed in expectation (see module doc).

    Parameters
    ----------
    y_true, y_pred : array-like of the same shape
        Ground truth and prediction (target units).
    uncertainty : array-like, same shape
        Any score whose *ranking* should follow the error (variance, std, entropy,
        negative confidence...). Only the order matters, so negative values and ``inf``
        are allowed; NaN is not.
    fractions : array-like of shape (n_steps,), optional
        Strictly increasing removal fractions in [0, 1). Default
        ``0, 1/n_steps, ..., (n_steps - 1)/n_steps``.
    n_steps : int, default 100
        Number of steps when ``fractions`` is not given.
    error : {"abs", "squared"}, default "abs"
        Per-pixel error ``|e|`` (EPE) or ``e**2`` (MSE).
    normalize : bool, default True
        Divide both curves by the mean error of all valid pixels (the image's EPE), so
        that they start at 1. A perfect prediction (zero mean error) gives zero curves.
    mask : array-like of bool, same shape, optional
        ``True`` marks valid pixels.

    Returns
    -------
    SparsificationCurve
        Named tuple ``(fractions, curve, oracle)``, arrays of shape (n_steps,);
        ``.ause`` gives the area between them.

    Examples
    --------
    >>> y = [0.0, 0.0, 0.0, 0.0]
    >>> pred = [1.0, 2.0, 3.0, 4.0]
    >>> fr, curve, oracle = sparsification_curve(y, pred, [4, 3, 2, 1],
    ...                                          fractions=[0, 0.25, 0.5, 0.75])
    >>> curve.tolist()
    [1.0, 1.2, 1.4, 1.6]
    >>> oracle.tolist()
    [1.0, 0.8, 0.6, 0.4]
    """
    f = _fractions(fractions, n_steps)
    err, unc, _ = _prepare_sparsification(y_true, y_pred, uncertainty, mask, error)
    curve, oracle = _curves(err, unc, f, bool(normalize), squared=error == "squared")
    return SparsificationCurve(f, curve, oracle)


def _group_slices(labels: np.ndarray):
    """Order that makes equal labels contiguous (None if already sorted) and block bounds."""
    order = None
    if labels.size > 1 and not np.all(labels[1:] >= labels[:-1]):
        order = np.argsort(labels, kind="stable")
        labels = labels[order]
    starts = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    bounds = np.concatenate(([0], starts, [labels.size]))
    return order, bounds


def _broadcast_groups(groups, shape: tuple) -> np.ndarray:
    g = np.asarray(groups)
    if g.shape == shape:
        return g
    if len(shape) > 1 and g.ndim == 1 and g.shape[0] == shape[0]:
        # one label per image of an (N, ...) stack
        return np.broadcast_to(g.reshape((-1,) + (1,) * (len(shape) - 1)), shape)
    raise ValueError(
        f"shape mismatch: groups has shape {g.shape}; expected the shape of y_true {shape} "
        f"or one label per leading index, shape ({shape[0] if shape else 0},)"
    )


def ause_score(
    y_true,
    y_pred,
    uncertainty,
    groups=None,
    *,
    n_steps=100,
    fractions=None,
    error="abs",
    normalize=True,
    reduction="pixel_weighted",
    mask=None,
):
    """Area Under the Sparsification Error curve (lower is better, 0 = oracle ranking).

    Per group (image): AUSE = trapezoid integral over the removal fraction of
    ``curve - oracle`` (see :func:`sparsification_curve`). The groups are then combined
    by ``reduction``. The defaults are the paper's protocol (docs/algorithms.md section 4):
    100 steps ``0, 0.01, ..., 0.99``, absolute error, curves normalised by each image's
    EPE, per-image AUSE averaged with weights equal to the valid-pixel counts.

    Parameters
    ----------
    y_true, y_pred : array-like of the same shape
        Ground truth and prediction (target units).
    uncertainty : array-like, same shape
        Uncertainty score; only its ranking matters (negative values and inf allowed).
    groups : array-like, optional
        Group label (e.g. image index) of every pixel, same shape as ``y_true``; or, for
        an ``(N, ...)`` stack, one label per leading index, shape ``(N,)``. Default: all
        valid pixels form one group. Pass ``np.arange(N)`` for the per-image protocol on a
        stack of N maps.
    n_steps : int, default 100
        Number of removal steps when ``fractions`` is not given.
    fractions : array-like, optional
        Explicit strictly increasing removal fractions in [0, 1).
    error : {"abs", "squared"}, default "abs"
        Per-pixel error.
    normalize : bool, default True
        Divide each group's curves by its mean error (EPE).
    reduction : {"pixel_weighted", "mean", "none"}, default "pixel_weighted"
        Combine per-group values by the valid-pixel-weighted mean, the plain mean, or
        return them all (ascending label order; groups without valid pixels omitted).
    mask : array-like of bool, same shape, optional
        ``True`` marks valid pixels.

    Returns
    -------
    float or ndarray of shape (n_groups,)
        AUSE (normalised units when ``normalize``; otherwise error units). It is >= 0:
        the oracle is optimal at every fraction, so negative values only appear at
        rounding level (about 1e-15).

    Examples
    --------
    >>> y, pred = [0.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0, 4.0]
    >>> ause_score(y, pred, [1, 2, 3, 4])  # perfect ranking
    0.0
    >>> round(ause_score(y, pred, [4, 3, 2, 1], fractions=[0, 0.25, 0.5, 0.75]), 6)
    0.45
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    f = _fractions(fractions, n_steps)
    err, unc, m = _prepare_sparsification(y_true, y_pred, uncertainty, mask, error)
    if groups is None:
        bounds = np.array([0, err.size])
    else:
        g = _broadcast_groups(groups, np.shape(y_true))
        labels = select_valid(g, m)
        order, bounds = _group_slices(labels)
        if order is not None:
            err, unc = err[order], unc[order]
    normalize = bool(normalize)
    values = np.empty(bounds.size - 1, dtype=np.float64)
    for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
        curve, oracle = _curves(err[lo:hi], unc[lo:hi], f, normalize, squared=error == "squared")
        values[i] = _trapezoid(curve - oracle, f)
    if reduction == "none":
        return values
    if reduction == "mean":
        return float(np.mean(values))
    counts = np.diff(bounds).astype(np.float64)
    return float(np.dot(values, counts) / counts.sum())


# --------------------------------------------------------------------------- intervals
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


def ci95_score(y_true, lower, upper, mask=None) -> float:
    """The paper's "95CI" metric: coverage of given 95 % intervals.

    An alias of :func:`coverage_score` under the paper's name; it does not build the
    intervals. Pass the bounds of 95 % central intervals, e.g. the bin-edge interval
    of the predicted distribution (docs/algorithms.md section 2), and compare the result with
    0.95: higher is not automatically better, since infinitely wide intervals reach 1.

    Parameters
    ----------
    y_true, lower, upper : array-like of the same shape
        Ground truth and the 95 % interval bounds.
    mask : array-like of bool, optional
        ``True`` marks valid pixels.

    Returns
    -------
    float
        Fraction of valid ground truths inside their interval.

    Examples
    --------
    >>> ci95_score([1.0, 5.0], [0.0, 0.0], [2.0, 2.0])
    0.5
    """
    return coverage_score(y_true, lower, upper, mask=mask)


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


# --------------------------------------------------------------------------- probabilistic
def _prepare_predictive(y_true, y_pred, y_std, mask, name):
    """Flat valid targets and either ``("pmf", pmf (n, K), edges (K + 1,))`` or
    ``("gaussian", mean (n,), std (n,))`` for the proper scores."""
    from .distribution import BinnedDistribution

    if isinstance(y_pred, BinnedDistribution):
        if y_std is not None:
            raise ValueError(f"{name}: give y_std only with a Gaussian mean, not with a distribution")
        (yt,), m = prepare_arrays({"y_true": y_true}, mask)
        if y_pred.shape != np.shape(y_true):
            raise ValueError(
                f"shape mismatch: the distribution has batch shape {y_pred.shape} but y_true "
                f"has shape {np.shape(y_true)}")
        pmf = y_pred.pmf.reshape(-1, y_pred.n_bins)
        if m is not None:
            pmf = pmf[m.reshape(-1)]
        return yt.astype(np.float64), "pmf", pmf, y_pred.edges
    if y_std is None:
        raise ValueError(f"{name}: y_std is required for a Gaussian prediction (or pass a BinnedDistribution)")
    (yt, mu, sd), m = prepare_arrays({"y_true": y_true, "y_pred": y_pred, "y_std": y_std}, mask)
    sd = sd.astype(np.float64)
    if np.any(sd < 0):
        raise ValueError(f"y_std has {int(np.sum(sd < 0))} negative values; it must be >= 0")
    return yt.astype(np.float64), "gaussian", mu.astype(np.float64), sd


def nll_score(y_true, y_pred, y_std=None, *, mask=None, sample_weight=None) -> float:
    """Mean negative log-likelihood of the targets under the predictive distribution.

    Gaussian: ``0.5 log(2 pi sigma^2) + (y - mu)^2 / (2 sigma^2)``. For a
    :class:`~bayesrisk.distribution.BinnedDistribution` the PMF is read as a piecewise-uniform
    density, ``-log(p_k / w_k)`` for the bin ``(t_{k-1}, t_k]`` that holds ``y`` (``y = t_0``
    counts in the first bin); a target outside the bins has density 0 and gives ``inf``.
    Lower is better; the value depends on the target unit (a density per target unit).

    Parameters
    ----------
    y_true : array-like
        Targets (target units).
    y_pred : array-like of the same shape, or BinnedDistribution
        Predictive mean, or a PMF over bins with batch shape ``y_true.shape``.
    y_std : array-like of the same shape, optional
        Predictive standard deviation ``> 0`` (target units); required for a mean, e.g.
        ``sqrt(total)`` of an :class:`~bayesrisk.decomposition.UncertaintyDecomposition`.
    mask : array-like of bool, optional
        ``True`` marks valid entries.
    sample_weight : array-like, optional
        Non-negative weights of the entries (default equal).

    Returns
    -------
    float
        Mean NLL in nats (``inf`` if a valid target has zero density).

    Examples
    --------
    >>> round(nll_score([0.0, 1.0], [0.0, 0.0], [1.0, 1.0]), 6)
    1.168939
    >>> from bayesrisk.distribution import BinnedDistribution
    >>> d = BinnedDistribution([[0.5, 0.5]], edges=[0.0, 1.0, 3.0])
    >>> round(nll_score([2.0], d), 6)   # density 0.5 / 2 in the second bin
    1.386294
    """
    yt, kind, a, b = _prepare_predictive(y_true, y_pred, y_std, mask, "nll_score")
    if kind == "gaussian":
        if np.any(b <= 0):
            raise ValueError(f"y_std has {int(np.sum(b <= 0))} zero values; the Gaussian NLL needs y_std > 0")
        z = (yt - a) / b
        values = 0.5 * np.log(2 * np.pi) + np.log(b) + 0.5 * z * z
    else:
        pmf, edges = a, b
        k = np.clip(np.searchsorted(edges, yt, side="left") - 1, 0, pmf.shape[1] - 1)
        dens = pmf[np.arange(len(yt)), k] / np.diff(edges)[k]
        dens = np.where((yt < edges[0]) | (yt > edges[-1]), 0.0, dens)
        with np.errstate(divide="ignore"):
            values = -np.log(dens)
    return _weighted_mean(values, sample_weight, mask, np.shape(y_true))


def _segment_sq(width, a, b):
    """``int_0^w (a + (b - a) t / w)^2 dt`` for a linear function from ``a`` to ``b``."""
    return width * (a * a + a * b + b * b) / 3.0


def crps_score(y_true, y_pred, y_std=None, *, mask=None, sample_weight=None) -> float:
    """Mean continuous ranked probability score ``int (F(t) - 1[t >= y])^2 dt``.

    Gaussian closed form (Gneiting and Raftery, 2007):
    ``sigma [z (2 Phi(z) - 1) + 2 phi(z) - 1 / sqrt(pi)]``, ``z = (y - mu) / sigma``; with
    ``sigma = 0`` it is ``|y - mu|``. For a
    :class:`~bayesrisk.distribution.BinnedDistribution` the integral of the piecewise-linear
    CDF (piecewise-uniform density) is exact, bin by bin, including the part of the line
    outside the bins. Lower is better; 0 only for a point mass at the target.

    Parameters
    ----------
    y_true : array-like
        Targets (target units).
    y_pred : array-like of the same shape, or BinnedDistribution
        Predictive mean, or a PMF over bins with batch shape ``y_true.shape``.
    y_std : array-like of the same shape, optional
        Predictive standard deviation ``>= 0`` (target units); required for a mean.
    mask : array-like of bool, optional
        ``True`` marks valid entries.
    sample_weight : array-like, optional
        Non-negative weights of the entries (default equal).

    Returns
    -------
    float
        Mean CRPS, target units (it reduces to the mean absolute error for point forecasts).

    Examples
    --------
    >>> round(crps_score([0.0], [0.0], [1.0]), 6)
    0.233695
    >>> crps_score([1.0, 3.0], [0.0, 0.0], [0.0, 0.0])
    2.0
    >>> from bayesrisk.distribution import BinnedDistribution
    >>> crps_score([0.5], BinnedDistribution([[1.0]], edges=[0.0, 1.0]))  # uniform on [0, 1]
    0.08333333333333333
    """
    from scipy.stats import norm

    yt, kind, a, b = _prepare_predictive(y_true, y_pred, y_std, mask, "crps_score")
    if kind == "gaussian":
        err = yt - a
        pos = b > 0
        values = np.abs(err)
        z = err[pos] / b[pos]
        values[pos] = b[pos] * (z * (2 * norm.cdf(z) - 1) + 2 * norm.pdf(z) - 1 / np.sqrt(np.pi))
    else:
        pmf, edges = a, b
        F = np.cumsum(pmf, axis=1)
        F[:, -1] = 1.0
        lo_F = np.concatenate([np.zeros((len(F), 1)), F[:, :-1]], axis=1)
        left, right = edges[:-1][None, :], edges[1:][None, :]
        y = yt[:, None]
        split = np.clip(y, left, right)
        w = right - left
        at_split = lo_F + (F - lo_F) * (split - left) / w
        below = _segment_sq(split - left, lo_F, at_split)              # t < y: (F - 0)^2
        above = _segment_sq(right - split, 1 - at_split, 1 - F)        # t >= y: (1 - F)^2
        values = (below + above).sum(axis=1)
        values += np.maximum(edges[0] - yt, 0.0) + np.maximum(yt - edges[-1], 0.0)
    return _weighted_mean(values, sample_weight, mask, np.shape(y_true))
