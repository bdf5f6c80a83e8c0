"""Cross-fitting: the out-of-fold loop of the meta-estimators and tools, written once.

Four places fit one clone of an estimator per fold and use its outputs on the held-out rows:
:class:`~bayesrisk.calibration.CalibratedUncertaintyRegressor` (``cv="split"`` is one fold,
cross-fitting / CV+ K folds), :class:`~bayesrisk.meta.BayesRiskRegressor`'s residual folds
(``nuq_target="residual"``: the out-of-fold residuals and the choice of
``residual_neighbors``), :func:`bayesrisk.tools.curation.out_of_fold_uncertainty` and the
regions of :class:`bayesrisk.experimental.ShiftHoldoutCalibratedRegressor`. They share

- :func:`check_cv_splits`: a ``cv`` (an int, a splitter, an iterable of ``(train, test)``
  pairs) as a list of checked integer index pairs. An int ``K`` is the library's one int to
  splitter conversion: ``KFold(K, shuffle=True, random_state=random_state)``;
- :func:`fit_out_of_fold`: one clone fitted per pair and its outputs on the pair's test rows,
  the pairs in parallel through joblib (``n_jobs``; threads preferred, as the library's other
  joblib calls, so the fitted clones come back without pickling; ``joblib.parallel_config``
  chooses another backend).

Rows are taken with scikit-learn's ``_safe_indexing``, so a DataFrame reaches the estimator
as a DataFrame (columns by name); per-sample fit parameters (arrays with one value per row of
``X``, such as ``sample_weight``) are subset to a fold's training rows, as ``cross_validate``
does.
"""
from __future__ import annotations

import numbers

import numpy as np
from joblib import Parallel, delayed
from sklearn.base import clone
from sklearn.model_selection import KFold
from sklearn.utils import _safe_indexing
from sklearn.utils.validation import _check_method_params, _num_samples

from ._validation import Constraint

__all__ = ["N_JOBS", "check_cv_splits", "fit_out_of_fold"]

#: the ``_param_constraints`` entry of an ``n_jobs`` parameter (joblib's convention)
N_JOBS = [None, Constraint(lambda j: isinstance(j, numbers.Integral) and not isinstance(j, (bool, np.bool_))
                           and j != 0, "a non-zero integer (-1 for all cores)")]


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _fold_indices(name, idx, n):
    """One side of a split as an int array in ``[0, n)`` (negative indices wrapped, a boolean
    mask converted), or a clear error."""
    arr = np.asarray(idx)
    if arr.dtype == bool:
        if arr.shape != (n,):
            raise ValueError(f"{name} is a boolean mask of shape {arr.shape}; expected ({n},)")
        return np.flatnonzero(arr)
    if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise ValueError(f"{name} must be a 1-D array of integer row indices, got dtype {arr.dtype} "
                         f"and shape {arr.shape}")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < -n or arr.max() >= n):
        raise ValueError(f"{name} holds index {int(arr.max() if arr.max() >= n else arr.min())} outside "
                         f"the {n} samples")
    return arr % n


