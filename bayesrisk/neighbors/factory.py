"""``make_neighbors``: NUQ's ``algorithm`` parameter to an unfitted backend."""
from __future__ import annotations

import copy

from .brute_force import TorchBruteForce
from .custom import CustomNeighbors
from .faiss_index import FaissNeighbors, import_faiss
from .ivf import TorchIVF
from .sklearn_neighbors import SklearnNeighbors


_ALGORITHMS = ("auto", "torch", "torch-ivf", "brute", "kd_tree", "ball_tree", "faiss-flat",
               "faiss-ivf", "faiss-hnsw")
_FAISS = {"faiss": "flat", "faiss-flat": "flat", "faiss-ivf": "ivf", "faiss-hnsw": "hnsw"}



#: "auto" uses a KD-tree (on the CPU) up to this many features, the torch brute force above
AUTO_TREE_MAX_FEATURES = 6


def make_neighbors(algorithm="auto", device="cpu", n_jobs=None, n_features=None):
    """Build an (unfitted) backend from NUQ's ``algorithm`` parameter.

    Parameters
    ----------
    algorithm : {"auto", "torch", "brute", "kd_tree", "ball_tree"} or object
        ``"auto"``: a scikit-learn KD-tree (:class:`SklearnNeighbors`) on the CPU when
        ``n_features <= AUTO_TREE_MAX_FEATURES`` (6), else :class:`TorchBruteForce`:
        the tree is faster in few dimensions, the blocked GEMM of the brute force from
        about 8 on (scikit-learn's own "auto" keeps trees up to d = 15, too far for this
        brute force; benchmarks/nuq_auto_crossover.py, see docs/performance.md). On a
        GPU device it is always the brute force. ``"torch"``: always the brute force.
        ``"torch-ivf"``: :class:`TorchIVF` (approximate, no extra dependency) with its
        default parameters (pass ``TorchIVF(nlist=..., nprobe=...)`` to set them).
        ``"brute"``, ``"kd_tree"``, ``"ball_tree"``: :class:`SklearnNeighbors`.
        ``"faiss-flat"`` (alias ``"faiss"``), ``"faiss-ivf"``, ``"faiss-hnsw"``:
        :class:`FaissNeighbors` with its default parameters (pass
        ``FaissNeighbors("ivf", nlist=..., nprobe=...)`` or
        ``FaissNeighbors("hnsw", M=..., ef_search=...)`` to set them). A backend of
        this module: a copy of it. Any other object with ``kneighbors``:
        :class:`CustomNeighbors`.
    device : str, default="cpu"
        Torch device of :class:`TorchBruteForce` (and of faiss flat/IVF indexes).
    n_jobs : int or None
        Threads of the torch or faiss search, or passed to scikit-learn's search.
    n_features : int or None
        Dimension of the data to be indexed, read by ``"auto"`` (``None``: brute force).
    """
    if isinstance(algorithm, str):
        if algorithm == "auto":
            small_d = n_features is not None and n_features <= AUTO_TREE_MAX_FEATURES
            if str(device) == "cpu" and small_d:
                return SklearnNeighbors(algorithm="kd_tree", n_jobs=n_jobs)
            return TorchBruteForce(device=device, n_jobs=n_jobs)
        if algorithm == "torch":
            return TorchBruteForce(device=device, n_jobs=n_jobs)
        if algorithm == "torch-ivf":
            return TorchIVF(device=device, n_jobs=n_jobs, random_state=0)
        if algorithm in ("brute", "kd_tree", "ball_tree"):
            return SklearnNeighbors(algorithm=algorithm, n_jobs=n_jobs)
        if algorithm in _FAISS:
            import_faiss()
            return FaissNeighbors(_FAISS[algorithm], device=device, n_jobs=n_jobs, random_state=0)
        raise ValueError(
            f"algorithm={algorithm!r} is not supported; expected one of {_ALGORITHMS} "
            "or an object with a kneighbors method"
        )
    if isinstance(algorithm, (TorchBruteForce, TorchIVF, SklearnNeighbors, FaissNeighbors)):
        return copy.deepcopy(algorithm)
    if hasattr(algorithm, "kneighbors"):
        return CustomNeighbors(algorithm)
    raise TypeError(
        f"algorithm must be a string in {_ALGORITHMS} or an object with a kneighbors "
        f"method, got {type(algorithm).__name__}"
    )
