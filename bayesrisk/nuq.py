"""NUQ: Nadaraya--Watson kernel regression with its Bayes-risk uncertainty.

Implements ALGORITHMS.md section 3. For a query ``x`` with its ``k`` nearest
training points (bandwidth-scaled Euclidean metric) and log kernel weights
``l_j = log K((x - s_j)/h)``, and a prior pseudo-count ``p_N`` placed at the
global target mean ``ybar`` with the global target variance ``v``:

- kernel mass ``S = sum_j exp(l_j)``
- mean ``g(x) = (sum_j w_j y_j + p_N ybar) / (S + p_N)``
- local variance ``sigma^2(x) = (sum_j w_j (y_j - g)^2 + p_N (v + (ybar - g)^2)) / (S + p_N)``
- model variance ``tau^2(x) = c_K sigma^2(x) / (S + p_N)``, ``c_K = int K^2 / int K``
  (:mod:`bayesrisk.kernels`; ``2^{-d/2}`` for the RBF kernel)

All sums are taken after shifting by ``max(max_j l_j, log p_N)`` (the
logsumexp trick), and ``tau^2`` is assembled as ``exp(log c_K + log sigma^2 -
log(S + p_N))``, so 512-dimensional features and bandwidths from 1e-3 to 1e3
give finite outputs. Far from the data ``S -> 0``: the prediction tends to
``ybar``, ``sigma^2`` to ``v`` and ``tau^2`` to its bounded maximum
``c_K v / p_N``.
"""
from __future__ import annotations

import math
import warnings
from numbers import Integral, Real

import numpy as np
from joblib import Parallel, delayed
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from .decomposition import UncertaintyDecomposition
from .kernels import get_kernel
from .neighbors import FaissNeighbors, TorchBruteForce, make_neighbors

__all__ = ["TRUNCATION_WARN_THRESHOLD", "NUQKernelRegressor", "TruncationWarning"]

#: fit warns when the median ``K(k-th neighbour) / K(nearest)`` exceeds this
TRUNCATION_WARN_THRESHOLD = 0.05
_N_DIAGNOSTIC = 256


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


def _predict_chunk(est, Xc):
    """Module-level task (picklable for process and cluster joblib backends)."""
    return est._chunk(Xc)


def _use_joblib_over_chunks(est, n_chunks):
    """Whether :meth:`NUQKernelRegressor._compute` dispatches its chunks through joblib.

    The torch and faiss searches thread inside each chunk, so their chunks go through joblib only
    when a process or cluster backend (dask, ray, multiprocessing, ...) has been chosen
    with ``joblib.parallel_config(backend=...)``; the other searches use joblib (threads
    by default) whenever ``n_jobs`` asks for more than one worker.
    """
    if n_chunks <= 1:
        return False
    from joblib.parallel import (
        LokyBackend,
        SequentialBackend,
        ThreadingBackend,
        get_active_backend,
    )

    backend = get_active_backend()[0]
    # exact types: subclasses (Ray's backend derives from joblib's multiprocessing one,
    # user backends from any of them) count as chosen on purpose
    custom = type(backend) not in (LokyBackend, ThreadingBackend, SequentialBackend)
    if custom:
        return True
    if isinstance(est.neighbors_, (TorchBruteForce, FaissNeighbors)):
        return False  # these parallelise inside each chunk
    return est.n_jobs is not None and est.n_jobs != 1


