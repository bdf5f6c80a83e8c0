"""The Bayes-risk decomposition of predictive uncertainty, as one result object.

Every estimator in bayesrisk that reports uncertainty returns an
:class:`UncertaintyDecomposition`. Units: ``mean`` is in target units; ``data``,
``model`` and ``total`` are *variances* (target units squared); ``model_bound`` is
the paper's half-Gaussian bound ``U_m = 2 * sqrt(2/pi) * tau`` in target units.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["UncertaintyDecomposition", "HALF_GAUSSIAN_FACTOR", "gaussian_interval"]

#: U_m = HALF_GAUSSIAN_FACTOR * tau, tau = sqrt(model variance)  (docs/algorithms.md section 3)
HALF_GAUSSIAN_FACTOR = 2.0 * np.sqrt(2.0 / np.pi)


def gaussian_interval(mean, std, confidence_level=0.95):
    """Gaussian central interval ``mean -+ z_c std``, ``z_c = Phi^{-1}((1 + c) / 2)``.

    The one Gaussian interval of the library (estimators, scorers, stereo calibration).

    Parameters
    ----------
    mean, std : array-like of the same shape (or broadcastable), or floats
        Centre (target units) and standard deviation (target units, ``>= 0``).
    confidence_level : float or array-like of floats in (0, 1), default=0.95
        One level, or several (see :func:`bayesrisk._validation.check_confidence_level`).

    Returns
    -------
    lo, hi : ndarrays shaped like ``mean`` for one level; with a trailing axis of length
        ``n_levels`` for a list of levels.

    Examples
    --------
    >>> lo, hi = gaussian_interval(0.0, 1.0, 0.95)
    >>> round(float(hi), 4)
    1.96
    """
    from scipy.stats import norm

    from ._validation import check_confidence_level

    levels = check_confidence_level(confidence_level)
    z = norm.ppf(0.5 + np.asarray(levels) / 2.0)
    mean, std = np.asarray(mean), np.asarray(std)
    if np.ndim(z) == 0:
        return mean - z * std, mean + z * std
    half = std[..., None] * z
    return mean[..., None] - half, mean[..., None] + half


@dataclass(frozen=True)
class UncertaintyDecomposition:
    """Prediction and its uncertainty split into data and model parts.

    Attributes
    ----------
    mean : ndarray of shape (n_samples,) or image shape
        Point prediction, target units.
    data : ndarray or None
        Data (aleatoric) uncertainty as a variance, units squared. ``None`` when the
        estimator that produced the result has no data-uncertainty estimate.
    model : ndarray or None
        Model (epistemic) uncertainty as a variance ``tau**2``, units squared.
        ``None`` when unavailable.
    """

    mean: np.ndarray
    data: np.ndarray | None = None
    model: np.ndarray | None = None

    @property
    def model_bound(self) -> np.ndarray | None:
        """The paper's model uncertainty ``U_m = 2 sqrt(2/pi) tau`` (target units)."""
        if self.model is None:
            return None
        return HALF_GAUSSIAN_FACTOR * np.sqrt(self.model)

    @property
    def total(self) -> np.ndarray | None:
        """Total uncertainty as a variance: ``data + model`` (units squared).

        This is the squared-loss Bayes risk ``U_t = U_d + tau**2``. Missing parts count
        as zero; ``None`` only if both are missing.
        """
        if self.data is None and self.model is None:
            return None
        if self.data is None:
            return self.model
        if self.model is None:
            return self.data
        return self.data + self.model

    @property
    def total_paper(self) -> np.ndarray | None:
        """The paper's literal sum ``U_d + U_m`` (mixes px**2 and px; for ranking only)."""
        if self.data is None or self.model is None:
            return None
        return self.data + self.model_bound

    @property
    def std(self) -> np.ndarray | None:
        """Standard deviation of the total: ``sqrt(total)`` (target units)."""
        total = self.total
        return None if total is None else np.sqrt(total)

    def interval(self, confidence_level=0.95):
        """Gaussian central interval ``mean -+ z_c sqrt(total)``, ``z_c = Phi^{-1}((1+c)/2)``.

        Parameters
        ----------
        confidence_level : float or array-like of floats in (0, 1), default=0.95

        Returns
        -------
        lo, hi : ndarrays shaped like ``mean`` for one level; with a trailing axis of
            length ``n_levels`` for a list of levels (see :mod:`bayesrisk._validation`).
        """
        return gaussian_interval(self.mean, self.get("std"), confidence_level)

    def get(self, kind: str) -> np.ndarray:
        """Return one component by name: 'data', 'model', 'model_bound', 'total',
        'total_paper' or 'std'. Raises ValueError when it is unavailable."""
        allowed = ("data", "model", "model_bound", "total", "total_paper", "std")
        if kind not in allowed:
            raise ValueError(f"unknown uncertainty kind {kind!r}; expected one of {allowed}")
        value = getattr(self, kind)
        if value is None:
            raise ValueError(
                f"this estimator provides no {kind!r} uncertainty "
                f"(data={'yes' if self.data is not None else 'no'}, "
                f"model={'yes' if self.model is not None else 'no'})"
            )
        return value

    def as_dict(self) -> dict:
        """All available components as a dict of arrays (missing ones omitted)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in ("model_bound", "total", "total_paper"):
            out[name] = getattr(self, name)
        return {k: v for k, v in out.items() if v is not None}
