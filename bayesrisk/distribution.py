"""The predicted distribution over bins as a numpy object: :class:`BinnedDistribution`.

A model with ``K`` outputs per sample (per pixel) defines the PMF ``p = softmax(eta)``
over bins ``B_k = (t_{k-1}, t_k]`` (see :mod:`bayesrisk.bins`). Conventions follow
docs/algorithms.md section 2, which corrects the paper's printed equations:

- prediction ``y_hat = sum_k p_k c_k`` with bin **centres** ``c_k``;
- data uncertainty ``U_d = sum_k p_k (c_k - y_hat)**2`` (a variance, target units
  squared; the paper's formula has a spurious ``1/K`` and a missing square);
  optionally ``+ sum_k p_k w_k**2 / 12``, the within-bin variance;
- central interval at level ``c``: ``k_lo = min{k : F_k >= (1-c)/2}``,
  ``k_hi = min{k : F_k >= (1+c)/2}``, interval ``[t_{k_lo-1}, t_{k_hi}]`` (bin edges,
  conservative). An interpolated interval is also offered.

For the continuous operations (:meth:`BinnedDistribution.cdf`,
:meth:`BinnedDistribution.ppf`, interpolated intervals) the PMF is read as a
piecewise-uniform density: mass ``p_k`` spread evenly over bin ``k``. Its CDF is
piecewise linear and equals ``F_k`` at edge ``t_k``; its mean is ``y_hat`` and its
variance is ``var(within_bin=True)``.

:class:`BinnedDistribution` is the numpy object returned by estimators; the same statistics
on torch logits (training losses, stereo cost volumes) are the functions of :mod:`bayesrisk.pmf`.

Point estimates other than the mean (:meth:`BinnedDistribution.point`): the mean is the Bayes
estimate under the squared loss; under the absolute loss it is the median
(:func:`pmf_median`), and under a tolerance loss ``1{|y - y_hat| > t}`` (stereo's D1) a point
of the densest window, approximated by the mean of the bins within ``radius`` bins of the most
probable one (:func:`pmf_mode_mean`). On a bimodal PMF (a stereo pixel on a depth edge) the
mean lies between the modes, where the true value never is; the other two stay on a mode.
:meth:`BinnedDistribution.risk` is the expected squared error of the point, its data uncertainty
(torch: :func:`bayesrisk.pmf.pmf_point_estimate`).
"""
from __future__ import annotations

import numpy as np
from scipy.special import entr, softmax

from ._validation import check_confidence_level
from .bins import check_bin_edges

__all__ = ["BinnedDistribution", "POINT_ESTIMATES"]

#: Point estimates of a PMF (:meth:`BinnedDistribution.point`, :func:`bayesrisk.pmf.pmf_point_estimate`).
POINT_ESTIMATES = ("mean", "median", "mode")


def _check_radius(radius):
    """``radius`` of a mode window: an int >= 0 (bins), not a bool."""
    if isinstance(radius, (bool, np.bool_)) or not isinstance(radius, (int, np.integer)) or radius < 0:
        raise ValueError(f"radius must be an int >= 0 (bins), got {radius!r}")