class NUQKernelRegressor(RegressorMixin, BaseEstimator):
    """Kernel (Nadaraya--Watson) regression on the k nearest neighbours, with
    data and model uncertainty (NUQ, ALGORITHMS.md section 3).

    The prediction is the kernel-weighted mean of the neighbours' targets; the
    data uncertainty is the kernel-weighted local variance ``sigma^2``; the model
    uncertainty is the asymptotic variance of the estimate,
    ``tau^2 = c_K sigma^2 / S`` with ``S`` the kernel mass and
    ``c_K = int K^2 / int K`` (see :mod:`bayesrisk.kernels`). Both are variances in
    target units squared; the paper's ``U_m = 2 sqrt(2/pi) tau`` is
    ``predict_uncertainty(X).model_bound``.

    Parameters
    ----------
    kernel : {"rbf", "epanechnikov", "poly"}, Kernel or callable, default="rbf"
        Kernel of the bandwidth-scaled difference ``u = (x - s)/h``: RBF
        ``exp(-||u||^2/2)``, Epanechnikov ``max(0, 1 - ||u||^2)``; "poly" is
        scikit-learn's ``(gamma <x, s> + coef0)^degree`` on unscaled features,
        evaluated on the neighbours only (constant ``c_K`` defined as 1). A
        callable maps squared scaled distances to weights.
    bandwidth : float, array-like of shape (n_features,), "scott" or "silverman", default=1.0
        Kernel bandwidth ``h`` in feature units, one for all or one per feature.
        "scott": ``h_j = std_j N^{-1/(d+4)}``; "silverman":
        ``h_j = std_j (N (d+2)/4)^{-1/(d+4)}`` (constant features get ``h_j = 1``).
        Also defines the metric of the neighbour search.
    degree : int, default=3
        Polynomial kernel degree.
    gamma : float or None, default=None
        Polynomial kernel scale; ``None`` means ``1 / n_features``.
    coef0 : float, default=1.0
        Polynomial kernel offset.
    n_neighbors : int, default=20
        Number of neighbours entering the sums (the truncated kernel). Clipped,
        with a warning, to ``n_samples`` when larger. With ``K <= 1`` the mass is
        at most ``n_neighbors``, so ``tau^2 >= c_K sigma^2 / n_neighbors``: choose it
        so that the k-th neighbour's weight is negligible (see
        ``truncation_ratio_``).
    prior_count : float, default=1e-3
        Pseudo-count ``p_N >= 0`` of a prior observation at the global mean with the
        global variance, added to the kernel mass. Keeps every output finite and
        makes the model uncertainty large but bounded (``c_K v / p_N``) far from the
        data; negligible wherever ``S >> p_N``. With ``prior_count=0`` the estimate is
        the plain truncated Nadaraya--Watson one; a query with zero kernel mass
        (compact kernels only) then gets the global mean, the global variance and
        an infinite model variance.
    algorithm : {"auto", "torch", "brute", "kd_tree", "ball_tree", "faiss-flat", \
            "faiss-ivf", "faiss-hnsw"} or object, default="auto"
        Neighbour search (:mod:`bayesrisk.neighbors`). "auto"/"torch": exact
        blocked brute force on torch; "brute", "kd_tree", "ball_tree":
        scikit-learn ``NearestNeighbors``; "faiss-*": faiss flat (exact), IVF or
        HNSW (approximate neighbour sets, exact distances to them; needs the
        ``scale`` extra), tuned by passing a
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
        ``joblib.parallel_config(backend="dask" | "ray" | "multiprocessing")`` (a process
        or cluster backend), chunks are sent to that backend's workers whatever the
        search; give that backend its worker count (``parallel_config(backend="ray",
        n_jobs=-1)``), otherwise joblib may run every chunk in the calling process
        (see docs/scaling.md).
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
        ``log c_K`` for ``n_features_in_`` dimensions.
    y_mean_, y_var_ : float
        Global target mean and (population) variance used by the prior.
    truncation_ratio_ : float
        Median over (up to 256) training points of ``K(k-th neighbour) /
        K(nearest)``, leaving the point itself out; a warning is issued when it
        exceeds ``TRUNCATION_WARN_THRESHOLD`` (0.05), since then neighbours beyond
        the k-th still matter and ``tau^2`` is limited by truncation.
    neighbors_ : object
        The fitted neighbour backend.
    n_features_in_ : int
    n_samples_fit_ : int

    See Also
    --------
    sklearn.neighbors.KNeighborsRegressor : the same neighbours without uncertainty.
    bayesrisk.meta.BayesRiskRegressor : NUQ model uncertainty for any regressor.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, size=(500, 2))
    >>> y = X[:, 0] + 0.1 * rng.normal(size=500)
    >>> nuq = NUQKernelRegressor(bandwidth=0.1, n_neighbors=50).fit(X, y)
    >>> res = nuq.predict_uncertainty(np.array([[0.0, 0.0], [5.0, 5.0]]))
    >>> bool(res.model[1] > 100 * res.model[0])   # far from the data
    True
    """

    def __init__(
        self,
        kernel="rbf",
        bandwidth=1.0,
        degree=3,
        gamma=None,
        coef0=1.0,
        n_neighbors=20,
        prior_count=1e-3,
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
        self.algorithm = algorithm
        self.batch_size = batch_size
        self.n_jobs = n_jobs
        self.device = device

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.input_tags.sparse = False
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        return tags

    # ------------------------------------------------------------------ fit
    def _resolve_bandwidth(self, X):
        n, d = X.shape
        bw = self.bandwidth
        if isinstance(bw, str):
            if bw not in ("scott", "silverman"):
                raise ValueError(
                    f"bandwidth={bw!r} is not supported; use a positive float, an array of "
                    "n_features positive floats, 'scott' or 'silverman'"
                )
            std = X.std(axis=0, ddof=1) if n > 1 else np.zeros(d)
            std = np.where(np.isfinite(std) & (std > 0), std, 1.0)
            if bw == "scott":
                factor = n ** (-1.0 / (d + 4))
            else:
                factor = (n * (d + 2) / 4.0) ** (-1.0 / (d + 4))
            return std * factor
        if isinstance(bw, Real) and not isinstance(bw, bool):
            if not (np.isfinite(bw) and bw > 0):
                raise ValueError(f"bandwidth must be a positive finite float, got {bw!r}")
            return np.full(d, float(bw))
        try:
            arr = np.asarray(bw, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"bandwidth must be a positive float, an array-like of positive floats, "
                f"'scott' or 'silverman', got {bw!r}"
            ) from None
        if arr.ndim != 1 or arr.shape[0] != d:
            raise ValueError(
                f"bandwidth has shape {arr.shape}, expected a scalar or shape ({d},) "
                f"(one value per feature)"
            )
        if not np.all(np.isfinite(arr) & (arr > 0)):
            raise ValueError("bandwidth values must all be positive and finite")
        return arr.copy()

    def _check_params(self):
        k = self.n_neighbors
        if not isinstance(k, Integral) or isinstance(k, bool) or k < 1:
            raise ValueError(f"n_neighbors must be a positive integer, got {k!r}")
        p = self.prior_count
        if not isinstance(p, Real) or not (np.isfinite(p) and p >= 0):
            raise ValueError(f"prior_count must be a finite float >= 0, got {p!r}")
        b = self.batch_size
        if not isinstance(b, Integral) or isinstance(b, bool) or b < 1:
            raise ValueError(f"batch_size must be a positive integer, got {b!r}")

    def fit(self, X, y):
        """Store the training data and build the neighbour index.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training features (e.g. embeddings), finite.
        y : array-like of shape (n_samples,)
            Targets, finite.

        Returns
        -------
        self : NUQKernelRegressor
        """
        self._check_params()
        X_in = X
        X, y = validate_data(self, X, y, dtype=np.float64, y_numeric=True, reset=True)
        n, d = X.shape
        self.bandwidth_ = self._resolve_bandwidth(X)
        kernel = get_kernel(self.kernel, degree=self.degree, gamma=self.gamma, coef0=self.coef0)
        if getattr(kernel, "gamma", "n/a") is None:
            kernel = type(kernel)(degree=kernel.degree, gamma=1.0 / d, coef0=kernel.coef0)
        self.kernel_ = kernel
        self.log_variance_constant_ = float(kernel.log_variance_constant(d))
        if self.n_neighbors > n:
            warnings.warn(
                f"n_neighbors={self.n_neighbors} is larger than n_samples={n}; "
                f"using n_neighbors={n}",
                UserWarning,
                stacklevel=2,
            )
        self.n_neighbors_ = int(min(self.n_neighbors, n))
        if np.may_share_memory(X, X_in) or not X.flags.c_contiguous:
            self._X_scaled = np.ascontiguousarray(X / self.bandwidth_)
        else:  # X is validate_data's own float64 copy: scale it in place (saves N*d*8 bytes)
            X /= self.bandwidth_
            self._X_scaled = X
        self._y = np.asarray(y, dtype=np.float64)
        self.y_mean_ = float(self._y.mean())
        self.y_var_ = float(self._y.var())
        self.n_samples_fit_ = n
        self.neighbors_ = make_neighbors(self.algorithm, device=self.device,
                                         n_jobs=self.n_jobs).fit(self._X_scaled)
        self.truncation_ratio_ = self._truncation_diagnostic()
        if self.truncation_ratio_ > TRUNCATION_WARN_THRESHOLD:
            warnings.warn(
                f"the {self.n_neighbors_}-th neighbour still has a median kernel weight of "
                f"{self.truncation_ratio_:.3g} relative to the nearest one: the truncated "
                "kernel sums miss mass beyond it and the model uncertainty cannot fall "
                "below c*sigma^2/n_neighbors. Increase n_neighbors or decrease bandwidth "
                "(see ALGORITHMS.md section 3 on truncation).",
                TruncationWarning,
                stacklevel=2,
            )
        return self

    def _log_weights(self, Xq_scaled, sq, idx):
        if self.kernel_.input == "inner":
            # <q, x> of unscaled features from scaled ones: sum_j q'_j x'_j h_j^2
            h2 = self.bandwidth_ ** 2
            inner = np.empty(idx.shape)
            for s in range(0, len(idx), 256):
                nb = self._X_scaled[idx[s:s + 256]]
                inner[s:s + 256] = np.einsum("ikd,id->ik", nb, Xq_scaled[s:s + 256] * h2)
            return self.kernel_.log_weight(inner)
        return self.kernel_.log_weight(sq)

    def _truncation_diagnostic(self):
        n, k = self.n_samples_fit_, self.n_neighbors_
        if n <= k:
            return 0.0 if n <= 1 else self._ratio(self._X_scaled, k, drop_self=False)
        rows = np.random.RandomState(0).permutation(n)[:_N_DIAGNOSTIC]
        return self._ratio(self._X_scaled[rows], k + 1, drop_self=True)

    def _ratio(self, Q, k, drop_self):
        sq, idx = self._search(Q, k)
        if drop_self:
            sq, idx = sq[:, 1:], idx[:, 1:]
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
            # a joblib backend (threads, or dask/ray/... via joblib.parallel_config) over
            # chunks; results are consumed as they come, so memory stays bounded, except on
            # backends that cannot return a generator (joblib's multiprocessing and Ray's,
            # a MultiprocessingBackend subclass): there the chunks' results are collected
            # in a list first (the outputs twice)
            try:
                parallel = Parallel(n_jobs=self.n_jobs, prefer="threads", return_as="generator")
            except ValueError:  # multiprocessing and Ray's backend cannot return a generator
                parallel = Parallel(n_jobs=self.n_jobs, prefer="threads", return_as="list")
            results = parallel(delayed(_predict_chunk)(self, X[s:s + bs]) for s in starts)
            for s, part in zip(starts, results):
                store(s, part)
        else:
            # the torch search parallelises inside each chunk (threads over query blocks)
            for s in starts:
                store(s, self._chunk(X[s:s + bs]))
        return out

    def __sizeof__(self):
        # lets dask's joblib backend see the fitted estimator as large and scatter it once
        size = object.__sizeof__(self)
        for name in ("_X_scaled", "_y"):
            arr = self.__dict__.get(name)
            if arr is not None:
                size += arr.nbytes
        return size

    def predict(self, X, return_std=False):
        """Kernel-regression prediction.

        Parameters
        ----------
        X : array-like of shape (n_queries, n_features)
        return_std : bool, default=False
            Also return ``sqrt(data + model)``, the predictive standard deviation
            (target units).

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
            ``model`` = ``c_K sigma^2 / (S + p_N)``, both (n_queries,) in units
            squared; ``model_bound`` the paper's ``2 sqrt(2/pi) tau``.
        """
        mean, var, tau2, _ = self._compute(X)
        return UncertaintyDecomposition(mean=mean, data=var, model=tau2)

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
