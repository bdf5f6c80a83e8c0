"""NUQ: Nadaraya--Watson kernel regression with its Bayes-risk uncertainty.

Implements docs/algorithms.md section 3. For a query ``x`` with its ``k`` nearest
training points (bandwidth-scaled Euclidean metric), sample weights ``v_j``
(1 by default) and log kernel weights ``l_j = log v_j + log K((x - s_j)/h)``, and a
prior pseudo-count ``p_N`` placed at the (weighted) global target mean ``ybar`` with
the global target variance ``v``:

- kernel mass ``S = sum_j exp(l_j)``
- mean ``g(x) = (sum_j w_j y_j + p_N ybar) / (S + p_N)``
- local variance ``sigma^2(x) = (sum_j w_j (y_j - g)^2 + p_N (v + (ybar - g)^2)) / (S + p_N)``
- model variance ``tau^2(x) = c sigma^2(x) / (S + p_N)`` with ``c = 1`` by default
  (``variance_scale="effective_count"``: the variance of a mean over ``S`` effective
  neighbours, the NUQ reference code's convention) or the kernel's asymptotic constant
  ``c = int K^2 / int K`` (``variance_scale="asymptotic"``; ``2^{-d/2}`` for the RBF
  kernel, see :mod:`bayesrisk.kernels`).

All sums are taken after shifting by ``max(max_j l_j, log p_N)`` (the
logsumexp trick), and ``tau^2`` is assembled as ``exp(log c + log sigma^2 -
log(S + p_N))``, so 512-dimensional features and bandwidths from 1e-3 to 1e3
give finite outputs. Far from the data ``S -> 0``: the prediction tends to
``ybar``, ``sigma^2`` to ``v`` and ``tau^2`` to its bounded maximum
``c v / p_N``.

It stays one module (over 700 lines): it is the one estimator. The neighbour search is in
:mod:`bayesrisk.neighbors`, the joblib hooks in :mod:`bayesrisk.scale.backends`, the kernels in
:mod:`bayesrisk.kernels`; what remains (bandwidth rules, the log-space moments, the truncation
diagnostic, chunked prediction) works on the estimator's fitted state.
"""
from __future__ import annotations

import math
import warnings
from numbers import Integral, Real

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import _check_sample_weight, check_is_fitted, validate_data

from ._validation import (
    Checked,
    Constraint,
    Interval,
    StrOptions,
    check_confidence_level,
    check_device,
    validate_params,
)
from .decomposition import UncertaintyDecomposition
from .kernels import KERNELS, Kernel, get_kernel
from .neighbors import FaissNeighbors, TorchBruteForce, TorchIVF, make_neighbors
from .neighbors.factory import _ALGORITHMS
from .scale.backends import ArraySizeMixin, custom_backend_active, map_chunks

__all__ = ["KNN_RULE_RATIO", "TRUNCATION_WARN_THRESHOLD", "NUQKernelRegressor",
           "TruncationWarning"]

#: fit warns when the median ``K(k-th neighbour) / K(nearest)`` exceeds this
TRUNCATION_WARN_THRESHOLD = 0.05
_N_DIAGNOSTIC = 256
#: largest |x/h| accepted at fit: squared distances of d <= 1e6 features stay below 1e306
_MAX_SCALED = 1e150


class TruncationWarning(UserWarning):
    """The k-th neighbour still carries non-negligible kernel weight."""


def _kernel_moments(log_w, y_nb, log_prior, y_mean, y_var, log_c):
    """Mean, local variance, model variance and log mass from log weights (float64).

    Parameters
    ----------
    log_w : ndarray (n, k), log kernel weights (may be -inf)
    y_nb : ndarray (n, k), neighbours' targets
    log_prior : float, log of the pseudo-count (-inf for none)
    y_mean, y_var : float, global target mean and variance
    log_c : float, log variance constant of the kernel

    Returns
    -------
    mean, var, tau2, log_mass : ndarrays (n,)
    """
    shift = np.maximum(log_w.max(axis=1), log_prior)
    empty = ~np.isfinite(shift)  # zero kernel mass and no prior
    shift = np.where(empty, 0.0, shift)
    w = np.exp(log_w - shift[:, None])
    wp = np.exp(log_prior - shift)
    mass = w.sum(axis=1) + wp
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = ((w * y_nb).sum(axis=1) + wp * y_mean) / mass
        mean = np.where(empty, y_mean, mean)
        dev2 = (y_nb - mean[:, None]) ** 2
        var = ((w * dev2).sum(axis=1) + wp * (y_var + (y_mean - mean) ** 2)) / mass
        var = np.where(empty, y_var, var)
        log_mass = np.where(empty, -np.inf, shift + np.log(mass))
        tau2 = np.where(var > 0, np.exp(log_c + np.log(var) - log_mass), 0.0)
    return mean, var, tau2, log_mass


