"""scikit-learn's ``NearestNeighbors`` (kd_tree, ball_tree, brute) behind the backend interface."""
from __future__ import annotations

import numpy as np

from .base import _check_k, _sort_rows, exact_sq_dist


class SklearnNeighbors:
    """scikit-learn ``NearestNeighbors`` behind the backend interface.

    Parameters
    ----------
    algorithm : {"kd_tree", "ball_tree", "brute"}, default="kd_tree"
    leaf_size : int, default=30
    n_jobs : int or None, default=None

    Examples
    --------
    >>> import numpy as np
    >>> X = np.arange(6.0).reshape(3, 2)
    >>> SklearnNeighbors().fit(X).kneighbors(X[:1], 2)[1].tolist()
    [[0, 1]]
    """

    def __init__(self, algorithm="kd_tree", leaf_size=30, n_jobs=None):
        self.algorithm = algorithm
        self.leaf_size = leaf_size
        self.n_jobs = n_jobs

    def fit(self, X):
        from sklearn.neighbors import NearestNeighbors

        self._X = np.ascontiguousarray(X, dtype=np.float64)
        self.n_samples_ = len(self._X)
        self._nn = NearestNeighbors(algorithm=self.algorithm, leaf_size=self.leaf_size,
                                    n_jobs=self.n_jobs).fit(self._X)
        return self

    def kneighbors(self, Q, k):
        """See :meth:`TorchBruteForce.kneighbors`."""
        _check_k(k, self.n_samples_)
        idx = self._nn.kneighbors(Q, n_neighbors=k, return_distance=False)
        return _sort_rows(exact_sq_dist(Q, self._X, idx), idx, k)
