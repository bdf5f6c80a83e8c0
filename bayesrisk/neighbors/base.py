"""What every neighbour backend shares: exact float64 squared distances, sorted rows, the k check."""
from __future__ import annotations

import numpy as np


def exact_sq_dist(Q, X, idx, block=256):
    """Squared distances ``||Q[i] - X[idx[i, j]]||^2`` in float64, computed directly.

    Parameters
    ----------
    Q : ndarray of shape (n_queries, n_features)
    X : ndarray of shape (n_samples, n_features)
    idx : int ndarray of shape (n_queries, k)
    block : int, default=256
        Queries per step (memory ``block * k * n_features`` floats).

    Returns
    -------
    sq_dist : ndarray of shape (n_queries, k), float64
    """
    Q = np.asarray(Q, dtype=np.float64)
    out = np.empty(idx.shape, dtype=np.float64)
    for s in range(0, len(Q), block):
        diff = X[idx[s:s + block]] - Q[s:s + block, None, :]
        out[s:s + block] = np.einsum("ijk,ijk->ij", diff, diff)
    return out


def _sort_rows(sq_dist, idx, k):
    order = np.argsort(sq_dist, axis=1, kind="stable")[:, :k]
    return (np.take_along_axis(sq_dist, order, axis=1),
            np.take_along_axis(idx, order, axis=1))


def _check_k(k, n_samples):
    if not (isinstance(k, (int, np.integer)) and 1 <= k <= n_samples):
        raise ValueError(
            f"n_neighbors must be an integer in [1, n_samples={n_samples}], got {k!r}"
        )


def int_seed(random_state) -> int:
    """An int seed from ``random_state``: an int as is, else one drawn from it (None: fresh)."""
    if isinstance(random_state, (int, np.integer)) and not isinstance(random_state, bool):
        return int(random_state)
    from sklearn.utils import check_random_state

    return int(check_random_state(random_state).randint(0, 2**31 - 1))
