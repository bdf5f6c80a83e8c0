"""Adapter for a user neighbour object with a scikit-learn-style ``kneighbors``."""
from __future__ import annotations

import copy

import numpy as np

from .base import _check_k, _sort_rows, exact_sq_dist


class CustomNeighbors:
    """Adapter for a user neighbour object (e.g. a faiss or annoy wrapper).

    The object needs ``kneighbors(X, n_neighbors) -> (dist, idx)`` in the
    scikit-learn convention; ``fit(X)`` is called when present (on a copy:
    ``sklearn.base.clone`` for estimators, ``copy.deepcopy`` otherwise). Only
    ``idx`` is used: distances are recomputed as exact squared Euclidean
    distances, so an approximate search gives approximate neighbours but exact
    kernel weights for them.

    Parameters
    ----------
    obj : object with ``kneighbors``

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.neighbors import NearestNeighbors
    >>> X = np.arange(6.0).reshape(3, 2)
    >>> CustomNeighbors(NearestNeighbors()).fit(X).kneighbors(X[:1], 1)[1].tolist()
    [[0]]
    """

    def __init__(self, obj):
        self.obj = obj

    def fit(self, X):
        self._X = np.ascontiguousarray(X, dtype=np.float64)
        self.n_samples_ = len(self._X)
        if hasattr(self.obj, "get_params"):
            from sklearn.base import clone

            obj = clone(self.obj)
        else:
            obj = copy.deepcopy(self.obj)
        if hasattr(obj, "fit"):
            obj.fit(self._X)
        self.obj_ = obj
        return self

    def kneighbors(self, Q, k):
        """See :meth:`TorchBruteForce.kneighbors`."""
        _check_k(k, self.n_samples_)
        res = self.obj_.kneighbors(Q, n_neighbors=k)
        idx = res[1] if isinstance(res, tuple) else res
        idx = np.asarray(idx, dtype=np.int64)
        if idx.shape != (len(Q), k) or idx.min() < 0 or idx.max() >= self.n_samples_:
            raise ValueError(
                f"the neighbours object returned indices of shape {idx.shape} or out of "
                f"range; expected shape {(len(Q), k)} with values in [0, {self.n_samples_})"
            )
        return _sort_rows(exact_sq_dist(Q, self._X, idx), idx, k)