class BinnedDistribution:
    """A discrete distribution over bins, one per sample (or pixel).

    Parameters
    ----------
    pmf : array-like of shape (..., K)
        Probabilities over the ``K`` bins, non-negative and summing to 1 on the last
        axis (to within ``1e-6``; they are renormalised exactly). The leading axes are
        the batch shape (``(n_samples,)``, ``(H, W)``, ...).
    edges : array-like of shape (K + 1,)
        Strictly increasing bin edges, target units.

    Attributes
    ----------
    pmf : ndarray of shape (..., K), float64
    edges : ndarray of shape (K + 1,), float64
    centers, widths : ndarray of shape (K,), float64
    n_bins : int
    shape : tuple
        The batch shape ``pmf.shape[:-1]``.

    Notes
    -----
    Continuous operations (``cdf``, ``ppf``, ``interval(interpolate=True)``) treat
    the PMF as a piecewise-uniform density over the bins.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.distribution import BinnedDistribution
    >>> d = BinnedDistribution([[0.25, 0.5, 0.25]], edges=[0.0, 1.0, 2.0, 3.0])
    >>> d.mean()
    array([1.5])
    >>> d.var()
    array([0.5])
    >>> d.interval(0.5)
    (array([0.]), array([2.]))
    >>> d.interval(0.5, interpolate=True)
    (array([1.]), array([2.]))
    """

    def __init__(self, pmf, edges):
        edges = check_bin_edges(edges)
        pmf = np.asarray(pmf, dtype=np.float64)
        n_bins = edges.shape[0] - 1
        if pmf.ndim < 1 or pmf.shape[-1] != n_bins:
            raise ValueError(
                f"pmf must have the bins on its last axis with K = len(edges) - 1 = {n_bins} "
                f"entries, got pmf of shape {pmf.shape}"
            )
        if not np.all(np.isfinite(pmf)):
            raise ValueError("pmf must be finite (no NaN or inf)")
        if np.any(pmf < 0):
            raise ValueError(f"pmf must be non-negative, got a minimum of {pmf.min()!r}")
        total = pmf.sum(axis=-1, keepdims=True)
        if pmf.size and not np.allclose(total, 1.0, rtol=0.0, atol=1e-6):
            worst = float(np.max(np.abs(total - 1.0)))
            raise ValueError(
                f"pmf must sum to 1 over the last axis (largest deviation {worst:.3g}); "
                "use BinnedDistribution.from_logits for unnormalised scores"
            )
        self._pmf = pmf / total if pmf.size else pmf
        self._edges = edges

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_logits(cls, logits, edges):
        """Build from unnormalised log-probabilities with a stable softmax.

        Parameters
        ----------
        logits : array-like of shape (..., K)
            Logits over the bins (last axis); finite.
        edges : array-like of shape (K + 1,)
            Bin edges, target units.

        Returns
        -------
        BinnedDistribution

        Examples
        --------
        >>> d = BinnedDistribution.from_logits([[1e4, 0.0]], [0.0, 1.0, 2.0])
        >>> d.pmf
        array([[1., 0.]])
        """
        logits = np.asarray(logits, dtype=np.float64)
        if not np.all(np.isfinite(logits)):
            raise ValueError("logits must be finite (no NaN or inf)")
        if logits.ndim < 1:
            raise ValueError(f"logits must have at least 1 dimension, got shape {logits.shape}")
        return cls(softmax(logits, axis=-1), edges)

    # ------------------------------------------------------------------ properties
    @property
    def pmf(self):
        """Probabilities, ndarray of shape (..., K)."""
        return self._pmf

    @property
    def edges(self):
        """Bin edges, ndarray of shape (K + 1,), target units."""
        return self._edges

    @property
    def centers(self):
        """Bin centres, ndarray of shape (K,), target units."""
        return 0.5 * (self._edges[:-1] + self._edges[1:])

    @property
    def widths(self):
        """Bin widths, ndarray of shape (K,), target units."""
        return np.diff(self._edges)

    @property
    def n_bins(self):
        """Number of bins ``K``."""
        return self._edges.shape[0] - 1

    @property
    def shape(self):
        """Batch shape ``pmf.shape[:-1]``."""
        return self._pmf.shape[:-1]

    def __repr__(self):
        return (
            f"BinnedDistribution(shape={self.shape}, n_bins={self.n_bins}, "
            f"range=[{self._edges[0]:g}, {self._edges[-1]:g}])"
        )

    def _cumulative(self):
        """CDF at the upper edges, shape (..., K), with ``F_K = 1`` exactly."""
        F = np.cumsum(self._pmf, axis=-1)
        F[..., -1] = 1.0
        return F

    # ------------------------------------------------------------------ statistics
    def mean(self):
        """Expected value ``sum_k p_k c_k``.

        Returns
        -------
        ndarray of shape (...), target units.
        """
        return self._pmf @ self.centers

    def var(self, within_bin=False):
        """Variance ``sum_k p_k (c_k - mean)**2`` (the data uncertainty ``U_d``).

        Parameters
        ----------
        within_bin : bool, default=False
            Add ``sum_k p_k w_k**2 / 12``, the variance of a uniform density inside each
            bin (then the result is the variance of the piecewise-uniform density).

        Returns
        -------
        ndarray of shape (...), target units squared, >= 0.
        """
        return self.risk(self.mean(), within_bin=within_bin)

    def std(self, within_bin=False):
        """Standard deviation ``sqrt(var(within_bin))``, target units, shape (...)."""
        return np.sqrt(self.var(within_bin=within_bin))

    def median(self):
        """Median of the piecewise-uniform density: ``ppf(0.5)``, where its CDF crosses 1/2.

        The Bayes estimate under the absolute loss. The bins are the real ones
        (``edges``); :func:`pmf_median`, which sees only the centres, rebuilds them from the
        midpoints between centres and agrees with this for uniform bins.

        Returns
        -------
        ndarray of shape (...), target units.

        Examples
        --------
        >>> d = BinnedDistribution([[0.25, 0.5, 0.25], [0.5, 0.0, 0.5]], edges=[0.0, 1.0, 2.0, 3.0])
        >>> d.median()
        array([1.5, 1. ])
        """
        return self.ppf(0.5)

    def mode_mean(self, radius=4):
        """Mean over the bins within ``radius`` bins of the most probable bin, renormalised.

        With ``k* = argmax_k p_k`` (the first one on ties), ``sum_{|k-k*|<=r} p_k c_k /
        sum_{|k-k*|<=r} p_k``: a point on the PMF's main mode (approximately the Bayes estimate
        under a tolerance loss), as :func:`pmf_mode_mean`. The window is cut at the ends of
        the bins.

        Parameters
        ----------
        radius : int >= 0, default=4
            Half-width of the window, in bins (0: the centre of the most probable bin).

        Returns
        -------
        ndarray of shape (...), target units.

        Examples
        --------
        >>> d = BinnedDistribution([[0.3, 0.05, 0.0, 0.05, 0.6]], edges=np.arange(6.0) - 0.5)
        >>> d.mean(), d.mode_mean(radius=0), d.mode_mean(radius=1).round(3)
        (array([2.6]), array([4.]), array([3.923]))
        """
        _check_radius(radius)
        r = min(int(radius), self.n_bins - 1)  # a wider window holds the same bins
        top = np.argmax(self._pmf, axis=-1)[..., None]
        idx = top + np.arange(-r, r + 1)
        inside = (idx >= 0) & (idx < self.n_bins)
        idx = np.clip(idx, 0, self.n_bins - 1)
        weights = np.where(inside, np.take_along_axis(self._pmf, idx, axis=-1), 0.0)
        return np.einsum("...k,...k->...", weights, self.centers[idx]) / weights.sum(axis=-1)

    def point(self, estimate="mean", radius=4):
        """A point estimate of the distribution (see :func:`pmf_point_estimate`).

        Parameters
        ----------
        estimate : {"mean", "median", "mode"}, default="mean"
            "mean": :meth:`mean` (Bayes estimate under the squared loss); "median":
            :meth:`median` (absolute loss); "mode": :meth:`mode_mean` with ``radius``
            (tolerance loss).
        radius : int >= 0, default=4
            Window half-width in bins for "mode" (ignored otherwise).

        Returns
        -------
        ndarray of shape (...), target units. Its data uncertainty is :meth:`risk` of it.

        Examples
        --------
        >>> d = BinnedDistribution([[0.5, 0.0, 0.0, 0.5]], edges=[0.0, 1.0, 2.0, 3.0, 4.0])
        >>> [float(d.point(e, radius=0)[0]) for e in ("mean", "median", "mode")]
        [2.0, 1.0, 0.5]
        """
        if estimate not in POINT_ESTIMATES:
            raise ValueError(f"estimate must be one of {POINT_ESTIMATES}, got {estimate!r}")
        if estimate == "mean":
            return self.mean()
        if estimate == "median":
            return self.median()
        return self.mode_mean(radius)

    def risk(self, point, within_bin=False):
        """Expected squared error of ``point``: ``sum_k p_k (c_k - point)**2``.

        The data uncertainty of a point other than the mean (docs/algorithms.md section 2,
        "Other point estimates"): it equals ``var() + (mean() - point)**2 >= var()``, and
        ``risk(mean())`` is :meth:`var`.

        Parameters
        ----------
        point : array-like, broadcastable to the batch shape ``(...)``
            Target units.
        within_bin : bool, default=False
            Add ``sum_k p_k w_k**2 / 12``, as in :meth:`var` (then the result is the expected
            squared error under the piecewise-uniform density).

        Returns
        -------
        ndarray of the broadcast shape, target units squared, >= 0.

        Examples
        --------
        >>> d = BinnedDistribution([[0.5, 0.0, 0.0, 0.5]], edges=[0.0, 1.0, 2.0, 3.0, 4.0])
        >>> d.var(), d.risk(d.point("mode", radius=0))
        (array([2.25]), array([4.5]))
        """
        point = np.asarray(point, dtype=np.float64)
        dev = self.centers - point[..., None]
        out = np.einsum("...k,...k->...", self._pmf, dev * dev)
        if within_bin:
            out = out + self._pmf @ (self.widths**2 / 12.0)
        return out

    def entropy(self):
        """Shannon entropy of the PMF, ``-sum_k p_k log p_k`` (nats, ``0 log 0 = 0``).

        This is the discrete entropy over bins (not a differential entropy), shape (...).
        """
        return entr(self._pmf).sum(axis=-1)

    def confidence(self):
        """Largest bin probability ``max_k p_k``, shape (...). Its negative is the
        "conf" data-uncertainty baseline."""
        return self._pmf.max(axis=-1)

    # ------------------------------------------------------------------ cdf / quantiles
    def cdf(self, y):
        """CDF of the piecewise-uniform density at ``y``.

        Parameters
        ----------
        y : array-like, broadcastable to the batch shape ``(...)``
            Target units. Values below ``edges[0]`` give 0, above ``edges[-1]`` give 1.

        Returns
        -------
        ndarray of the broadcast shape, in [0, 1]. Equals ``F_k = sum_{j<=k} p_j`` at
        ``y = t_k``.
        """
        y = np.asarray(y, dtype=np.float64)
        frac = np.clip((y[..., None] - self._edges[:-1]) / self.widths, 0.0, 1.0)
        out = np.clip(np.einsum("...k,...k->...", self._pmf, frac), 0.0, 1.0)
        return np.where(y >= self._edges[-1], 1.0, out)

    def ppf(self, q):
        """Quantile function (inverse of :meth:`cdf`), linear inside each bin.

        Parameters
        ----------
        q : array-like, broadcastable to the batch shape ``(...)``
            Probabilities in [0, 1].

        Returns
        -------
        ndarray of the broadcast shape, target units, in ``[edges[0], edges[-1]]``.
        ``ppf(q) = inf{y : cdf(y) >= q}`` (for ``q = 0``, ``edges[0]``).
        """
        q = np.asarray(q, dtype=np.float64)
        if np.any(~np.isfinite(q)) or np.any((q < 0) | (q > 1)):
            raise ValueError("q must contain probabilities in [0, 1]")
        F = self._cumulative()
        qb = q[..., None]
        F, qb = np.broadcast_arrays(F, qb)
        # j = index of the bin where the CDF reaches q: F_{j-1} < q <= F_j
        j = np.minimum(np.sum(F[..., :-1] < qb[..., :-1], axis=-1), self.n_bins - 1)
        pmf = np.broadcast_to(self._pmf, F.shape)
        p_j = np.take_along_axis(pmf, j[..., None], axis=-1)[..., 0]
        F_j = np.take_along_axis(F, j[..., None], axis=-1)[..., 0]
        q = qb[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(p_j > 0, (q - (F_j - p_j)) / p_j, 0.0)
        frac = np.clip(frac, 0.0, 1.0)
        return self._edges[j] + frac * self.widths[j]

    def interval(self, confidence_level=0.95, interpolate=False):
        """Central interval holding ``confidence_level`` of the mass.

        Parameters
        ----------
        confidence_level : float or array-like of floats in (0, 1), default=0.95
            Nominal coverage ``c``, or several (MAPIE-style).
        interpolate : bool, default=False
            ``False``: the paper's edge interval ``[t_{k_lo-1}, t_{k_hi}]`` with
            ``k_lo = min{k : F_k >= (1-c)/2}``, ``k_hi = min{k : F_k >= (1+c)/2}``
            (conservative: it contains the interpolated one). ``True``:
            ``[ppf((1-c)/2), ppf((1+c)/2)]`` of the piecewise-uniform density.

        Returns
        -------
        lo, hi : ndarray of shape (...), or (..., n_levels) for a list of levels
            Interval bounds, target units, ``lo <= hi``.
        """
        levels = check_confidence_level(confidence_level)
        if np.ndim(levels) == 1:
            parts = [self.interval(float(c), interpolate=interpolate) for c in levels]
            return (np.stack([p[0] for p in parts], axis=-1),
                    np.stack([p[1] for p in parts], axis=-1))
        c = levels
        a, b = (1.0 - c) / 2.0, (1.0 + c) / 2.0
        if interpolate:
            return self.ppf(a), self.ppf(b)
        F = self._cumulative()[..., :-1]
        lo_idx = np.sum(F < a, axis=-1)
        hi_idx = np.sum(F < b, axis=-1) + 1
        return self._edges[lo_idx], self._edges[hi_idx]


    def widened_interval(self, noise_var, confidence_level=0.95, interpolate=False):
        """Central interval of ``Y + E``: ``Y`` from this distribution, ``E ~ N(0, noise_var)``.

        The model uncertainty ``tau^2`` of NUQ widens the data distribution this way in
        :meth:`bayesrisk.meta.BayesRiskRegressor.predict_interval`: the piecewise-uniform
        density (uniform inside each bin) is convolved with a Gaussian of variance
        ``noise_var``, whose CDF is exact in closed form,

        ``G(x) = sum_k p_k tau / w_k [psi((x - t_{k-1}) / tau) - psi((x - t_k) / tau)]``,
        ``psi(z) = z Phi(z) + phi(z)``,

        and its ``(1-c)/2`` and ``(1+c)/2`` quantiles are found by bisection (to ~1e-12 of
        the range). The variance of ``Y + E`` is ``var(within_bin=True) + noise_var``.
        With ``interpolate=False`` a bound that falls inside the bin range is rounded
        outwards to a bin edge, as in :meth:`interval` (a bound beyond the range, where
        only the Gaussian tail reaches, is kept as it is); rows with ``noise_var == 0``
        get exactly :meth:`interval`, rows with ``noise_var = inf`` get ``(-inf, inf)``.

        Parameters
        ----------
        noise_var : array-like broadcastable to the batch shape, >= 0
            Variance of the added Gaussian, target units squared.
        confidence_level : float or array-like of floats in (0, 1), default=0.95
        interpolate : bool, default=False

        Returns
        -------
        lo, hi : ndarray of shape (...), or (..., n_levels) for a list of levels
        """
        from scipy.special import ndtr

        levels = check_confidence_level(confidence_level)
        if np.ndim(levels) == 1:
            parts = [self.widened_interval(noise_var, float(c), interpolate) for c in levels]
            return (np.stack([p[0] for p in parts], axis=-1),
                    np.stack([p[1] for p in parts], axis=-1))
        var = np.broadcast_to(np.asarray(noise_var, dtype=np.float64), self.shape)
        if np.any(np.isnan(var)) or np.any(var < 0):
            raise ValueError("noise_var must be >= 0 (NaN given or negative)")
        base_lo, base_hi = self.interval(levels, interpolate=interpolate)
        lo, hi = np.array(base_lo, dtype=np.float64), np.array(base_hi, dtype=np.float64)
        rows = np.flatnonzero((var > 0).ravel())
        if rows.size == 0:
            return lo, hi
        edges, widths = self._edges, self.widths
        pmf = self._pmf.reshape(-1, self.n_bins)
        tau = np.sqrt(var.ravel())
        probs = np.array([(1.0 - levels) / 2.0, (1.0 + levels) / 2.0])
        out = np.empty((rows.size, 2))
        for s in range(0, rows.size, 2048):
            r = rows[s:s + 2048]
            t = tau[r][:, None, None]  # (b, 1, 1)
            finite = np.isfinite(t[:, 0, 0])
            t = np.where(np.isfinite(t), t, 1.0)
            p = pmf[r][:, None, :]  # (b, 1, K)

            def cdf(x):  # x: (b, 2)
                z1 = (x[:, :, None] - edges[:-1]) / t
                z2 = (x[:, :, None] - edges[1:]) / t
                psi = (z1 * ndtr(z1) + np.exp(-0.5 * z1 * z1) / np.sqrt(2 * np.pi)
                       - z2 * ndtr(z2) - np.exp(-0.5 * z2 * z2) / np.sqrt(2 * np.pi))
                return np.einsum("bjk,bjk->bj", np.broadcast_to(p, psi.shape), psi * t / widths)

            a = np.broadcast_to(edges[0] - 40.0 * t[:, :, 0], (len(r), 2)).copy()
            b = np.broadcast_to(edges[-1] + 40.0 * t[:, :, 0], (len(r), 2)).copy()
            for _ in range(64):
                mid = 0.5 * (a + b)
                below = cdf(mid) < probs
                a = np.where(below, mid, a)
                b = np.where(below, b, mid)
            q = 0.5 * (a + b)
            if not interpolate:
                inside = (q > edges[0]) & (q < edges[-1])
                k_lo = np.clip(np.searchsorted(edges, q[:, 0], side="right") - 1, 0, self.n_bins)
                k_hi = np.clip(np.searchsorted(edges, q[:, 1], side="left"), 0, self.n_bins)
                q[:, 0] = np.where(inside[:, 0], edges[k_lo], q[:, 0])
                q[:, 1] = np.where(inside[:, 1], edges[k_hi], q[:, 1])
            q[~finite] = (-np.inf, np.inf)
            out[s:s + len(r)] = q
        lo.reshape(-1)[rows] = out[:, 0]
        hi.reshape(-1)[rows] = out[:, 1]
        return lo, hi