def _is_approximate(backend):
    """Whether a neighbour backend returns approximate neighbour sets (IVF, HNSW)."""
    return isinstance(backend, TorchIVF) or (isinstance(backend, FaissNeighbors) and backend.index != "flat")


def _predict_chunk(est, Xc):
    """Module-level task (picklable for process and cluster joblib backends)."""
    return est._chunk(Xc)


def _use_joblib_over_chunks(est, n_chunks):
    """Whether :meth:`NUQKernelRegressor._compute` dispatches its chunks through joblib.

    The torch and faiss searches thread inside each chunk, so their chunks go through joblib only
    when a process or cluster backend has been chosen with ``joblib.parallel_config(backend=...)``
    (:func:`bayesrisk.scale.backends.custom_backend_active`); the other searches use joblib
    (threads by default) whenever ``n_jobs`` asks for more than one worker.
    """
    if n_chunks <= 1:
        return False
    if custom_backend_active():
        return True
    if isinstance(est.neighbors_, (TorchBruteForce, TorchIVF, FaissNeighbors)):
        return False  # these parallelise inside each chunk
    return est.n_jobs is not None and est.n_jobs != 1


_VARIANCE_SCALES = ("effective_count", "asymptotic")
_BANDWIDTH_RULES = ("knn", "scott", "silverman")
#: the "knn" rule sets the median relative weight of the k-th neighbour to this value
KNN_RULE_RATIO = 0.03


