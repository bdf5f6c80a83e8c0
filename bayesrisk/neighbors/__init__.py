"""k-nearest-neighbour search backends used by NUQ (exact, and approximate: torch IVF or faiss).

All backends share one small interface::

    index = Backend(...).fit(X)               # X: (n_samples, n_features)
    sq_dist, idx = index.kneighbors(Q, k)     # both (n_queries, k), sorted ascending

``sq_dist`` are **squared Euclidean** distances in float64, recomputed exactly
from the selected indices (``sum((q - x)**2)``, no cancellation), and rows are
sorted by them. Backends:

- :class:`TorchBruteForce`: blocked exact brute force on torch (CPU or CUDA).
- :class:`TorchIVF`: approximate search on torch, no extra dependency: k-means
  inverted lists (``nlist`` cells, ``nprobe`` probed), brute force inside the
  probed cells. The neighbour *set* is approximate, the distances exact.
- :class:`SklearnNeighbors`: scikit-learn ``NearestNeighbors`` (kd_tree,
  ball_tree, brute).
- :class:`FaissNeighbors`: faiss indexes -- exact ``"flat"``, approximate
  ``"ivf"`` (inverted lists, ``nlist``/``nprobe``) and ``"hnsw"`` (graph,
  ``M``/``ef_search``); optional dependency (``pip install bayesrisk[scale]``).
  The neighbour *set* is approximate, the returned distances are exact for it.
- :class:`CustomNeighbors`: adapter for any user object with a
  scikit-learn-style ``kneighbors(X, n_neighbors)`` returning ``(dist, idx)``.

Examples
--------
>>> import numpy as np
>>> X = np.arange(10.0).reshape(5, 2)
>>> sq, idx = TorchBruteForce().fit(X).kneighbors(X[:1] + 0.1, 2)
>>> idx.tolist(), np.round(sq, 2).tolist()
([[0, 1]], [[0.02, 7.22]])
"""
from .base import exact_sq_dist
from .brute_force import TorchBruteForce
from .custom import CustomNeighbors
from .factory import AUTO_TREE_MAX_FEATURES, make_neighbors
from .faiss_index import FaissNeighbors, import_faiss
from .ivf import TorchIVF
from .sklearn_neighbors import SklearnNeighbors


__all__ = [
    "AUTO_TREE_MAX_FEATURES",
    "CustomNeighbors",
    "FaissNeighbors",
    "SklearnNeighbors",
    "TorchBruteForce",
    "TorchIVF",
    "exact_sq_dist",
    "import_faiss",
    "make_neighbors",
]