def check_cv_splits(cv, X, y=None, groups=None, *, random_state=None, partition=False):
    """The ``(train, test)`` pairs of ``cv`` on ``X``, each checked.

    Parameters
    ----------
    cv : int >= 2, CV splitter or iterable of (train, test) pairs
        An int ``K``: ``KFold(K, shuffle=True, random_state=random_state)``. A splitter (an
        object with ``split``): ``cv.split(X, y, groups)``. An iterable: its pairs as given
        (integer row indices or boolean masks).
    X : array-like or DataFrame
        Only its number of rows is used (and whatever a splitter reads of it).
    y, groups : array-like of shape (n_samples,) or None
        Passed to a splitter's ``split``. ``groups`` is refused with an int or an iterable
        ``cv``, which would ignore them.
    random_state : int, RandomState instance or None
        The shuffling of an int ``cv`` (a RandomState instance is drawn from).
    partition : bool, default=False
        Also require every row to be in exactly one test fold (the out-of-fold outputs then
        cover all rows).

    Returns
    -------
    list of (ndarray of int, ndarray of int)
        The pairs with a non-empty test part, in the splitter's order. Train and test of a
        pair are disjoint and the test parts of different pairs are disjoint.
    """
    n = _num_samples(X)
    if _is_int(cv):
        if groups is not None:
            raise ValueError(f"groups are used by a group-aware splitter only: pass cv=GroupKFold({cv}) "
                             f"(cv={cv} shuffles rows into folds and would ignore the groups)")
        if cv < 2:
            raise ValueError(f"cv must be >= 2 folds, got {cv}")
        if cv > n:
            raise ValueError(f"cv={cv} folds but only {n} samples")
        raw = KFold(int(cv), shuffle=True, random_state=random_state).split(X, y)
    elif isinstance(cv, (str, bytes, bool, np.bool_)) or not hasattr(cv, "split") and not hasattr(cv, "__iter__"):
        raise ValueError("cv must be an int >= 2, a CV splitter (an object with split) or an iterable "
                         f"of (train, test) index arrays, got {cv!r}")
    elif hasattr(cv, "split"):
        raw = cv.split(X, y, groups)
    else:
        if groups is not None:
            raise ValueError("groups cannot be used with explicit (train, test) splits: they are used as given")
        raw = cv
    splits = []
    for k, pair in enumerate(raw):
        try:
            train, test = pair
        except (TypeError, ValueError):
            raise ValueError(f"cv split {k} is not a (train, test) pair of index arrays") from None
        train = _fold_indices(f"cv split {k}'s train", train, n)
        test = _fold_indices(f"cv split {k}'s test", test, n)
        both = np.intersect1d(train, test)
        if both.size:
            raise ValueError(
                f"cv split {k}: {both.size} rows are in both train and test (e.g. row {int(both[0])}); "
                "an out-of-fold output of a row the model was fitted on is an in-sample one")
        if len(test) and not len(train):
            raise ValueError(f"cv split {k} has an empty training part")
        if len(test):
            splits.append((train, test))
    held = np.bincount(np.concatenate([test for _, test in splits] or [np.zeros(0, np.int64)]),
                       minlength=n)
    if partition and np.any(held != 1):
        raise ValueError(
            f"cv must put every sample in exactly one test fold; {int(np.sum(held == 0))} samples "
            f"are never and {int(np.sum(held > 1))} more than once held out")
    if not splits:
        raise ValueError(f"the splitter {cv!r} produced no test folds")
    if np.any(held > 1):
        raise ValueError(
            f"the cv test folds overlap: {int(np.sum(held > 1))} rows are held out more than once "
            f"(e.g. row {int(np.argmax(held > 1))}); out-of-fold outputs (CV+) need disjoint test folds")
    return splits


def _fit_fold(estimator, X, y, train, test, fit_params, predict):
    est = clone(estimator).fit(_safe_indexing(X, train), _safe_indexing(y, train),
                               **_check_method_params(X, fit_params, indices=train))
    X_test = _safe_indexing(X, test)
    return est, (est.predict(X_test) if predict is None else predict(est, X_test))


def fit_out_of_fold(estimator, X, y, splits, *, predict=None, fit_params=None, n_jobs=None):
    """Fit a clone of ``estimator`` on each split's training rows and apply ``predict`` to its
    test rows.

    Parameters
    ----------
    estimator : estimator
        Cloned for every split; not fitted itself.
    X : array-like or DataFrame of shape (n_samples, ...)
        Rows taken with ``_safe_indexing`` (a DataFrame stays one).
    y : ndarray of shape (n_samples,)
    splits : list of (train, test) integer index arrays
        E.g. from :func:`check_cv_splits`.
    predict : callable or None, default=None
        ``predict(fitted, X_test)``, its result is the split's output; ``None``:
        ``fitted.predict(X_test)``. A module-level function for process backends.
    fit_params : dict or None, default=None
        Keyword arguments of every ``fit``; an array with one value per row of ``X`` (e.g.
        ``sample_weight``) is subset to the training rows.
    n_jobs : int or None, default=None
        joblib's ``n_jobs`` over the splits (threads preferred; ``None``: one at a time unless
        a ``joblib.parallel_config`` says otherwise).

    Returns
    -------
    estimators : list of estimators
        The fitted clones, one per split, in the order of ``splits``.
    outputs : list
        ``predict(estimators[k], X[test_k])`` for each split ``k``.
    """
    fit_params = {} if fit_params is None else fit_params
    results = Parallel(n_jobs=n_jobs, prefer="threads")(
        delayed(_fit_fold)(estimator, X, y, train, test, fit_params, predict) for train, test in splits)
    return [est for est, _ in results], [out for _, out in results]
