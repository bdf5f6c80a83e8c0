"""Proper scores of a predictive distribution: Gaussian or binned (PMF) NLL and CRPS."""
from __future__ import annotations

import numpy as np

from .._validation import prepare_arrays
from .point import _weighted_mean


def _prepare_predictive(y_true, y_pred, y_std, mask, name):
    """Flat valid targets and either ``("pmf", pmf (n, K), edges (K + 1,))`` or
    ``("gaussian", mean (n,), std (n,))`` for the proper scores."""
    from ..distribution import BinnedDistribution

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
