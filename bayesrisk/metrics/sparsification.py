"""Sparsification curves and AUSE (area under the sparsification error).

Sparsification: for ``f = 0, 0.01, ..., 0.99`` remove the ``floor(f * n)`` pixels with the
highest uncertainty and record the mean error of the rest; the oracle removes the pixels with
the highest error. Both curves are divided by the image's mean error (its EPE) so that they
start at 1. AUSE = trapezoid integral over ``f`` of ``curve - oracle``, computed per image
(``groups``) and averaged with weights equal to the images' valid-pixel counts. Ties in the
uncertainty are resolved in expectation (see :mod:`bayesrisk.metrics`).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validation import (
    prepare_arrays,
    select_valid,
)
from .point import ERRORS, pointwise_errors


_REDUCTIONS = ("pixel_weighted", "mean", "none")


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
