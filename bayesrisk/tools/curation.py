"""Label-noise curation: find training labels that the data uncertainty cannot explain.

A sample's *noise score* is its out-of-fold residual measured in units of its predicted
data standard deviation,

    z_i = |y_i - yhat_i| / sqrt(U_d(x_i)),

with ``yhat`` and ``U_d`` predicted by a clone of the estimator fitted on the other folds
(so a sample never grades itself). A large residual where the model expects noise (large
``U_d``) is ordinary; the same residual where the model expects a clean label is
suspicious. Ranking by ``z`` instead of the plain residual ``|y - yhat|`` therefore stops
the curation from flagging the genuinely noisy regions of a heteroscedastic problem.

The score depends on ``U_d`` only through ``sqrt(U_d)`` as a per-sample scale; it has no
constant of its own, so rankings and the share-based filter are scale-free.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from sklearn.utils.validation import check_consistent_length, column_or_1d

from .._crossfit import N_JOBS, check_cv_splits, fit_out_of_fold
from .._validation import validate_params
from ..decomposition import UncertaintyDecomposition
from .._protocol import check_has_uncertainty, predict_uncertainty

__all__ = [
    "out_of_fold_uncertainty",
    "noise_scores",
    "LabelNoiseReport",
    "rank_label_noise",
    "label_noise_report",
    "filter_label_noise",
]

_NORMALIZERS = ("data", "total", "none")


def out_of_fold_uncertainty(estimator, X, y, *, cv=5, random_state=None, fit_params=None, n_jobs=None):
    """Out-of-fold ``predict_uncertainty`` of K-fold refits of a clone of ``estimator``.

    Like :func:`sklearn.model_selection.cross_val_predict`, but keeping all components of
    the :class:`~bayesrisk.decomposition.UncertaintyDecomposition`.

    Parameters
    ----------
    estimator : estimator with ``fit`` and ``predict_uncertainty``
        Cloned for every fold; the original is not fitted.
    X : array-like of shape (n_samples, n_features)
    y : array-like of shape (n_samples,)
    cv : int, cross-validation splitter or iterable of (train, test) pairs, default=5
        An int means ``KFold(cv, shuffle=True, random_state=random_state)``. Every sample
        must be in exactly one test fold.
    random_state : int, RandomState or None, default=None
        Shuffling of the default K-fold.
    fit_params : dict or None
        Passed to every ``fit`` (arrays of one value per sample subset to the fold's
        training rows).
    n_jobs : int or None, default=None
        The fold models fitted in parallel (joblib, threads preferred); ``None``: one at a
        time unless a ``joblib.parallel_config`` says otherwise.

    Returns
    -------
    UncertaintyDecomposition
        ``mean``, ``data`` and ``model`` of shape (n_samples,), each from the fold in which
        the sample was held out. ``data``/``model`` are ``None`` if the estimator has none.

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.ensemble import RandomForestRegressor
    >>> from bayesrisk.tools.curation import out_of_fold_uncertainty
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-2, 2, (120, 1)); y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=120)
    >>> est = BayesRiskRegressor(RandomForestRegressor(10, random_state=0),
    ...                          nuq=NUQKernelRegressor(bandwidth="scott", n_neighbors=40))
    >>> oof = out_of_fold_uncertainty(est, X, y, cv=3)
    >>> oof.mean.shape, oof.data.shape
    ((120,), (120,))
    """
    check_has_uncertainty(estimator)  # a Pipeline: its final step, as the scorers unwrap it
    y = column_or_1d(y, warn=True)
    check_consistent_length(X, y)
    n = len(y)
    validate_params(SimpleNamespace(n_jobs=n_jobs), {"n_jobs": N_JOBS})
    splits = check_cv_splits(cv, X, y, random_state=random_state, partition=True)
    _, results = fit_out_of_fold(estimator, X, y, splits, predict=predict_uncertainty,
                                 fit_params=fit_params, n_jobs=n_jobs)
    parts = {"mean": np.full(n, np.nan), "data": np.full(n, np.nan), "model": np.full(n, np.nan)}
    missing = set()
    for (_, test), res in zip(splits, results):
        for name in parts:
            value = getattr(res, name)
            if value is None:
                missing.add(name)
            else:
                parts[name][test] = np.asarray(value, dtype=np.float64).reshape(len(test))
    return UncertaintyDecomposition(
        mean=parts["mean"],
        data=None if "data" in missing else parts["data"],
        model=None if "model" in missing else parts["model"],
    )


def noise_scores(y, decomposition, *, normalize="data", floor=1e-6):
    """Per-sample noise score ``|y - mean| / sqrt(variance)``.

    Parameters
    ----------
    y : array-like of any shape
        Observed labels, target units.
    decomposition : UncertaintyDecomposition
        Predictions of the same shape (out-of-fold for a fair score).
    normalize : {"data", "total", "none"}, default="data"
        Variance that scales the residual: ``U_d`` ("data", the recommended score),
        ``U_d + tau^2`` ("total") or none (plain absolute residual, the baseline).
    floor : float, default=1e-6
        Relative variance floor: variances below ``floor * median(variance)`` are raised to
        it, so a (near-)zero predicted variance does not give an infinite score.

    Returns
    -------
    ndarray, shape of ``y``
        Unitless for "data"/"total", target units for "none". Larger = more suspicious.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.decomposition import UncertaintyDecomposition
    >>> from bayesrisk.tools.curation import noise_scores
    >>> res = UncertaintyDecomposition(mean=np.zeros(2), data=np.array([4.0, 0.25]))
    >>> noise_scores(np.array([1.0, 1.0]), res).tolist()   # same residual, different noise
    [0.5, 2.0]
    """
    if normalize not in _NORMALIZERS:
        raise ValueError(f"normalize must be one of {_NORMALIZERS}, got {normalize!r}")
    y = np.asarray(y, dtype=np.float64)
    mean = np.asarray(decomposition.mean, dtype=np.float64)
    if y.shape != mean.shape:
        raise ValueError(f"y has shape {y.shape} but the predictions have shape {mean.shape}")
    resid = np.abs(y - mean)
    if normalize == "none":
        return resid
    var = np.asarray(decomposition.get(normalize), dtype=np.float64)
    if np.any(var < 0) or np.any(np.isnan(var)):
        raise ValueError(f"the {normalize!r} variance has negative or NaN values")
    if not floor >= 0:
        raise ValueError(f"floor must be >= 0, got {floor!r}")
    positive = var[var > 0]
    low = floor * (np.median(positive) if positive.size else 1.0)
    return resid / np.sqrt(np.maximum(var, max(low, np.finfo(float).tiny)))


@dataclass(frozen=True)
class LabelNoiseReport:
    """Training samples ranked by how suspicious their label is.

    Attributes
    ----------
    order : ndarray of int, shape (n_samples,)
        Sample indices, most suspicious first.
    score : ndarray of shape (n_samples,)
        Noise score of each sample (original order); see :func:`noise_scores`.
    residual : ndarray of shape (n_samples,)
        Out-of-fold ``y - yhat``, target units.
    data_std : ndarray of shape (n_samples,) or None
        Out-of-fold ``sqrt(U_d)``, target units.
    normalize : str
        Which variance scaled the residual.
    """

    order: np.ndarray
    score: np.ndarray
    residual: np.ndarray
    data_std: np.ndarray | None
    normalize: str

    def __len__(self) -> int:
        return len(self.order)

    def top(self, fraction=None, n=None) -> np.ndarray:
        """Indices of the most suspicious ``n`` samples (or share ``fraction``), ranked."""
        return self.order[: self._count(fraction, n)]

    def _count(self, fraction, n):
        if (fraction is None) == (n is None):
            raise ValueError("pass exactly one of fraction or n")
        if n is not None:
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= len(self):
                raise ValueError(f"n must be an integer in [0, {len(self)}], got {n!r}")
            return int(n)
        if not 0.0 <= float(fraction) <= 1.0:
            raise ValueError(f"fraction must lie in [0, 1], got {fraction!r}")
        return int(round(float(fraction) * len(self)))

    def keep(self, fraction=None, n=None, threshold=None) -> np.ndarray:
        """Sorted indices of the samples to keep after dropping the most suspicious ones.

        Pass one of: ``fraction`` (share to drop), ``n`` (number to drop) or ``threshold``
        (drop samples with ``score > threshold``).
        """
        if threshold is not None:
            if fraction is not None or n is not None:
                raise ValueError("pass only one of fraction, n or threshold")
            thr = float(threshold)
            if np.isnan(thr):
                raise ValueError("threshold is NaN: no score is above or below it; give a number")
            return np.flatnonzero(~(self.score > thr))
        drop = self.top(fraction=fraction, n=n)
        keep = np.ones(len(self), bool)
        keep[drop] = False
        return np.flatnonzero(keep)

    def precision_recall(self, is_noisy, fraction=None, n=None):
        """Precision and recall of the top of the ranking against known noisy labels.

        Parameters
        ----------
        is_noisy : bool array-like of shape (n_samples,)
        fraction, n : share or number of top-ranked samples flagged (default: the true
            noisy count, where precision equals recall).

        Returns
        -------
        precision, recall : float
        """
        truth = np.asarray(is_noisy, dtype=bool)
        if truth.shape != self.score.shape:
            raise ValueError(f"is_noisy has shape {truth.shape}, expected {self.score.shape}")
        if fraction is None and n is None:
            n = int(truth.sum())
        flagged = self.top(fraction=fraction, n=n)
        hits = int(truth[flagged].sum())
        precision = hits / len(flagged) if len(flagged) else float("nan")
        recall = hits / int(truth.sum()) if truth.any() else float("nan")
        return precision, recall

    def to_markdown(self, n=10) -> str:
        """Markdown table of the ``n`` most suspicious samples."""
        rows = ["| rank | index | score | residual | data std |", "|---:|---:|---:|---:|---:|"]
        for rank, i in enumerate(self.order[: int(n)], start=1):
            std = "" if self.data_std is None else f"{self.data_std[i]:.4g}"
            rows.append(f"| {rank} | {i} | {self.score[i]:.3f} | {self.residual[i]:+.4g} | {std} |")
        return "\n".join(rows)


def label_noise_report(y, decomposition, *, normalize="data", floor=1e-6) -> LabelNoiseReport:
    """Rank samples by their noise score from out-of-fold predictions already made.

    What :func:`rank_label_noise` returns, without its refits: for one set of out-of-fold
    predictions (:func:`out_of_fold_uncertainty`) ranked under several ``normalize`` choices.

    Parameters
    ----------
    y : array-like of shape (n_samples,)
        Labels, target units.
    decomposition : UncertaintyDecomposition
        Out-of-fold ``mean`` and variances of each sample.
    normalize : {"data", "total", "none"}, default="data"
        See :func:`noise_scores`.
    floor : float, default=1e-6
        Relative variance floor, see :func:`noise_scores`.

    Returns
    -------
    LabelNoiseReport

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.decomposition import UncertaintyDecomposition
    >>> oof = UncertaintyDecomposition(mean=np.zeros(4), data=np.array([1.0, 1.0, 4.0, 1.0]))
    >>> label_noise_report(np.array([0.5, -3.0, 3.0, 0.1]), oof).order.tolist()
    [1, 2, 0, 3]
    """
    return _report(y, decomposition, normalize, floor)


def _report(y, res, normalize, floor):
    score = noise_scores(y, res, normalize=normalize, floor=floor)
    order = np.argsort(-score, kind="stable")
    data_std = None if res.data is None else np.sqrt(np.maximum(res.data, 0.0))
    return LabelNoiseReport(order=order, score=score, residual=np.asarray(y, float) - res.mean,
                            data_std=data_std, normalize=normalize)


def rank_label_noise(estimator, X, y, *, normalize="data", cv=5, random_state=None, floor=1e-6,
                     fit_params=None, n_jobs=None) -> LabelNoiseReport:
    """Rank training samples by their out-of-fold residual relative to the data uncertainty.

    Parameters
    ----------
    estimator : estimator with ``fit`` and ``predict_uncertainty``
        E.g. ``BayesRiskRegressor(RandomForestRegressor())`` or
        ``OrdinalDistributionRegressor``; cloned for every fold.
    X : array-like of shape (n_samples, n_features)
    y : array-like of shape (n_samples,)
    normalize : {"data", "total", "none"}, default="data"
        See :func:`noise_scores`; "none" ranks by the plain residual (baseline).
    cv, random_state, fit_params, n_jobs : see :func:`out_of_fold_uncertainty`.
    floor : float, default=1e-6
        Relative variance floor, see :func:`noise_scores`.

    Returns
    -------
    LabelNoiseReport

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.ensemble import RandomForestRegressor
    >>> from bayesrisk.tools.curation import rank_label_noise
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-2, 2, (200, 1)); y = np.sin(2 * X[:, 0]) + 0.05 * rng.normal(size=200)
    >>> y[:5] += 3.0                                   # five wrong labels
    >>> est = BayesRiskRegressor(RandomForestRegressor(20, min_samples_leaf=5, random_state=0),
    ...                          nuq=NUQKernelRegressor(bandwidth="scott", n_neighbors=40),
    ...                          data_uncertainty="nuq")
    >>> report = rank_label_noise(est, X, y, cv=4, random_state=0)
    >>> sorted(report.top(n=5).tolist())
    [0, 1, 2, 3, 4]
    """
    y = column_or_1d(y, warn=True).astype(np.float64)
    res = out_of_fold_uncertainty(estimator, X, y, cv=cv, random_state=random_state,
                                  fit_params=fit_params, n_jobs=n_jobs)
    return _report(y, res, normalize, floor)


def filter_label_noise(estimator, X, y, *, fraction=None, threshold=None, normalize="data",
                       cv=5, random_state=None, n_jobs=None) -> np.ndarray:
    """Indices of the training samples to keep after dropping suspicious labels.

    Parameters
    ----------
    fraction : float in [0, 1] or None
        Drop this share of the samples with the highest noise score.
    threshold : float or None
        Or drop the samples with score above it (e.g. 4: a residual of four data stds).
    Other parameters as in :func:`rank_label_noise`.

    Returns
    -------
    ndarray of int
        Sorted indices into ``X``/``y``; refit on ``X[keep], y[keep]``.
    """
    if (fraction is None) == (threshold is None):
        raise ValueError("pass exactly one of fraction or threshold")
    report = rank_label_noise(estimator, X, y, normalize=normalize, cv=cv, random_state=random_state,
                              n_jobs=n_jobs)
    return report.keep(fraction=fraction) if threshold is None else report.keep(threshold=threshold)