class NUQKernelRegressor(ArraySizeMixin, RegressorMixin, BaseEstimator):
    """Kernel (Nadaraya--Watson) regression on the k nearest neighbours, with
    data and model uncertainty (NUQ, docs/algorithms.md section 3).

    The prediction is the kernel-weighted mean of the neighbours' targets; the
    data uncertainty is the kernel-weighted local variance ``sigma^2``; the model
    uncertainty is the variance of that kernel mean, ``tau^2 = sigma^2 / (S + p_N)``
    with ``S`` the kernel mass (the number of effective neighbours) and ``p_N`` the
    prior pseudo-count. Both are variances in target units squared; the paper's
    ``U_m = 2 sqrt(2/pi) tau`` is ``predict_uncertainty(X).model_bound``.

    Parameters
    ----------
    kernel : {"rbf", "epanechnikov", "poly"}, Kernel or callable, default="rbf"
        Kernel of the bandwidth-scaled difference ``u = (x - s)/h``: RBF
        ``exp(-||u||^2/2)``, Epanechnikov ``max(0, 1 - ||u||^2)``; "poly" is
        scikit-learn's ``(gamma <x, s> + coef0)^degree`` on unscaled features,
        evaluated on the neighbours only (its asymptotic constant is defined as 1).
        A callable maps squared scaled distances to non-negative finite weights.
    bandwidth : {"knn", "scott", "silverman"}, float or array-like of shape \
            (n_features,), default="knn"
        Kernel bandwidth ``h`` in feature units, one for all or one per feature. The
        rules give ``h_j = std_j * c`` (constant features: ``std_j = 1``):

        - "knn" (default): ``c`` is the factor at which the ``n_neighbors``-th
          neighbour's median kernel weight, relative to the nearest one, is
          ``KNN_RULE_RATIO`` (3 %), measured on (up to 256) training points in
          standardised features: the widest bandwidth that the truncation to
          ``n_neighbors`` tolerates (the truncation warning fires above 5 %). It adapts
          to ``N``, ``d`` and the spacing of the data. Chosen by
          ``benchmarks/nuq_bandwidth_rule.py`` (five problems, three splits each):
          among the rules that leave the truncation harmless it has the best held-out
          NLL and RMSE, an AUSE close to the best, and ``tau^2`` clearly larger
          outside the training range than inside; wider bandwidths (a fixed
          1.0, the k-th neighbour distance) improve the NLL but trip the truncation
          warning and leave ``tau^2`` flat off the data; Scott and Silverman are
          narrower in high dimension (worse NLL) and too wide in low dimension (they
          trip the warning at d = 2). Numbers in docs/algorithms.md. For the
          polynomial kernel, whose weights do not depend on ``h``, ``c = 1``.
        - "scott": ``c = N^{-1/(d+4)}``; "silverman": ``c = (N (d+2)/4)^{-1/(d+4)}``.

        The bandwidth also defines the metric of the neighbour search.
    degree : float, default=3
        Polynomial kernel degree (positive, finite).
    gamma : float or None, default=None
        Polynomial kernel scale (positive, finite); ``None`` means ``1 / n_features``.
    coef0 : float, default=1.0
        Polynomial kernel offset.
    n_neighbors : int, default=20
        Number of neighbours entering the sums (the truncated kernel). Clipped,
        with a warning, to ``n_samples`` when larger. With ``K <= 1`` the mass is
        at most ``n_neighbors``, so ``tau^2 >= sigma^2 / n_neighbors``: choose it
        so that the k-th neighbour's weight is negligible (see
        ``truncation_ratio_``; the "knn" bandwidth does this for you).
    prior_count : float, default=1e-3
        Pseudo-count ``p_N >= 0`` of a prior observation at the global mean with the
        global variance, added to the kernel mass. Keeps every output finite and
        makes the model uncertainty large but bounded (``c v / p_N``) far from the
        data; negligible wherever ``S >> p_N``. With ``prior_count=0`` the estimate is
        the plain truncated Nadaraya--Watson one; a query with zero kernel mass
        (compact kernels only) then gets the global mean, the global variance and
        an infinite model variance.
    variance_scale : {"effective_count", "asymptotic"}, default="effective_count"
        Scale ``c`` of the model variance ``tau^2 = c sigma^2 / (S + p_N)``.
        "effective_count": ``c = 1``, the variance of a mean over ``S`` effective
        neighbours (the NUQ reference code's convention): dimension-free and of the
        order of ``sigma^2 / n_neighbors`` near the data. "asymptotic": the literal
        constant of the Nadaraya--Watson asymptotics for the normalised kernel,
        ``c = int K^2 / int K`` (``2^{-d/2}`` for the RBF kernel, ``4/(d+4)`` for the
        Epanechnikov one, 1 for polynomial and callable kernels unless a callable
        :class:`~bayesrisk.kernels.CallableKernel` sets its ``variance_constant``);
        in high dimension it makes ``tau^2`` vanishingly small (``1e-35`` at
        ``d = 256``), see docs/algorithms.md section 3.
    algorithm : {"auto", "torch", "torch-ivf", "brute", "kd_tree", "ball_tree", \
            "faiss-flat", "faiss-ivf", "faiss-hnsw"} or object, default="auto"
        Neighbour search (:mod:`bayesrisk.neighbors`). "auto": a scikit-learn
        KD-tree when ``n_features <= 6`` on the CPU, else the exact blocked torch brute
        force ("torch"), the faster of the two for those shapes
        (:func:`bayesrisk.neighbors.make_neighbors`, docs/performance.md); "torch-ivf": approximate inverted
        lists on torch (:class:`~bayesrisk.neighbors.TorchIVF`, no extra dependency;
        exact distances to the neighbours it finds; docs/performance.md measures its
        recall on stereo embeddings); "brute",
        "kd_tree", "ball_tree": scikit-learn ``NearestNeighbors``; "faiss-*": faiss
        flat (exact), IVF or HNSW (approximate neighbour sets, exact distances to
        them; needs the ``scale`` extra), tuned by passing a
        ``bayesrisk.neighbors.FaissNeighbors("ivf", nlist=..., nprobe=...)`` object.
        An object with ``kneighbors(X, n_neighbors)`` is copied, fitted on the
        scaled features and used as is.
    batch_size : int, default=10000
        Queries per chunk; prediction memory is one chunk's work plus the
        outputs (float32 queries are cast to float64 one chunk at a time).
    n_jobs : int or None, default=None
        Parallel workers. With the torch search: threads over query blocks inside
        each chunk, each with one torch intra-op thread (``None``: as many as
        ``torch.get_num_threads()``); with faiss: its OpenMP threads (``None``: faiss's
        default); with the other searches: chunks processed in
        parallel joblib threads (``None`` means one). Inside
        ``joblib.parallel_config(backend=...)`` with a process or cluster backend,
        chunks are sent to that backend's workers whatever the search; give that
        backend its worker count (``parallel_config(backend=..., n_jobs=-1)``),
        otherwise joblib may run every chunk in the calling process (see
        :mod:`bayesrisk.scale.backends` and docs/scaling.md).
    device : str, default="cpu"
        Torch device of the "torch" search ("cuda" if available).

    Attributes
    ----------
    bandwidth_ : ndarray of shape (n_features,)
        Resolved bandwidth, feature units.
    kernel_ : Kernel
        Resolved kernel object.
    n_neighbors_ : int
        Neighbours actually used (``min(n_neighbors, n_samples)``).
    log_variance_constant_ : float
        ``log c`` (0 with ``variance_scale="effective_count"``).
    y_mean_, y_var_ : float
        Global (weighted) target mean and (population) variance used by the prior.
    truncation_ratio_ : float
        Median over (up to 256) training points of ``K(k-th neighbour) /
        K(nearest)``, leaving the point itself out; a warning is issued when it
        exceeds ``TRUNCATION_WARN_THRESHOLD`` (0.05), since then neighbours beyond
        the k-th still matter and ``tau^2`` is limited by truncation.
    neighbors_ : object
        The fitted neighbour backend.
    n_features_in_ : int
    n_samples_fit_ : int
        Training points indexed (those with a positive sample weight).

    See Also
    --------
    sklearn.neighbors.KNeighborsRegressor : the same neighbours without uncertainty.
    bayesrisk.meta.BayesRiskRegressor : NUQ model uncertainty for any regressor.

    Notes
    -----
    ``predict(X, return_std=True)`` returns ``sqrt(data + model)``, the standard
    deviation of the total predictive variance, as every estimator of the library.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, size=(500, 2))
    >>> y = X[:, 0] + 0.1 * rng.normal(size=500)
    >>> nuq = NUQKernelRegressor().fit(X, y)
    >>> res = nuq.predict_uncertainty(np.array([[0.0, 0.0], [5.0, 5.0]]))
    >>> bool(res.model[1] > 100 * res.model[0])   # far from the data
    True
    """

    def __init__(
        self,
        kernel="rbf",
        *,
        bandwidth="knn",
        degree=3,
        gamma=None,
        coef0=1.0,
        n_neighbors=20,
        prior_count=1e-3,
        variance_scale="effective_count",
        algorithm="auto",
        batch_size=10000,
        n_jobs=None,
        device="cpu",
    ):
        self.kernel = kernel
        self.bandwidth = bandwidth
        self.degree = degree
        self.gamma = gamma
        self.coef0 = coef0
        self.n_neighbors = n_neighbors
        self.prior_count = prior_count
        self.variance_scale = variance_scale
        self.algorithm = algorithm
        self.batch_size = batch_size
        self.n_jobs = n_jobs
        self.device = device

    _param_constraints = {
        "kernel": [Constraint(lambda k: isinstance(k, str) and k.lower() in KERNELS, f"one of {tuple(KERNELS)}"),
                   Kernel, "callable"],
        "bandwidth": [StrOptions(_BANDWIDTH_RULES), Interval("real", 0, None, closed="neither", finite=True),
                      Constraint(lambda bw: not isinstance(bw, (str, Real)) and (np.iterable(bw)
                                                                                 or hasattr(bw, "__array__")),
                                 "an array-like of n_features positive finite floats")],
        "degree": [Interval("real", 0, None, closed="neither", finite=True)],
        "gamma": [None, Interval("real", 0, None, closed="neither", finite=True)],
        "coef0": [Interval("real", finite=True)],
        "n_neighbors": [Interval("int", 1, None)],
        "prior_count": [Interval("real", 0, None, closed="left", finite=True)],
        "batch_size": [Interval("int", 1, None)],
        "variance_scale": [StrOptions(_VARIANCE_SCALES)],
        "n_jobs": [None, Constraint(lambda j: isinstance(j, Integral) and not isinstance(j, bool) and j != 0,
                                    "a non-zero integer (-1 for all cores)")],
        "algorithm": [StrOptions(_ALGORITHMS + ("faiss",)),
                      Constraint(lambda a: not isinstance(a, str) and hasattr(a, "kneighbors"),
                                 "a neighbour-search object with a kneighbors method")],
        "device": [Checked(check_device)],
    }
    #: the fitted arrays that ``__sizeof__`` counts (bayesrisk.scale.backends.ArraySizeMixin)
    _sized_arrays = ("_X_scaled", "_y")

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.input_tags.sparse = False
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        return tags

    # ------------------------------------------------------------------ fit
    def _resolve_bandwidth(self, X, sw=None):
        """Fixed bandwidths, or the rule's bandwidth (for "knn": the per-feature scale
        ``std_j``, multiplied by the rule's factor once the index exists)."""
        n, d = X.shape
        bw = self.bandwidth
        if isinstance(bw, str):  # a rule (validate_params checked the name and the numbers)
            if sw is None:
                std = X.std(axis=0, ddof=1) if n > 1 else np.zeros(d)
            else:  # frequency weights: as if each point were repeated sw times
                n_eff = float(sw.sum())
                mean = np.average(X, axis=0, weights=sw)
                ss = np.einsum("i,ij->j", sw, (X - mean) ** 2)
                std = np.sqrt(ss / (n_eff - 1)) if n_eff > 1 else np.zeros(d)
                n = n_eff
            std = np.where(np.isfinite(std) & (std > 0), std, 1.0)
            if bw == "scott":
                return std * n ** (-1.0 / (d + 4))
            if bw == "silverman":
                return std * (n * (d + 2) / 4.0) ** (-1.0 / (d + 4))
            return std  # "knn": scaled by _knn_factor once the index exists
        if isinstance(bw, Real) and not isinstance(bw, bool):
            return np.full(d, float(bw))
        try:
            arr = np.asarray(bw, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"bandwidth must be a positive float, an array-like of positive floats "
                f"or one of {_BANDWIDTH_RULES}, got {bw!r}"
            ) from None
        if arr.ndim != 1 or arr.shape[0] != d:
            raise ValueError(
                f"bandwidth has shape {arr.shape}, expected a scalar or shape ({d},) "
                f"(one value per feature)"
            )
        if not np.all(np.isfinite(arr) & (arr > 0)):
            raise ValueError("bandwidth values must all be positive and finite")
        return arr.copy()

    def fit(self, X, y, sample_weight=None):
        """Store the training data and build the neighbour index.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training features (e.g. embeddings), finite.
        y : array-like of shape (n_samples,)
            Targets, finite.
        sample_weight : array-like of shape (n_samples,) or None, default=None
            Non-negative weights: each training point's kernel weight is multiplied
            by its sample weight in the kernel mass ``S``, the mean and the local
            variance (a weight of 2 counts the point twice in the sums; it still takes
            one of the ``n_neighbors`` slots). The global mean and variance of the
            prior, and the feature standard deviations of the bandwidth rules, are
            weighted too (as frequency weights: an integer weight acts like repeating
            the point, except that a repeated point would take several neighbour slots
            and change the "knn" rule's neighbour distances). The prior pseudo-count
            keeps its meaning of ``prior_count`` unit-weight points. Points with weight
            0 are left out of the index. ``None``: all ones.

        Returns
        -------
        self : NUQKernelRegressor
        """
        return self._fit(X, y, sample_weight)

    def _fit(self, X, y, sample_weight=None, state=None):
        """:meth:`fit`; with ``state`` (:meth:`_fit_state` of an estimator with these parameters
        fitted on the same X and y) the "knn" bandwidth factor and the neighbour index are
        taken from it instead of being searched and built (a model file's stored NUQ)."""
        validate_params(self)
        X_in = X
        X, y = validate_data(self, X, y, dtype=np.float64, y_numeric=True, reset=True)
        self._log_sw = None
        if sample_weight is not None:
            sw = _check_sample_weight(sample_weight, X, dtype=np.float64,
                                      ensure_non_negative=True)
            if not np.all(np.isfinite(sw)) or not sw.sum() > 0:
                raise ValueError("sample_weight must be finite with a positive sum")
            keep = sw > 0
            if not keep.all():
                X, y, sw = X[keep], y[keep], sw[keep]
                X_in = None  # X is now a copy
            if not np.all(sw == 1.0):
                self._log_sw = np.log(sw)
        n, d = X.shape
        scale = self._resolve_bandwidth(X, None if self._log_sw is None else sw)
        kernel = get_kernel(self.kernel, degree=self.degree, gamma=self.gamma, coef0=self.coef0)
        if getattr(kernel, "gamma", "n/a") is None:
            kernel = type(kernel)(degree=kernel.degree, gamma=1.0 / d, coef0=kernel.coef0)
        self.kernel_ = kernel
        self.log_variance_constant_ = (
            0.0 if self.variance_scale == "effective_count"
            else float(kernel.log_variance_constant(d))
        )
        if self.n_neighbors > n:
            warnings.warn(
                f"n_neighbors={self.n_neighbors} is larger than n_samples={n}; "
                f"using n_neighbors={n}",
                UserWarning,
                stacklevel=2,
            )
        self.n_neighbors_ = int(min(self.n_neighbors, n))
        self._y = np.asarray(y, dtype=np.float64)
        w = None if self._log_sw is None else np.exp(self._log_sw)
        self.y_mean_ = float(np.average(self._y, weights=w))
        self.y_var_ = float(np.average((self._y - self.y_mean_) ** 2, weights=w))
        self.n_samples_fit_ = n
        knn_rule = isinstance(self.bandwidth, str) and self.bandwidth == "knn"
        self._knn_factor_value = None
        if state is not None:
            state = _check_fit_state(state, knn_rule)
            if state["rule_scale"].shape != scale.shape or not np.allclose(scale, state["rule_scale"], rtol=1e-9,
                                                                           atol=0):
                raise ValueError("the stored NUQ state was fitted on other data: its bandwidth differs from the "
                                 "one of these training points")
            # the stored values, not the recomputed ones: numpy's sums may differ in the last bit
            # with the memory alignment of X, and the stored ones give the saved estimator exactly
            scale = state["rule_scale"].copy()
        if X_in is not None and (np.may_share_memory(X, X_in) or not X.flags.c_contiguous):
            Xs = np.divide(X, scale, out=np.empty(X.shape))  # one C-ordered copy
        else:  # X is our own float64 copy: scale it in place (saves N*d*8 bytes)
            X /= scale
            Xs = X
        # max |x/h| without an N x d temporary (X is finite: no NaN to propagate)
        top = max(float(Xs.max()), -float(Xs.min())) if Xs.size else 0.0
        if not top <= _MAX_SCALED:
            raise ValueError(
                f"the bandwidth-scaled features reach |x/h| = {top:.3g}: squared distances "
                "would overflow float64; use a larger bandwidth or rescale the features"
            )
        if knn_rule:
            if state is None:
                self._fit_index(Xs, exact=True)
                factor = self._knn_factor()
            else:
                factor = state["knn_factor"]
            self._knn_factor_value = factor
            self._rule_scale = scale.copy()
            scale = scale * factor
            Xs /= factor
        self._fit_index(Xs, index_state=None if state is None else state["index"])
        if not knn_rule:
            self._rule_scale = scale.copy()
        self.bandwidth_ = scale
        self.truncation_ratio_ = self._truncation_diagnostic()
        if self.truncation_ratio_ > TRUNCATION_WARN_THRESHOLD:
            warnings.warn(
                f"the {self.n_neighbors_}-th neighbour still has a median kernel weight of "
                f"{self.truncation_ratio_:.3g} relative to the nearest one: the truncated "
                "kernel sums miss mass beyond it and the model uncertainty cannot fall "
                "below sigma^2/n_neighbors. Increase n_neighbors, decrease bandwidth or "
                "use bandwidth='knn' (see docs/algorithms.md section 3 on truncation).",
                TruncationWarning,
                stacklevel=2,
            )
        return self

    def _fit_index(self, Xs, exact=False, index_state=None):
        """Build ``neighbors_`` on the scaled features; ``exact``: an exact brute force
        instead of an approximate backend (the "knn" rule's first pass: its 256 diagnostic
        searches need the true neighbours, and the index is rebuilt after rescaling);
        ``index_state``: a stored index of a backend that can restore one (``restore``)."""
        self._X_scaled = Xs
        self.neighbors_ = make_neighbors(self.algorithm, device=self.device, n_jobs=self.n_jobs,
                                         n_features=Xs.shape[1])
        if exact and _is_approximate(self.neighbors_):
            self.neighbors_ = TorchBruteForce(device=self.device, n_jobs=self.n_jobs)
        if index_state is not None and hasattr(self.neighbors_, "restore"):
            self.neighbors_.restore(Xs, index_state)
        else:
            self.neighbors_.fit(Xs)

    #: version of :meth:`_fit_state`'s layout
    FIT_STATE_VERSION = 1

    def _fit_state(self):
        """What :meth:`_fit` needs to skip the bandwidth search and the index build, as plain
        values: ``{"version", "knn_factor" (float or None), "rule_scale" (d,) float64 (the
        bandwidth before the "knn" factor), "index" (the backend's ``index_state()`` or None)}``, or None (an estimator unpickled from an
        older version). For a model file (versioned; a file without it refits)."""
        check_is_fitted(self)
        if not hasattr(self, "_rule_scale"):  # unpickled from a version before the state existed
            return None
        index = self.neighbors_.index_state() if hasattr(self.neighbors_, "index_state") else None
        return {"version": self.FIT_STATE_VERSION, "knn_factor": getattr(self, "_knn_factor_value", None),
                "rule_scale": np.asarray(self._rule_scale, dtype=np.float64).copy(), "index": index}

    def _diagnostic_neighbors(self):
        """Squared distances and indices of the k+1 neighbours of up to 256 training
        points (itself left out), and those points' scaled features."""
        n, k = self.n_samples_fit_, self.n_neighbors_
        if n <= k:
            Q = self._X_scaled
            sq, idx = self._search(Q, k)
            return Q, sq, idx
        rows = np.random.RandomState(0).permutation(n)[:_N_DIAGNOSTIC]
        Q = self._X_scaled[rows]
        sq, idx = self._search(Q, k + 1)
        return Q, sq[:, 1:], idx[:, 1:]

    def _knn_factor(self):
        """Factor ``c`` of the "knn" rule: median relative weight of the k-th neighbour
        equal to ``KNN_RULE_RATIO`` (bisection on ``log c``)."""
        if self.kernel_.input != "sq_dist" or self.n_samples_fit_ <= 1:
            return 1.0
        _, sq, _ = self._diagnostic_neighbors()
        target = math.log(KNN_RULE_RATIO)

        def log_ratio(log_c):
            lw = self.kernel_.log_weight(sq * math.exp(-2.0 * log_c))
            top = lw.max(axis=1)
            with np.errstate(invalid="ignore"):
                r = np.where(np.isfinite(top), lw[:, -1] - top, -np.inf)
            return float(np.median(r))

        spread = sq[:, -1] - sq[:, 0]
        ref = float(np.median(np.sqrt(sq[:, -1])))
        if not (ref > 0 and np.median(spread) > 0):
            return 1.0  # duplicated points: no scale to read off the data
        lo, hi = math.log(ref) - 20.0, math.log(ref) + 20.0  # ratio rises with c
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if log_ratio(mid) > target:
                hi = mid
            else:
                lo = mid
        return math.exp(lo)

    def _log_weights(self, Xq_scaled, sq, idx):
        if self.kernel_.input == "inner":
            # <q, x> of unscaled features from scaled ones: sum_j q'_j x'_j h_j^2
            h2 = self.bandwidth_ ** 2
            inner = np.empty(idx.shape)
            for s in range(0, len(idx), 256):
                nb = self._X_scaled[idx[s:s + 256]]
                inner[s:s + 256] = np.einsum("ikd,id->ik", nb, Xq_scaled[s:s + 256] * h2)
            log_w = self.kernel_.log_weight(inner)
        else:
            log_w = self.kernel_.log_weight(sq)
        _check_log_weights(log_w, self.kernel_)
        log_sw = getattr(self, "_log_sw", None)  # None: unweighted
        if log_sw is not None:
            log_w = log_w + log_sw[idx]
        return log_w

    def _truncation_diagnostic(self):
        if self.n_samples_fit_ <= 1:
            return 0.0
        Q, sq, idx = self._diagnostic_neighbors()
        log_w = self._log_weights(Q, sq, idx)
        top = log_w.max(axis=1)
        with np.errstate(invalid="ignore"):
            ratio = np.where(np.isfinite(top), np.exp(log_w[:, -1] - top), 0.0)
        return float(np.median(ratio))

    def _search(self, Q, k):
        sq, idx = self.neighbors_.kneighbors(Q, k)
        idx = np.asarray(idx, dtype=np.int64)
        sq = np.asarray(sq, dtype=np.float64)
        return sq, idx

    # -------------------------------------------------------------- predict
    def _chunk(self, Xc):
        Q = np.asarray(Xc, dtype=np.float64) / self.bandwidth_
        sq, idx = self._search(Q, self.n_neighbors_)
        log_w = self._log_weights(Q, sq, idx)
        log_prior = math.log(self.prior_count) if self.prior_count > 0 else -np.inf
        return _kernel_moments(log_w, self._y[idx], log_prior, self.y_mean_, self.y_var_,
                               self.log_variance_constant_)

    def _compute(self, X):
        check_is_fitted(self)
        # float32 input stays float32 here (no full float64 copy): chunks are cast one at
        # a time, so memory is the outputs (4 floats per query) plus one chunk's work
        X = validate_data(self, X, dtype=(np.float64, np.float32), reset=False)
        n, bs = len(X), self.batch_size
        out = tuple(np.empty(n) for _ in range(4))
        starts = range(0, n, bs)

        def store(s, part):
            for o, p in zip(out, part):
                o[s:s + len(p)] = p

        if _use_joblib_over_chunks(self, len(starts)):
            # the active joblib backend (threads, or one chosen with joblib.parallel_config)
            # over chunks, results consumed as they come where it can (scale.backends)
            results = map_chunks(_predict_chunk, self, (X[s:s + bs] for s in starts), self.n_jobs)
            for s, part in zip(starts, results):
                store(s, part)
        else:
            # the torch search parallelises inside each chunk (threads over query blocks)
            for s in starts:
                store(s, self._chunk(X[s:s + bs]))
        return out

    def predict(self, X, return_std=False):
        """Kernel-regression prediction.

        Parameters
        ----------
        X : array-like of shape (n_queries, n_features)
        return_std : bool, default=False
            Also return ``sqrt(total) = sqrt(data + model)``, the predictive standard
            deviation (target units), as every estimator of the library.

        Returns
        -------
        y_pred : ndarray of shape (n_queries,)
        y_std : ndarray of shape (n_queries,), only if ``return_std``
        """
        mean, var, tau2, _ = self._compute(X)
        if return_std:
            return mean, np.sqrt(var + tau2)
        return mean

    def predict_uncertainty(self, X):
        """Prediction with data (``sigma^2``) and model (``tau^2``) variances.

        Parameters
        ----------
        X : array-like of shape (n_queries, n_features)

        Returns
        -------
        UncertaintyDecomposition
            ``mean`` (n_queries,) target units; ``data`` local variance and
            ``model`` = ``c sigma^2 / (S + p_N)``, both (n_queries,) in units
            squared; ``model_bound`` the paper's ``2 sqrt(2/pi) tau``.
        """
        mean, var, tau2, _ = self._compute(X)
        return UncertaintyDecomposition(mean=mean, data=var, model=tau2)

    def predict_interval(self, X, confidence_level=0.95):
        """Gaussian central interval ``mean -+ z sqrt(data + model)``.

        Parameters
        ----------
        X : array-like of shape (n_queries, n_features)
        confidence_level : float or array-like of floats in (0, 1), default=0.95
            One level, or several (MAPIE-style).

        Returns
        -------
        lo, hi : ndarrays of shape (n_queries,) for one level, (n_queries, n_levels)
            for a list or array of levels; target units.
        """
        levels = check_confidence_level(confidence_level)
        return self.predict_uncertainty(X).interval(levels)

    def kernel_mass(self, X, log=True):
        """Kernel mass ``S(x)`` over the neighbours (without the prior pseudo-count).

        ``S(x) = N h^d Z p(x)`` with ``Z = int K``; the RBF log-density is thus
        ``log_mass - log N - sum(log h) - kernel_.log_normalizer(d)``.

        Parameters
        ----------
        X : array-like of shape (n_queries, n_features)
        log : bool, default=True
            Return ``log S`` (recommended: ``S`` underflows in high dimension).

        Returns
        -------
        ndarray of shape (n_queries,)
        """
        check_is_fitted(self)
        X = validate_data(self, X, dtype=(np.float64, np.float32), reset=False)
        out = np.empty(len(X))
        for s in range(0, len(X), self.batch_size):
            Q = np.asarray(X[s:s + self.batch_size], dtype=np.float64) / self.bandwidth_
            sq, idx = self._search(Q, self.n_neighbors_)
            log_w = self._log_weights(Q, sq, idx)
            top = log_w.max(axis=1)
            safe = np.where(np.isfinite(top), top, 0.0)
            with np.errstate(divide="ignore"):
                out[s:s + len(Q)] = safe + np.log(np.exp(log_w - safe[:, None]).sum(axis=1))
        return out if log else np.exp(out)

    def neighbor_distance(self, X, n_neighbors=1):
        """Distance to the ``n_neighbors``-th nearest training point, bandwidth-scaled.

        The metric is the one of the kernel, ``||(x - s) / h||``, so a distance of 1 is one
        bandwidth. Unlike ``tau^2 = sigma^2 / (S + p_N)`` it measures how unfamiliar ``x`` is
        without the local target variance and without the prior's bound ``c v / p_N`` (which
        ``tau^2`` reaches wherever ``S << p_N``). With an approximate index the neighbours,
        hence the distances, are approximate too.

        Parameters
        ----------
        X : array-like of shape (n_queries, n_features)
        n_neighbors : int in [1, n_samples_fit_], default=1

        Returns
        -------
        ndarray of shape (n_queries,)
            Non-negative distances, in bandwidths.

        Examples
        --------
        >>> import numpy as np
        >>> from bayesrisk.nuq import NUQKernelRegressor
        >>> X = np.linspace(0, 1, 11)[:, None]
        >>> nuq = NUQKernelRegressor(bandwidth=0.5, n_neighbors=5).fit(X, X[:, 0])
        >>> nuq.neighbor_distance([[0.5], [3.0]]).round(3).tolist()
        [0.0, 4.0]
        """
        check_is_fitted(self)
        k = n_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= self.n_samples_fit_:
            raise ValueError(f"n_neighbors must be an integer in [1, {self.n_samples_fit_}] (the training "
                             f"samples), got {k!r}")
        X = validate_data(self, X, dtype=(np.float64, np.float32), reset=False)
        out = np.empty(len(X))
        for s in range(0, len(X), self.batch_size):
            Q = np.asarray(X[s:s + self.batch_size], dtype=np.float64) / self.bandwidth_
            sq, _ = self._search(Q, int(k))
            out[s:s + len(Q)] = np.sqrt(np.maximum(sq[:, -1], 0.0))
        return out


