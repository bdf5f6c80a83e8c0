"""Smoothing kernels for NUQ kernel regression, evaluated in log space.

Every kernel is a small object that turns what the neighbour search gives
(squared distances of bandwidth-scaled features, or inner products for the
polynomial kernel) into **log kernel weights**, and knows the constant that
turns local variance over kernel mass into the asymptotic variance of the
Nadaraya--Watson estimate (docs/algorithms.md section 3). NUQ uses that constant
only with ``variance_scale="asymptotic"``; its default (``"effective_count"``) is
``tau^2 = sigma^2 / (S + p_N)`` for every kernel, with no constant.

The kernels are *unnormalised* (``K(0) = 1`` for RBF and Epanechnikov), which is
what the estimator sums. For such a kernel with integral ``Z = int K(u) du``
the normalised kernel is ``K / Z`` and its constant is
``C = int (K/Z)**2 du``. With kernel mass ``S(x) = sum_i K((x - s_i)/h)`` the
density estimate is ``p(x) = S(x) / (N h^d Z)``, so

    tau^2(x) = C sigma^2(x) / (N h^d p(x)) = (C Z) sigma^2(x) / S(x)
             = (int K^2 / int K) * sigma^2(x) / S(x).

``log_variance_constant(d)`` returns ``log(int K^2 / int K)``. docs/algorithms.md
writes the same number as ``C/Z`` with ``Z`` read as the normalising *factor*
``1/int K``; for the RBF kernel it is ``2**(-d/2)``. Per-dimension bandwidths do not enter it:
``h^d`` cancels between ``N h^d p`` and ``S``.

Examples
--------
>>> import numpy as np
>>> from bayesrisk.kernels import get_kernel
>>> rbf = get_kernel("rbf")
>>> rbf.log_weight(np.array([0.0, 2.0]))
array([ 0., -1.])
>>> float(np.exp(rbf.log_variance_constant(2)))
0.5
"""
from __future__ import annotations

import math
from numbers import Real

import numpy as np
from scipy.special import gammaln

__all__ = [
    "Kernel",
    "RBFKernel",
    "EpanechnikovKernel",
    "PolynomialKernel",
    "CallableKernel",
    "get_kernel",
    "KERNELS",
]


class Kernel:
    """Base class of the log-space kernels.

    Subclasses set ``input`` to ``"sq_dist"`` (the kernel is a function of the
    squared distance ``||u||**2`` of bandwidth-scaled features, shape
    (n_queries, n_neighbors)) or ``"inner"`` (a function of the inner product
    ``<x, x_i>`` of unscaled features), and implement :meth:`log_weight`.
    """

    name = "kernel"
    input = "sq_dist"

    def log_weight(self, values):
        """Log kernel weights ``log K`` (``-inf`` where ``K = 0``).

        Parameters
        ----------
        values : ndarray of shape (n_queries, n_neighbors)
            Squared scaled distances (``input == "sq_dist"``, dimensionless) or
            inner products (``input == "inner"``).

        Returns
        -------
        log_k : ndarray of the same shape, float64
        """
        raise NotImplementedError

    def log_normalizer(self, n_features):
        """``log int K(u) du`` over R^d (``nan`` when not integrable)."""
        raise NotImplementedError

    def log_variance_constant(self, n_features):
        """``log(int K^2 / int K)``: ``tau^2 = exp(this) * sigma^2 / S``."""
        raise NotImplementedError

    def __repr__(self):
        return f"{type(self).__name__}()"


class RBFKernel(Kernel):
    """Gaussian kernel ``K(u) = exp(-||u||^2 / 2)`` on scaled features ``u = (x - s)/h``.

    Constants (d dimensions): ``int K = (2 pi)^{d/2}``;
    ``int K^2 = int exp(-||u||^2) = pi^{d/2}``; hence
    ``C = int (K/Z)^2 = pi^{d/2} / (2 pi)^d = (4 pi)^{-d/2}`` and the variance
    constant ``C Z = int K^2 / int K = (pi / 2 pi)^{d/2} = 2^{-d/2}``, whose log is
    ``-(d/2) log 2`` (exactly representable for any d in log space; ``2^{-256}``
    at d = 512 would underflow float32).

    Examples
    --------
    >>> import numpy as np
    >>> RBFKernel().log_weight(np.array([[0.0, 4.0]]))
    array([[ 0., -2.]])
    """

    name = "rbf"

    def log_weight(self, values):
        return -0.5 * np.asarray(values, dtype=np.float64) + 0.0  # no -0.0

    def log_normalizer(self, n_features):
        return 0.5 * n_features * math.log(2.0 * math.pi)

    def log_variance_constant(self, n_features):
        return -0.5 * n_features * math.log(2.0)


