"""Active learning: choose what to label next by the model uncertainty.

The model (epistemic) uncertainty ``tau^2`` is large where the training data are thin;
labelling there reduces the error the most, whereas the data uncertainty ``U_d`` is large
where labels are noisy and extra labels help little. :func:`rank_for_labeling` ranks a
pool of unlabelled inputs by one component (or at random, the baseline) and
:func:`active_learning_curve` runs the refit--rank--add loop and records the test error.

Rankings only use the order of the scores, so the constant scale of ``tau^2`` does not
matter.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from sklearn.base import clone
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_consistent_length, column_or_1d

from .._protocol import predict_uncertainty

__all__ = [
    "ACQUISITION_KINDS",
    "acquisition_scores",
    "rank_for_labeling",
    "check_top_n",
    "ActiveLearningHistory",
    "active_learning_curve",
]

#: ``by`` values: an uncertainty component, or "random" (the baseline)
ACQUISITION_KINDS = ("model", "total", "data", "model_bound", "std", "random")
_ERRORS = ("mae", "rmse")


def _check_by(by):
    if by not in ACQUISITION_KINDS:
        raise ValueError(f"by must be one of {ACQUISITION_KINDS}, got {by!r}")


def acquisition_scores(estimator, X_pool, by="model", random_state=None) -> np.ndarray:
    """Per-sample acquisition score of a pool (larger = label first).

    Parameters
    ----------
    estimator : fitted estimator with ``predict_uncertainty`` (a ``Pipeline`` is unwrapped)
    X_pool : array-like of shape (n_pool, n_features)
    by : {"model", "total", "data", "model_bound", "std", "random"}, default="model"
        Uncertainty component; "random" gives i.i.d. uniform scores.
    random_state : int, RandomState or None
        Only for ``by="random"``.

    Returns
    -------
    ndarray of shape (n_pool,)
        The component in its own units (variance for "model", "total", "data").
    """
    _check_by(by)
    n = len(X_pool)
    if n == 0:
        raise ValueError("X_pool is empty")
    if by == "random":
        return check_random_state(random_state).uniform(size=n)
    res = predict_uncertainty(estimator, X_pool)
    score = np.asarray(res.get(by), dtype=np.float64).reshape(n)
    if np.any(np.isnan(score)):
        raise ValueError(f"the {by!r} uncertainty of the pool has {int(np.isnan(score).sum())} NaN values")
    return score


def _diverse_top(X_pool, score, n, factor, random_state):
    """Top-``n`` spread out: k-means (n clusters) on the ``factor * n`` best candidates'
    standardised features, the best-scoring candidate of each cluster (Zhdanov 2019)."""
    from sklearn.cluster import KMeans
    from sklearn.preprocessing import StandardScaler

    order = np.argsort(-score, kind="stable")
    m = min(len(order), max(n, int(factor * n)))
    cand = order[:m]
    if m <= n or n <= 1:
        return order[:n]
    Z = np.asarray(X_pool, dtype=np.float64)[cand].reshape(m, -1)
    Z = StandardScaler().fit_transform(Z)
    labels = KMeans(n_clusters=n, n_init=3, random_state=check_random_state(random_state).randint(2**31 - 1)
                    ).fit_predict(Z)
    picks = [cand[labels == c][0] for c in np.unique(labels)]  # cand is sorted by score
    if len(picks) < n:  # duplicate points can leave clusters empty: fill by score
        rest = [i for i in cand if i not in set(picks)]
        picks += rest[: n - len(picks)]
    picks = np.array(picks)
    return picks[np.argsort(-score[picks], kind="stable")]


def check_top_n(n, size):
    """``n`` of a "top n" request: an integer in ``[0, size]`` (more than there are is refused,
    never silently truncated). Returns it as an int."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= size:
        raise ValueError(f"n must be an integer in [0, {size}] (the number of candidates), got {n!r}")
    return int(n)