def _check_fit_state(state, knn_rule):
    """A :meth:`NUQKernelRegressor._fit_state` dict checked (ValueError naming what is wrong)."""
    if not isinstance(state, dict) or state.get("version") != NUQKernelRegressor.FIT_STATE_VERSION:
        raise ValueError(f"unsupported NUQ fit state (version {state.get('version') if isinstance(state, dict) else None!r}, "
                         f"expected {NUQKernelRegressor.FIT_STATE_VERSION})")
    factor = state.get("knn_factor")
    if knn_rule and not (isinstance(factor, Real) and not isinstance(factor, bool) and math.isfinite(factor)
                         and factor > 0):
        raise ValueError(f"the NUQ fit state of a bandwidth='knn' estimator needs a positive knn_factor, got {factor!r}")
    rule_scale = np.asarray(state.get("rule_scale"), dtype=np.float64)
    return dict(state, knn_factor=None if factor is None else float(factor), rule_scale=rule_scale)


def _check_log_weights(log_w, kernel):
    """Refuse kernel weights that are NaN or infinite (log weight NaN or +inf)."""
    bad = np.isnan(log_w) | (log_w == np.inf)
    if bad.any():
        raise ValueError(
            f"the kernel {kernel!r} gave {int(bad.sum())} NaN or infinite weight(s); kernel "
            "weights must be finite and non-negative (check degree, gamma and coef0, or the "
            "kernel callable)"
        )