class EpanechnikovKernel(Kernel):
    """Epanechnikov kernel ``K(u) = max(0, 1 - ||u||^2)``.

    Constants, with ``V_d = pi^{d/2} / Gamma(d/2 + 1)`` the unit-ball volume and
    the surface ``S_{d-1} = d V_d``: ``int K = S_{d-1} int_0^1 (1 - r^2) r^{d-1} dr
    = S_{d-1} (1/d - 1/(d+2)) = V_d 2/(d+2)``;
    ``int K^2 = S_{d-1} (1/d - 2/(d+2) + 1/(d+4)) = V_d 8/((d+2)(d+4))``. So
    ``C = int (K/Z)^2 = 2 (d+2) / ((d+4) V_d)`` and the variance constant
    ``C Z = int K^2 / int K = 4 / (d + 4)`` (d = 1: ``4/5``, the textbook
    ``C = 3/5`` times ``Z = 4/3``).

    Weights are exactly zero (log ``-inf``) outside the unit ball: far from the
    data the estimator relies on the prior pseudo-count.

    Examples
    --------
    >>> import numpy as np
    >>> np.exp(EpanechnikovKernel().log_weight(np.array([0.0, 0.75, 2.0])))
    array([1.  , 0.25, 0.  ])
    """

    name = "epanechnikov"

    def log_weight(self, values):
        values = np.asarray(values, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.log1p(-np.minimum(values, 1.0))
        return out

    def log_normalizer(self, n_features):
        d = n_features
        log_vd = 0.5 * d * math.log(math.pi) - float(gammaln(0.5 * d + 1.0))
        return log_vd + math.log(2.0 / (d + 2.0))

    def log_variance_constant(self, n_features):
        return math.log(4.0 / (n_features + 4.0))


class PolynomialKernel(Kernel):
    """Polynomial kernel ``K(x, x_i) = (gamma <x, x_i> + coef0)^degree`` (scikit-learn form).

    Evaluated only on the query's nearest neighbours (found in the
    bandwidth-scaled Euclidean metric); ``<x, x_i>`` uses the *unscaled*
    features. With an even integer degree a negative base gives a positive weight, as in
    scikit-learn (``(-1)^2 = 1``); with an odd or non-integer degree negative values are
    clipped to weight 0, because a smoother needs non-negative weights for the local
    variance to be a variance.

    The kernel is not integrable, so ``C`` is undefined; the variance constant
    is **defined as 1** (so ``tau^2 = sigma^2 / (S + p_N)`` under both of NUQ's
    ``variance_scale`` conventions) and ``log_normalizer`` is ``nan``. Its weights
    are not bounded by 1, so ``S`` is not a count of neighbours: model uncertainty
    from this kernel is only meaningful as a ranking (AUSE is scale invariant), as
    in the paper's ablation.

    Parameters
    ----------
    degree : int, default=3
    gamma : float or None, default=None
        ``None`` means ``1 / n_features`` (resolved by the estimator at fit time).
    coef0 : float, default=1.0

    Examples
    --------
    >>> import numpy as np
    >>> PolynomialKernel(degree=2, gamma=1.0, coef0=1.0).log_weight(np.array([1.0]))
    array([1.38629436])
    """

    name = "poly"
    input = "inner"

    def __init__(self, degree=3, gamma=None, coef0=1.0):
        self.degree = degree
        self.gamma = gamma
        self.coef0 = coef0

    def validate(self):
        """Raise a ValueError naming a non-finite or non-positive parameter; return self."""
        _check_finite_real("degree", self.degree, positive=True)
        if self.gamma is not None:
            _check_finite_real("gamma", self.gamma, positive=True, none="None or ")
        _check_finite_real("coef0", self.coef0)
        return self

    def log_weight(self, values):
        gamma = 1.0 if self.gamma is None else self.gamma
        base = gamma * np.asarray(values, dtype=np.float64) + self.coef0
        degree = float(self.degree)
        even = degree.is_integer() and int(degree) % 2 == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            out = degree * np.log(np.abs(base) if even else np.maximum(base, 0.0))
        return out

    def log_normalizer(self, n_features):
        return float("nan")

    def log_variance_constant(self, n_features):
        return 0.0

    def __repr__(self):
        return f"PolynomialKernel(degree={self.degree}, gamma={self.gamma}, coef0={self.coef0})"


class CallableKernel(Kernel):
    """A user function of the squared scaled distance, wrapped as a kernel.

    Parameters
    ----------
    func : callable
        ``func(sq_dist) -> weights`` (``log=False``, non-negative) or log-weights
        (``log=True``), elementwise on an array of shape (n_queries, n_neighbors).
        Prefer ``log=True`` for high-dimensional features: weights computed
        directly underflow long before log-weights do.
    log : bool, default=False
    variance_constant : float, default=1.0
        ``int K^2 / int K`` of the user kernel (see the module docstring); it
        only rescales the model uncertainty.

    Examples
    --------
    >>> import numpy as np
    >>> k = CallableKernel(lambda s: -s, log=True)
    >>> k.log_weight(np.array([1.0]))
    array([-1.])
    """

    name = "callable"

    def __init__(self, func, log=False, variance_constant=1.0):
        self.func = func
        self.log = log
        self.variance_constant = variance_constant

    def log_weight(self, values):
        out = np.asarray(self.func(np.asarray(values, dtype=np.float64)), dtype=np.float64)
        if out.shape != np.shape(values):
            raise ValueError(
                f"kernel callable returned shape {out.shape}, expected {np.shape(values)}"
            )
        if self.log:
            if np.any(np.isnan(out)) or np.any(out == np.inf):
                raise ValueError(
                    "kernel callable returned NaN or +inf log-weights; log-weights must be "
                    "finite or -inf (weight 0)"
                )
            return out
        if np.any(out < 0) or np.any(~np.isfinite(out)):
            raise ValueError("kernel callable returned negative, NaN or infinite weights; "
                             "weights must be finite and >= 0")
        with np.errstate(divide="ignore"):
            return np.log(out)

    def log_normalizer(self, n_features):
        return float("nan")

    def log_variance_constant(self, n_features):
        return math.log(self.variance_constant)

    def __repr__(self):
        return f"CallableKernel({self.func!r}, log={self.log})"


def _check_finite_real(name, value, positive=False, none=""):
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and not value > 0):
        kind = "a positive finite number" if positive else "a finite number"
        raise ValueError(f"{name} must be {none}{kind}, got {value!r}")


