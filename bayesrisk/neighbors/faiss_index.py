"""faiss indexes (exact flat, IVF, HNSW) behind the backend interface; the ``scale`` extra."""
from __future__ import annotations

import numpy as np
from joblib import effective_n_jobs

from .base import _check_k, _sort_rows, exact_sq_dist, int_seed
from .sklearn_neighbors import SklearnNeighbors


def import_faiss():
    """Import faiss, or raise an ImportError that names the ``scale`` extra."""
    try:
        import faiss
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the faiss neighbour backends ('faiss-flat', 'faiss-ivf', 'faiss-hnsw') need "
            "faiss: pip install 'bayesrisk[scale]' (or pip install faiss-cpu; faiss-gpu "
            "for CUDA)"
        ) from exc
    return faiss


class FaissNeighbors:
    """faiss index behind the backend interface (exact flat, IVF or HNSW).

    Indexed points are centred on their mean and stored in float32 by faiss; a
    search asks for ``k + margin`` candidates, whose squared distances are then
    recomputed exactly in float64 (as for the other backends) and sorted, and the
    best ``k`` are kept. ``"flat"`` is exact up to float32 near-ties; ``"ivf"``
    and ``"hnsw"`` return approximate neighbour sets (recall < 1) but exact
    distances to the points they return, so NUQ's kernel weights are exact for
    the neighbours found and the missed ones only lower the kernel mass. Rows for
    which the index returns fewer than ``k`` points (IVF with too few probed lists)
    are searched again exhaustively.

    Parameters
    ----------
    index : {"flat", "ivf", "hnsw"}, default="flat"
    nlist : int or None, default=None
        IVF: number of inverted lists (k-means cells). ``None``:
        ``round(4 sqrt(n_samples))``, capped so that every list has >= 39
        training points.
    nprobe : int, default=16
        IVF: lists visited per query (recall and time grow with it).
    M : int, default=32
        HNSW: graph degree.
    ef_search : int or None, default=None
        HNSW: search beam width (recall and time grow with it); ``None``:
        ``max(64, 2 (k + margin))`` at each search.
    ef_construction : int, default=80
        HNSW: beam width while building.
    margin : int, default=8
        Extra candidates requested and re-ranked by exact distance.
    max_train : int, default=262144
        IVF: k-means runs on at most this many points (a seeded subsample).
    random_state : int, RandomState instance or None, default=None
        IVF k-means seed and training subsample; ``None``: a new seed at every ``fit``.
        NUQ's ``algorithm="faiss-ivf"`` passes 0 (deterministic).
    device : str, default="cpu"
        "cuda" moves flat and IVF indexes to the GPU when the installed faiss has
        GPU support (not available with ``faiss-cpu``; HNSW stays on the CPU).
    n_jobs : int or None, default=None
        OpenMP threads of faiss while searching (``None``: faiss's default,
        restored afterwards).
    batch_size : int, default=65536
        Queries per faiss call (bounds the float32 copies).

    Examples
    --------
    >>> import numpy as np
    >>> X = np.random.default_rng(0).normal(size=(200, 4))
    >>> sq, idx = FaissNeighbors("flat").fit(X).kneighbors(X[:2], 1)
    >>> idx.ravel().tolist()
    [0, 1]
    """

    _INDEXES = ("flat", "ivf", "hnsw")

    def __init__(self, index="flat", nlist=None, nprobe=16, M=32, ef_search=None,
                 ef_construction=80, margin=8, max_train=262144, random_state=None, device="cpu",
                 n_jobs=None, batch_size=65536):
        self.index = index
        self.nlist = nlist
        self.nprobe = nprobe
        self.M = M
        self.ef_search = ef_search
        self.ef_construction = ef_construction
        self.margin = margin
        self.max_train = max_train
        self.random_state = random_state
        self.device = device
        self.n_jobs = n_jobs
        self.batch_size = batch_size

    def _resolved_nlist(self, n):
        if self.nlist is not None:
            nlist = int(self.nlist)
            if nlist < 1:
                raise ValueError(f"nlist must be a positive integer, got {self.nlist!r}")
            return min(nlist, n)
        return int(max(1, min(round(4 * np.sqrt(n)), n // 39)))

    def fit(self, X):
        if self.index not in self._INDEXES:
            raise ValueError(f"index must be one of {self._INDEXES}, got {self.index!r}")
        faiss = import_faiss()
        X = np.ascontiguousarray(X, dtype=np.float64)
        self._X = X
        self.n_samples_, self.n_features_ = n, d = X.shape
        self._center = X.mean(axis=0)
        with self._threads(faiss):
            if self.index == "flat":
                index = faiss.IndexFlatL2(d)
            elif self.index == "hnsw":
                index = faiss.IndexHNSWFlat(d, int(self.M))
                index.hnsw.efConstruction = int(self.ef_construction)
            else:
                self.nlist_ = nlist = self._resolved_nlist(n)
                quantizer = faiss.IndexFlatL2(d)
                index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_L2)
                seed = int_seed(self.random_state)
                index.cp.seed = seed
                rows = np.arange(n)
                if n > self.max_train:
                    rows = np.sort(np.random.default_rng(seed).choice(n, self.max_train,
                                                                           replace=False))
                index.cp.max_points_per_centroid = max(256, len(rows) // nlist + 1)
                index.train(self._f32(X[rows]))
                self._quantizer = quantizer  # keep the Python wrapper alive
            for s in range(0, n, self.batch_size):
                index.add(self._f32(X[s:s + self.batch_size]))
        self._index = self._to_device(faiss, index)
        return self

    def _to_device(self, faiss, index):
        if str(self.device).startswith("cuda") and self.index != "hnsw":
            if not hasattr(faiss, "StandardGpuResources") or faiss.get_num_gpus() < 1:
                raise RuntimeError("device='cuda' needs a GPU build of faiss (faiss-gpu) and a GPU")
            self._gpu_res = faiss.StandardGpuResources()
            dev = int(str(self.device).split(":")[1]) if ":" in str(self.device) else 0
            return faiss.index_cpu_to_gpu(self._gpu_res, dev, index)
        return index

    def _f32(self, A):
        return np.ascontiguousarray(A - self._center, dtype=np.float32)

    def _threads(self, faiss):
        import contextlib

        @contextlib.contextmanager
        def ctx():
            if self.n_jobs is None:
                yield
                return
            old = faiss.omp_get_max_threads()
            faiss.omp_set_num_threads(int(effective_n_jobs(self.n_jobs)))
            try:
                yield
            finally:
                faiss.omp_set_num_threads(old)
        return ctx()

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_gpu_res", None)
        state.pop("_quantizer", None)
        if "_index" in state:
            faiss = import_faiss()
            index = state["_index"]
            if hasattr(faiss, "index_gpu_to_cpu") and str(self.device).startswith("cuda"):
                index = faiss.index_gpu_to_cpu(index)
            state["_index"] = faiss.serialize_index(index)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if "_index" in state:
            faiss = import_faiss()
            self._index = self._to_device(faiss, faiss.deserialize_index(state["_index"]))

    def _search(self, Q32, kk):
        faiss = import_faiss()
        index = self._index
        if self.index == "ivf":
            faiss.extract_index_ivf(index).nprobe = int(min(self.nprobe, self.nlist_))
        elif self.index == "hnsw":
            ef = self.ef_search if self.ef_search is not None else max(64, 2 * kk)
            index.hnsw.efSearch = int(max(ef, kk))
        _, idx = index.search(Q32, kk)
        return idx

    def kneighbors(self, Q, k):
        """See :meth:`TorchBruteForce.kneighbors`."""
        _check_k(k, self.n_samples_)
        faiss = import_faiss()
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        kk = int(min(self.n_samples_, k + self.margin))
        idx = np.empty((len(Q), kk), dtype=np.int64)
        with self._threads(faiss):
            for s in range(0, len(Q), self.batch_size):
                idx[s:s + self.batch_size] = self._search(self._f32(Q[s:s + self.batch_size]), kk)
            missing = np.flatnonzero((idx[:, :k] < 0).any(axis=1) if kk == k
                                     else (idx < 0).sum(axis=1) > kk - k)
            if len(missing):
                idx[missing] = self._exhaustive(Q[missing], kk)
        sq = exact_sq_dist(Q, self._X, np.maximum(idx, 0))
        sq[idx < 0] = np.inf
        sq, idx = _sort_rows(sq, idx, k)
        return sq, idx

    def _exhaustive(self, Q, kk):
        """Exact candidates for the few rows an approximate index left short."""
        faiss = import_faiss()
        if self.index == "ivf":
            ivf = faiss.extract_index_ivf(self._index)
            old = ivf.nprobe
            ivf.nprobe = int(self.nlist_)
            try:
                _, idx = self._index.search(self._f32(Q), kk)
            finally:
                ivf.nprobe = old
            if (idx >= 0).all():
                return idx
        return SklearnNeighbors("brute").fit(self._X).kneighbors(Q, kk)[1]