def rank_for_labeling(estimator, X_pool, by="model", n=None, *, batch="top", diversity_factor=10,
                      random_state=None) -> np.ndarray:
    """Indices of the pool samples to label next, most informative first.

    Parameters
    ----------
    estimator : fitted estimator with ``predict_uncertainty``
    X_pool : array-like of shape (n_pool, n_features)
        Unlabelled candidates.
    by : {"model", "total", "data", "model_bound", "std", "random"}, default="model"
        Ranking score, see :func:`acquisition_scores`. "model" (``tau^2``) targets inputs
        unlike the training set; "data" is included for comparison (it favours noisy
        regions, which rarely pays off). With few labels in several dimensions the inputs
        unlike the training set are mostly the corners of the input space, and labelling
        them can lose to random labelling (friedman1 in docs/uncertainty_tools.md
        section 3).
    n : int or None
        Return the top ``n`` only (default: the whole ranking).
    batch : {"top", "diverse"}, default="top"
        How ``n`` samples are chosen: the ``n`` highest scores, or ("diverse") one per
        k-means cluster of the ``diversity_factor * n`` highest-scoring candidates (on
        standardised ``X_pool``), which avoids a batch of near-duplicates from one
        unexplored region. Ignored for ``by="random"`` and without ``n``.
    diversity_factor : float >= 1, default=10
        Candidate pool size of ``batch="diverse"``, in multiples of ``n``.
    random_state : int, RandomState or None
        For ``by="random"`` and the k-means of ``batch="diverse"``; ties in the scores are
        broken by index.

    Returns
    -------
    ndarray of int of shape (n,) or (n_pool,)

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.linear_model import Ridge
    >>> from bayesrisk.tools.acquisition import rank_for_labeling
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(0, 1, (100, 1)); y = X[:, 0] + 0.1 * rng.normal(size=100)
    >>> est = BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor(bandwidth=0.1, n_neighbors=50)).fit(X, y)
    >>> pool = np.array([[0.5], [3.0], [0.2]])
    >>> rank_for_labeling(est, pool, by="model", n=1).tolist()   # the input far from the data
    [1]
    """
    if batch not in ("top", "diverse"):
        raise ValueError(f"batch must be 'top' or 'diverse', got {batch!r}")
    if not float(diversity_factor) >= 1:
        raise ValueError(f"diversity_factor must be >= 1, got {diversity_factor!r}")
    rng = check_random_state(random_state)
    score = acquisition_scores(estimator, X_pool, by=by, random_state=rng)
    order = np.argsort(-score, kind="stable")
    if n is None:
        return order
    check_top_n(n, len(order))
    if batch == "diverse" and by != "random":
        return _diverse_top(X_pool, score, int(n), float(diversity_factor), rng)
    return order[: int(n)]


@dataclass
class ActiveLearningHistory:
    """Record of an active-learning run.

    Attributes
    ----------
    by : str
        The acquisition score.
    n_labeled : ndarray of int, shape (n_rounds + 1,)
        Labelled-set size at each evaluation (before the first batch and after each).
    test_error : ndarray of shape (n_rounds + 1,)
        Test error of the estimator refitted on that set (target units).
    chosen : list of ndarray of int
        Pool indices added in each round.
    """

    by: str
    n_labeled: np.ndarray
    test_error: np.ndarray
    chosen: list = field(default_factory=list)

    def to_markdown(self) -> str:
        rows = [f"| labelled | test error ({self.by}) |", "|---:|---:|"]
        rows += [f"| {n} | {e:.4f} |" for n, e in zip(self.n_labeled, self.test_error)]
        return "\n".join(rows)


def _error(y_true, y_pred, error):
    diff = np.asarray(y_pred, dtype=np.float64).reshape(len(y_true)) - y_true
    return float(np.mean(np.abs(diff))) if error == "mae" else float(np.sqrt(np.mean(diff * diff)))