KERNELS = {
    "rbf": RBFKernel,
    "gaussian": RBFKernel,
    "epanechnikov": EpanechnikovKernel,
    "poly": PolynomialKernel,
    "polynomial": PolynomialKernel,
}


def get_kernel(kernel, *, degree=3, gamma=None, coef0=1.0):
    """Return a :class:`Kernel` from a name, a Kernel instance or a callable.

    Parameters
    ----------
    kernel : {"rbf", "gaussian", "epanechnikov", "poly", "polynomial"}, Kernel or callable
        A callable is wrapped in :class:`CallableKernel` (weights of the squared
        scaled distance).
    degree, gamma, coef0 : used by the polynomial kernel only.

    Returns
    -------
    Kernel

    Examples
    --------
    >>> get_kernel("poly", degree=2, gamma=0.5)
    PolynomialKernel(degree=2, gamma=0.5, coef0=1.0)
    """
    if isinstance(kernel, Kernel):
        return kernel.validate() if isinstance(kernel, PolynomialKernel) else kernel
    if isinstance(kernel, str):
        key = kernel.lower()
        if key not in KERNELS:
            raise ValueError(
                f"kernel={kernel!r} is not a known kernel; expected one of "
                f"{sorted(KERNELS)}, a Kernel instance or a callable"
            )
        cls = KERNELS[key]
        if cls is PolynomialKernel:
            return cls(degree=degree, gamma=gamma, coef0=coef0).validate()
        return cls()
    if callable(kernel):
        return CallableKernel(kernel)
    raise TypeError(
        f"kernel must be a string, a Kernel instance or a callable, got {type(kernel).__name__}"
    )