def active_learning_curve(estimator, X_labeled, y_labeled, X_pool, y_pool, X_test, y_test, *,
                          by="model", batch_size=10, n_rounds=5, batch="top", error="mae",
                          random_state=None, fit_params=None) -> ActiveLearningHistory:
    """Refit on the labelled set, rank the pool, add the top batch; repeat.

    In every round a fresh clone of ``estimator`` is fitted on the labelled samples plus
    all additions so far (``y_pool`` plays the oracle annotator), its test error is
    recorded, and the ``batch_size`` highest-scoring pool samples are added.

    Parameters
    ----------
    estimator : unfitted estimator with ``fit`` and ``predict_uncertainty``
    X_labeled, y_labeled : arrays of shape (n_labeled, n_features), (n_labeled,)
        Initial labelled set.
    X_pool, y_pool : arrays of shape (n_pool, n_features), (n_pool,)
        Candidates and their (hidden) labels.
    X_test, y_test : arrays of shape (n_test, n_features), (n_test,)
        Evaluation set.
    by : {"model", "total", "data", "model_bound", "std", "random"}, default="model"
    batch_size : int, default=10
        Samples added per round.
    n_rounds : int, default=5
        Rounds of additions (the pool must hold ``batch_size * n_rounds`` samples).
    batch : {"top", "diverse"}, default="top"
        Batch selection, see :func:`rank_for_labeling`.
    error : {"mae", "rmse"}, default="mae"
    random_state : int, RandomState or None
        For ``by="random"``.
    fit_params : dict or None
        Passed to every ``fit``.

    Returns
    -------
    ActiveLearningHistory

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.ensemble import RandomForestRegressor
    >>> from bayesrisk.tools.acquisition import active_learning_curve
    >>> from bayesrisk.meta import BayesRiskRegressor
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-3, 3, (300, 1)); y = np.sin(X[:, 0])
    >>> est = BayesRiskRegressor(RandomForestRegressor(10, random_state=0),
    ...                          nuq=NUQKernelRegressor(bandwidth="scott", n_neighbors=20))
    >>> hist = active_learning_curve(est, X[:10], y[:10], X[10:200], y[10:200], X[200:], y[200:],
    ...                              by="model", batch_size=10, n_rounds=2)
    >>> hist.n_labeled.tolist()
    [10, 20, 30]
    """
    _check_by(by)
    if error not in _ERRORS:
        raise ValueError(f"error must be one of {_ERRORS}, got {error!r}")
    for name, value in (("batch_size", batch_size), ("n_rounds", n_rounds)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    X_lab, X_pool, X_test = (np.asarray(a) for a in (X_labeled, X_pool, X_test))
    y_lab, y_pool, y_test = (column_or_1d(a).astype(np.float64) for a in (y_labeled, y_pool, y_test))
    check_consistent_length(X_lab, y_lab)
    check_consistent_length(X_pool, y_pool)
    check_consistent_length(X_test, y_test)
    for name, values in (("y_labeled", y_lab), ("y_pool", y_pool), ("y_test", y_test)):
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name} has {int(np.sum(~np.isfinite(values)))} NaN or infinite labels; "
                             "the test error (and the refits) need finite labels")
    if len(X_lab) == 0:
        raise ValueError("the initial labelled set is empty")
    if batch_size * n_rounds > len(X_pool):
        raise ValueError(
            f"the pool has {len(X_pool)} samples, fewer than batch_size * n_rounds = "
            f"{batch_size * n_rounds}"
        )
    rng = check_random_state(random_state)
    remaining = np.arange(len(X_pool))
    added = np.empty(0, dtype=int)
    sizes, errors, chosen = [], [], []
    for round_ in range(n_rounds + 1):
        X_fit = np.concatenate([X_lab, X_pool[added]])
        y_fit = np.concatenate([y_lab, y_pool[added]])
        est = clone(estimator).fit(X_fit, y_fit, **(fit_params or {}))
        sizes.append(len(y_fit))
        errors.append(_error(y_test, est.predict(X_test), error))
        if round_ == n_rounds:
            break
        pick = remaining[rank_for_labeling(est, X_pool[remaining], by=by, n=batch_size, batch=batch,
                                           random_state=rng)]
        chosen.append(pick)
        added = np.concatenate([added, pick])
        remaining = np.setdiff1d(remaining, pick, assume_unique=True)
    return ActiveLearningHistory(by=by, n_labeled=np.array(sizes), test_error=np.array(errors),
                                 chosen=chosen)
