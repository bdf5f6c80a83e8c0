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
from __future__ import annotations

import copy
import sys

import numpy as np
from joblib import effective_n_jobs

from ._threads import run_one_thread_workers

__all__ = [
    "CustomNeighbors",
    "FaissNeighbors",
    "SklearnNeighbors",
    "TorchBruteForce",
    "TorchIVF",
    "exact_sq_dist",
    "import_faiss",
    "make_neighbors",
]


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


_SELECTIONS = ("auto", "torch", "numba")

#: TorchBruteForce(selection="auto") takes the numba selection for a call of this many
#: (query, point) pairs or more (and for any call once its kernel is loaded): measured on the
#: 2-core Xeon (CPU time, N = 10^5, d = 64) it saves ~1.3 ns per pair over the torch selection
#: and costs ~0.6 s of CPU once per process (import + kernel load): it pays from ~5e8 pairs
#: (one NUQ predict chunk of 10 000 queries against 50 000 points)
AUTO_NUMBA_MIN_PAIRS = 5 * 10**8


def _select_numba():
    """The numba selection module, or an ImportError that names the ``fast`` extra."""
    try:
        from . import _select_numba as mod
    except ImportError as exc:
        raise ImportError(
            "TorchBruteForce(selection='numba') needs numba: pip install 'bayesrisk[fast]' "
            "(or pip install numba)"
        ) from exc
    return mod


def _numba_loaded():
    """Whether the numba kernel is already compiled or loaded in this process (no start-up cost)."""
    mod = sys.modules.get(__package__ + "._select_numba")
    return mod is not None and bool(mod.merge_block.signatures)


#: largest ranking key searched in float32 (float32 overflows at 3.4e38; margin for the GEMM)
_FLOAT32_SAFE_KEY = 1e36


def _smallest(D, m, kk, g, offs=None):
    """The ``kk`` smallest entries per row of ``D`` (b, w * g), whose columns from ``m`` on
    are +inf padding: ``(values, columns)``, unsorted; padded picks get (inf, 0).

    Exact two-stage selection when ``w >= 2 kk``: every one of the ``kk`` smallest
    entries lies in one of the ``kk`` groups (columns ``j, j + w, ...``) with the smallest
    minima, so a ``topk`` over the ``w`` group minima and one over their ``kk * g``
    members replace a ``topk`` over the whole row.
    """
    import torch

    b, width = D.shape
    w = width // g
    if w >= 2 * kk:
        if offs is None:
            offs = torch.arange(g, device=D.device) * w
        G = D.view(b, g, w).amin(1)
        gi = torch.topk(G, kk, dim=1, largest=False, sorted=False).indices
        cols = (gi[:, :, None] + offs[None, None, :]).reshape(b, -1)
        v, j = torch.topk(D.gather(1, cols), kk, dim=1, largest=False, sorted=False)
        i = cols.gather(1, j)
    else:
        v, i = torch.topk(D[:, :m], kk, dim=1, largest=False, sorted=False)
    keep = i < m  # padded columns can only be picked when m < kk groups
    if not bool(keep.all()):
        v = torch.where(keep, v, torch.full_like(v, float("inf")))
        i = torch.where(keep, i, torch.zeros_like(i))
    return v, i


def _merge_best(best_d, best_i, v, i, k2):
    """The ``k2`` smallest of two candidate sets per row: keys (b, n1), (b, n2) and their
    columns, unsorted (all of them when ``n1 + n2 <= k2``)."""
    import torch

    d = torch.cat([best_d, v], 1)
    idx = torch.cat([best_i, i], 1)
    if d.shape[1] > k2:
        d, j = torch.topk(d, k2, dim=1, largest=False, sorted=False)
        idx = idx.gather(1, j)
    return d, idx


def _merge_pool(best_d, best_i, pool, thr, k2):
    """Merge pooled groups (``(rows (n,), keys (n, g), columns (n, g))`` pieces) into the
    running best (b, k2) whose largest key per row is ``thr`` (b,): their members below
    ``thr`` (no other can enter) are laid out in a (b, max count) +inf-padded matrix,
    then ``topk``."""
    import torch

    r, v, c = (torch.cat(part) for part in zip(*pool))
    g = v.shape[1]
    j = (v < thr[r][:, None]).view(-1).nonzero().squeeze(1)  # flat positions below thr
    rows = r[j // g]
    order = torch.argsort(rows, stable=True)
    j, rows = j[order], rows[order]
    v, c = v.view(-1)[j], c.view(-1)[j]
    b = best_d.shape[0]
    cnt = torch.bincount(rows, minlength=b)
    pos = torch.arange(len(rows), device=v.device) - (torch.cumsum(cnt, 0) - cnt)[rows]
    width = int(cnt.max()) if len(rows) else 0
    P = torch.full((b, width), float("inf"), dtype=v.dtype, device=v.device)
    I = torch.zeros((b, width), dtype=c.dtype, device=v.device)
    P[rows, pos] = v
    I[rows, pos] = c
    return _merge_best(best_d, best_i, P, I, k2)


class TorchBruteForce:
    """Exact blocked brute-force k-NN on torch.

    Candidates are ranked in float32 by ``||x||^2 - 2 <q, x>`` (``||q||^2`` is
    constant per query and left out), computed by one GEMM of the augmented
    rows ``[-2q, 1]`` and ``[x, ||x||^2]``, on features centred on the index
    mean to limit cancellation. The first index block is reduced with an exact
    two-stage selection (minimum over ``group`` interleaved columns, the best
    ``k'`` groups, then ``topk`` among their members); later blocks only contribute
    the members of groups whose minimum is below each query's current ``k'``-th best
    key (threshold pruning, exact by the same argument; see ``_search_block``), merged
    with ``topk``. ``k' = k + margin`` candidates are then re-ranked by float64
    distances computed directly (``sum((q - x)**2)``, always >= 0), so float32
    rounding cannot change the returned set except for near-ties below float32
    resolution of the ranking key. Query blocks whose key could exceed ``1e36``
    (float32 overflows at ``3.4e38``: features or queries of norm ``~1e18`` after
    bandwidth scaling) are ranked with a float64 key in numpy instead. Memory per worker
    is ``query_block * index_block`` float32 values (4 MiB by default with the torch
    selection, 1 MiB with numba) plus, for torch, the pruned candidates (at most
    ``4 (k + margin) query_block`` groups).

    Parameters
    ----------
    device : str or torch.device, default="cpu"
    query_block : int, default=256
        Queries per block.
    index_block : int or None, default=None
        Indexed points per block. ``None``: 4096 with the torch selection (with
        ``query_block``: a 4 MiB block per worker; measured on a 2-core Xeon at
        N = 10^5, d = 64: the GEMM alone runs 10--40 % faster into 4 MiB blocks than
        into 16 MiB ones, and pruning makes the per-block selection cheap enough for
        the smaller blocks), 1024 with numba (a 1 MiB block that the kernel reads back
        from L2; 5--7 % less CPU time than 4096 in the same measurement;
        docs/performance.md).
    margin : int, default=8
        Spare float32 candidates re-ranked in float64.
    group : int, default=16
        Columns per group in the two-stage selection.
    n_jobs : int or None, default=None
        CPU only: query blocks are spread over this many threads, each running
        torch with one intra-op thread (``torch.set_num_threads(1)`` while the
        search runs, restored afterwards; so do not run two searches from
        different threads at once); much faster than torch's own per-op
        threading for cache-sized blocks. ``None`` means ``torch.get_num_threads()``
        workers, -1 all cores.
    selection : {"auto", "torch", "numba"}, default="auto"
        How each key block is reduced to the running ``k + margin`` best. ``"torch"``:
        the group-minimum / threshold-pruning torch ops described above (any device).
        ``"numba"`` (CPU only, needs numba: ``pip install 'bayesrisk[fast]'``): a
        compiled loop that checks each row's keys in chunks of 128 against the row's
        current ``k'``-th best and inserts the rare smaller ones into a sorted list
        (``bayesrisk._select_numba``; ``group`` is unused); same candidates, ties
        aside; about half the CPU time of ``"torch"`` at N = 10^5, d = 64
        (docs/performance.md). Its first use in a process costs about 0.6 s of CPU
        (importing numba, loading the compiled kernel from numba's disk cache; the
        first use on a machine compiles it, about 0.4 s more). ``"auto"``: ``"numba"``
        for a CPU search when numba is installed and the call has at least
        :data:`AUTO_NUMBA_MIN_PAIRS` (query, point) pairs (where its saving repays that
        cost) or the kernel is already loaded in this process; else ``"torch"``.

    Attributes
    ----------
    selection_ : str
        ``"torch"`` or ``"numba"``: the selection of the last ``kneighbors`` call.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.random.default_rng(0).normal(size=(100, 3))
    >>> sq, idx = TorchBruteForce().fit(X).kneighbors(X[:2], 1)
    >>> idx.ravel().tolist(), sq.ravel().tolist()
    ([0, 1], [0.0, 0.0])
    """

    def __init__(self, device="cpu", query_block=256, index_block=None, margin=8, group=16,
                 n_jobs=None, selection="auto"):
        self.device = device
        self.selection = selection
        self.n_jobs = n_jobs
        self.query_block = query_block
        self.index_block = index_block
        self.margin = margin
        self.group = group

    def fit(self, X):
        import torch

        X = np.ascontiguousarray(X, dtype=np.float64)
        self._resolve_selection(0)  # check the parameter (and numba for "numba") early
        self.n_samples_, self.n_features_ = X.shape
        self._X = X
        self._center = X.mean(axis=0)
        dev = torch.device(self.device)
        # centred rows in cache-sized blocks (no N x d float64 temporary): the float32
        # features and the float64 squared norms of the augmented rows
        aug = np.empty((len(X), X.shape[1] + 1), dtype=np.float32)
        sq_norm = np.empty(len(X))
        for s in range(0, len(X), 4096):
            Xc = X[s:s + 4096] - self._center
            np.einsum("ij,ij->i", Xc, Xc, out=sq_norm[s:s + 4096])
            with np.errstate(over="ignore"):  # overflowing rows: zeroed below
                aug[s:s + 4096, :-1] = Xc
        self._max_norm = float(np.sqrt(sq_norm.max())) if len(X) else 0.0
        if not np.isfinite(self._max_norm):
            raise ValueError(
                "the (bandwidth-scaled) features are too large for a squared distance in "
                "float64; rescale them or use a larger bandwidth"
            )
        # augmented rows [x, ||x||^2] so that one GEMM with [-2q, 1] gives the ranking key;
        # features whose key would overflow float32 are searched in float64 instead
        self._float32_ok = self._key_bound(0.0) < _FLOAT32_SAFE_KEY
        if self._float32_ok:
            aug[:, -1] = sq_norm
        else:
            aug[:] = 0.0  # unused: every query takes the float64 path
        self._Xaug = torch.as_tensor(aug, device=dev)
        return self

    def _resolve_selection(self, n_pairs):
        """``"torch"`` or ``"numba"``: the selection that ``self.selection`` asks for on this
        device, for a search of ``n_pairs`` (query, point) pairs."""
        import torch

        if self.selection not in _SELECTIONS:
            raise ValueError(f"selection must be one of {_SELECTIONS}, got {self.selection!r}")
        cpu = torch.device(self.device).type == "cpu"
        if self.selection == "torch" or (self.selection == "auto" and not cpu):
            return "torch"
        if self.selection == "numba":
            if not cpu:
                raise ValueError(
                    f"selection='numba' runs on the CPU only, got device={self.device!r}")
            _select_numba()
            return "numba"
        if _numba_loaded():  # "auto" on the CPU, from here on
            return "numba"
        if n_pairs < AUTO_NUMBA_MIN_PAIRS:
            return "torch"
        try:
            _select_numba()
        except ImportError:
            return "torch"
        return "numba"

    def _index_block(self):
        """``index_block``, or the default of the resolved selection when it is None."""
        if self.index_block is not None:
            return self.index_block
        return 1024 if getattr(self, "selection_", "torch") == "numba" else 4096

    def _key_bound(self, q_norm):
        """Upper bound of ``|ranking key|`` for queries of (centred) norm ``q_norm``."""
        m = self._max_norm
        return m * m + 2.0 * np.asarray(q_norm) * m

    def _search_float64(self, Qc, k2):
        """Candidate indices from a float64 ranking key (for queries whose float32 key
        would overflow), blocked over the index."""
        Xc = self._X - self._center
        best_d = np.full((len(Qc), 0), np.inf)
        best_i = np.zeros((len(Qc), 0), dtype=np.int64)
        step = self._index_block()
        for s in range(0, self.n_samples_, step):
            B = Xc[s:s + step]
            D = np.einsum("ij,ij->i", B, B)[None, :] - 2.0 * (Qc @ B.T)
            cols = np.broadcast_to(np.arange(s, s + len(B)), D.shape)
            D = np.concatenate([best_d, D], axis=1)
            I = np.concatenate([best_i, cols], axis=1)
            kk = min(k2, D.shape[1])
            part = np.argpartition(D, kk - 1, axis=1)[:, :kk]
            best_d = np.take_along_axis(D, part, axis=1)
            best_i = np.take_along_axis(I, part, axis=1)
        return best_i

    def _n_workers(self):
        import torch

        if self.n_jobs is None:
            return torch.get_num_threads()
        return effective_n_jobs(self.n_jobs)

    def __setstate__(self, state):
        state.setdefault("selection", "auto")  # pickled before the parameter existed
        self.__dict__.update(state)

    def __getstate__(self):
        state = self.__dict__.copy()
        for key in ("_Xaug",):
            if key in state:
                state[key] = state[key].cpu()
        return state

    def _search_block(self, q, k2):
        """float32 candidate indices (b, k2) for the augmented queries ``q`` (b, d+1).

        The first index block(s) are reduced by :func:`_smallest` until each row holds
        ``k2`` candidates; ``thr`` (b,) is then each row's ``k2``-th best key. Every later
        block is pruned against it: only groups whose minimum is ``< thr`` can hold a
        point below ``thr`` (exact, as in :func:`_smallest`), so only their members are
        gathered into a pool, which is merged into the running best (and ``thr`` lowered)
        once it holds more than ``k2 * b`` groups. A point ``>= thr`` is never needed: the
        running best already holds ``k2`` points ``<= thr`` (ties are broken arbitrarily,
        as by ``topk``). A block where more than ``4 k2 b`` groups pass (data nearer to
        the queries than the first blocks) is reduced by :func:`_smallest` instead.
        """
        import torch

        Xaug, N = self._Xaug, self.n_samples_
        b = q.shape[0]
        g = self.group
        dev = q.device
        M = max(g, (min(self._index_block(), N) + g - 1) // g * g)  # multiple of g
        width = M // g
        buf = torch.empty((b, M), dtype=torch.float32, device=dev)
        offsets = torch.arange(g, device=dev) * width
        best_d = torch.empty((b, 0), dtype=torch.float32, device=dev)
        best_i = torch.empty((b, 0), dtype=torch.int64, device=dev)
        pool, n_pool = [], 0  # (rows (n,), keys (n, g), columns (n, g)) of groups below thr
        for s in range(0, N, M):
            e = min(s + M, N)
            m = e - s
            if m == M:
                D, w, offs = buf, width, offsets
            else:  # last, shorter block: pad to a multiple of g with +inf
                w = (m + g - 1) // g
                D = torch.full((b, w * g), float("inf"), dtype=torch.float32, device=dev)
                offs = torch.arange(g, device=dev) * w
            torch.mm(q, Xaug[s:e].T, out=D[:, :m])
            if best_d.shape[1] == k2:
                G = D.view(b, g, w).amin(1)
                r, c = (G < thr[:, None]).nonzero(as_tuple=True)
                if len(r) == 0:
                    continue
                if len(r) <= 4 * k2 * b:
                    cols = c[:, None] + offs
                    pool.append((r, D.view(-1).take(r[:, None] * (w * g) + cols), cols + s))
                    n_pool += len(r)
                    if n_pool > k2 * b:
                        best_d, best_i = _merge_pool(best_d, best_i, pool, thr, k2)
                        pool, n_pool = [], 0
                        thr = best_d.amax(1)
                    continue
            v, i = _smallest(D, m, min(k2, m), g, offs)
            best_d, best_i = _merge_best(best_d, best_i, v, i + s, k2)
            if best_d.shape[1] == k2:
                thr = best_d.amax(1)
        if pool:
            best_d, best_i = _merge_pool(best_d, best_i, pool, thr, k2)
        return best_i

    def _search_block_numba(self, q, k2):
        """As :meth:`_search_block` (CPU): each key block is computed into a reused
        ``(b, index_block)`` buffer and merged into the running best by the numba kernel
        :func:`bayesrisk._select_numba.merge_block`."""
        import torch

        merge_block = _select_numba().merge_block
        Xaug, N = self._Xaug, self.n_samples_
        b = q.shape[0]
        M = min(self._index_block(), N)
        buf = torch.empty((b, M), dtype=torch.float32)
        D = buf.numpy()
        keys = np.full((b, k2), np.inf, dtype=np.float32)
        cols = np.zeros((b, k2), dtype=np.int64)
        for s in range(0, N, M):
            e = min(s + M, N)
            torch.mm(q, Xaug[s:e].T, out=buf[:, :e - s])
            merge_block(D, e - s, s, keys, cols)
        return torch.from_numpy(cols)

    def kneighbors(self, Q, k):
        """Return ``(sq_dist, idx)`` of the ``k`` nearest indexed points to each query.

        Parameters
        ----------
        Q : ndarray of shape (n_queries, n_features)
        k : int

        Returns
        -------
        sq_dist : ndarray of shape (n_queries, k), float64, squared distances
        idx : ndarray of shape (n_queries, k), int64
        """
        import torch

        _check_k(k, self.n_samples_)
        self.selection_ = self._resolve_selection(len(Q) * self.n_samples_)
        search = self._search_block_numba if self.selection_ == "numba" else self._search_block
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        k2 = min(self.n_samples_, k + self.margin)
        out_i = np.empty((len(Q), k2), dtype=np.int64)
        sq = np.empty((len(Q), k2))

        def work(starts):
            for s in starts:
                e = s + self.query_block
                Qc = Q[s:e] - self._center
                if not bool(np.all(self._key_bound(np.sqrt(np.einsum("ij,ij->i", Qc, Qc)))
                                   < _FLOAT32_SAFE_KEY)):
                    out_i[s:e] = self._search_float64(Qc, k2)
                else:
                    with torch.no_grad():
                        q = torch.as_tensor(_query_aug(Qc), device=self._Xaug.device)
                        out_i[s:e] = search(q, k2).cpu().numpy()
                sq[s:e] = exact_sq_dist(Q[s:e], self._X, out_i[s:e])  # re-rank in the worker

        starts = list(range(0, len(Q), self.query_block))
        if self._Xaug.device.type != "cpu":
            work(starts)
        else:  # one torch thread per worker: cache-sized blocks without fork/join per op
            run_one_thread_workers(work, starts, self._n_workers())
        return _sort_rows(sq, out_i, k)


def _float32_aug(Xc):
    """Rows ``[x, ||x||^2]`` (float32) of centred points: one GEMM with ``[-2q, 1]`` gives
    the ranking key ``||x||^2 - 2 <q, x>``."""
    aug = np.empty((len(Xc), Xc.shape[1] + 1), dtype=np.float32)
    aug[:, :-1] = Xc
    aug[:, -1] = np.einsum("ij,ij->i", Xc, Xc)
    return aug


def _query_aug(Qc):
    qa = np.empty((len(Qc), Qc.shape[1] + 1), dtype=np.float32)
    qa[:, :-1] = -2.0 * Qc
    qa[:, -1] = 1.0
    return qa


class TorchIVF:
    """Approximate k-NN on torch with inverted lists (IVF), exact float64 re-rank.

    ``fit`` partitions the points into ``nlist`` cells by k-means (Lloyd, float32
    GEMMs, on at most ``max_train_per_list * nlist`` seeded points), cuts cells larger
    than ``1.5 n_samples / nlist`` along their principal axis (so that every cell fits
    one padded slot) and stores the points cell by cell. A search ranks the cells by
    centroid distance and brute-forces the points of the ``nprobe`` nearest (the keys of
    all queries probing a cell in one batched GEMM per size class of cells), gathers
    them into a per-query row of ``nprobe`` slots and runs the exact two-stage selection
    of :class:`TorchBruteForce` over that row. The ``k + margin`` best candidates are re-ranked by exact float64
    distances. The neighbour set is approximate (a true neighbour in an unprobed cell
    is missed: measure recall on your data), the returned distances are exact. Rows
    whose probed cells hold fewer than ``k`` points, and queries too large for a
    float32 key, are searched exactly.

    Parameters
    ----------
    nlist : int or None, default=None
        Number of k-means cells (before cutting); ``None``: ``round(2 sqrt(n_samples))``,
        at most ``n_samples // 39`` (490 cells for 60 000 points).
    nprobe : int, default=12
        Cells visited per query (recall and time grow with it). The defaults were chosen
        on the shipped stereo model's 32-dim NUQ embeddings (60 000 points, KITTI
        queries): recall@20 0.972, ~5x less CPU time than the exact search
        (docs/performance.md).
    n_iter : int, default=8
        k-means iterations.
    max_train_per_list : int, default=32
        k-means runs on at most this many points per cell (a seeded subsample). With
        ``n_iter`` it sets the fit time (0.3 s for 60 000 points on one core; 12 and 64:
        0.98 s for recall 0.978 instead of 0.972), which a pipeline pays at every load.
    margin : int, default=2
        Spare candidates re-ranked in float64 (float32 near-ties at the k-th place).
    seed : int, default=0
    device : str or torch.device, default="cpu"
    n_jobs : int or None, default=None
        CPU: threads over query blocks, each with one torch thread (as
        :class:`TorchBruteForce`); ``None``: ``torch.get_num_threads()``.
    query_block : int, default=2048
        Queries per block (memory per worker ``2 * query_block * nprobe * slot`` float32
        values, 38 MiB at the defaults on 60 000 points).

    Examples
    --------
    >>> import numpy as np
    >>> X = np.random.default_rng(0).normal(size=(2000, 4))
    >>> sq, idx = TorchIVF(nprobe=1000).fit(X).kneighbors(X[:2], 1)   # every cell: exact
    >>> idx.ravel().tolist(), sq.ravel().tolist()
    ([0, 1], [0.0, 0.0])
    """

    _GROUP = 16  # slot width multiple; groups of the centroid selection
    _SELECT_GROUP = 8  # groups of the candidate selection (measured: 8 beats 16 on 12 x 192 slots)
    _CAP_FACTOR = 1.5  # slot = this x the mean cell size; bigger cells are cut

    def __init__(self, nlist=None, nprobe=12, n_iter=8, max_train_per_list=32, margin=2, seed=0,
                 device="cpu", n_jobs=None, query_block=2048):
        self.nlist = nlist
        self.nprobe = nprobe
        self.n_iter = n_iter
        self.max_train_per_list = max_train_per_list
        self.margin = margin
        self.seed = seed
        self.device = device
        self.n_jobs = n_jobs
        self.query_block = query_block

    def _resolved_nlist(self, n):
        if self.nlist is not None:
            nlist = self.nlist
            if isinstance(nlist, bool) or not isinstance(nlist, (int, np.integer)) or nlist < 1:
                raise ValueError(f"nlist must be a positive integer, got {self.nlist!r}")
            return int(min(nlist, n))
        return int(max(1, min(round(2 * np.sqrt(n)), n // 39)))

    def _check_params(self):
        for name in ("nprobe", "n_iter", "max_train_per_list", "query_block", "margin"):
            v = getattr(self, name)
            lowest = 0 if name in ("n_iter", "margin") else 1
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lowest:
                raise ValueError(f"{name} must be an integer >= {lowest}, got {v!r}")

    def fit(self, X):
        import torch

        self._check_params()
        X = np.ascontiguousarray(X, dtype=np.float64)
        self.n_samples_, self.n_features_ = n, d = X.shape
        self._X = X
        self._exact = None
        self._center = X.mean(axis=0)
        Xc = X - self._center
        self._max_norm = float(np.sqrt(np.einsum("ij,ij->i", Xc, Xc).max())) if n else 0.0
        if not np.isfinite(self._max_norm):
            raise ValueError(
                "the (bandwidth-scaled) features are too large for a squared distance in "
                "float64; rescale them or use a larger bandwidth"
            )
        self._exact_only = self._max_norm ** 2 >= _FLOAT32_SAFE_KEY
        if self._exact_only:  # a float32 key would overflow: exact search for every query
            self._exact = TorchBruteForce(device=self.device, n_jobs=self.n_jobs).fit(X)
            return self
        dev = torch.device(self.device)
        nlist = self._resolved_nlist(n)
        Xt = torch.as_tensor(Xc.astype(np.float32), device=dev)
        labels = self._assign(Xt, self._kmeans(Xt, nlist)).cpu().numpy()
        g = self._GROUP
        cap = max(g, -(-int(np.ceil(self._CAP_FACTOR * n / nlist)) // g) * g)
        cells = []  # point indices of each cell, big cells cut along their principal axis
        order = np.argsort(labels, kind="stable")
        for rows in np.split(order, np.cumsum(np.bincount(labels, minlength=nlist))[:-1]):
            if len(rows) > cap:
                A = Xc[rows] - Xc[rows].mean(axis=0)
                axis = np.linalg.eigh(A.T @ A)[1][:, -1]  # principal axis
                rows = rows[np.argsort(A @ axis, kind="stable")]
                cells.extend(np.array_split(rows, -(-len(rows) // cap)))
            elif len(rows):
                cells.append(rows)
        self.nlist_ = len(cells)
        self.slot_ = cap
        pad = np.full((self.nlist_, cap), -1, dtype=np.int64)  # slot position -> point (-1: none)
        for c, rows in enumerate(cells):
            pad[c, :len(rows)] = rows
        self._slots = pad.reshape(-1)
        aug = np.zeros((self.nlist_ * cap, d + 1), dtype=np.float32)
        aug[:, -1] = np.inf  # empty positions: key +inf for any query (its last entry is 1)
        filled = self._slots >= 0
        aug[filled] = _float32_aug(Xc[self._slots[filled]].astype(np.float32))
        self._Xaug = torch.as_tensor(aug, device=dev).view(self.nlist_, cap, d + 1)
        centroids = np.stack([Xc[rows].mean(axis=0) for rows in cells]).astype(np.float32)
        caug = np.zeros((-(-self.nlist_ // g) * g, d + 1), dtype=np.float32)  # padded: key +inf
        caug[:, -1] = np.inf
        caug[:self.nlist_] = _float32_aug(centroids)
        self._Caug = torch.as_tensor(caug, device=dev)
        return self

    def _assign(self, T, C, block=16384):
        """Nearest centroid of each row of T (float32 GEMM key)."""
        import torch

        Caug = torch.cat([C, (C * C).sum(1, keepdim=True)], 1)
        out = torch.empty(len(T), dtype=torch.int64, device=T.device)
        for s in range(0, len(T), block):
            t = T[s:s + block]
            qa = torch.cat([-2.0 * t, torch.ones(len(t), 1, dtype=t.dtype, device=t.device)], 1)
            D = qa @ Caug.T
            if D.device.type == "cpu":  # numpy's argmin is ~5x faster than torch's here
                out[s:s + len(t)] = torch.from_numpy(D.numpy().argmin(1))
            else:
                out[s:s + len(t)] = D.argmin(1)
        return out

    def _kmeans(self, Xt, nlist):
        import torch

        g = torch.Generator().manual_seed(int(self.seed))
        n = len(Xt)
        m = min(n, int(self.max_train_per_list) * nlist)
        T = Xt[torch.randperm(n, generator=g)[:m].to(Xt.device)] if m < n else Xt
        C = T[torch.randperm(len(T), generator=g)[:nlist].to(Xt.device)].clone()
        for _ in range(int(self.n_iter)):
            lab = self._assign(T, C)
            counts = torch.bincount(lab, minlength=nlist)
            full = counts > 0
            if T.device.type == "cpu":  # sorted segment sums: ~3x faster than index_add_
                lab_np, cnt = lab.numpy(), counts.numpy()
                starts = (np.cumsum(cnt) - cnt)[cnt > 0]
                sums = np.add.reduceat(T.numpy()[np.argsort(lab_np, kind="stable")], starts, axis=0)
                C[full] = torch.from_numpy(sums) / counts[full, None].to(C.dtype)
            else:
                sums = torch.zeros_like(C).index_add_(0, lab, T)
                C[full] = sums[full] / counts[full, None].to(C.dtype)
            empty = torch.nonzero(~full).ravel()
            if len(empty):  # re-seed empty cells on random training points
                C[empty] = T[torch.randint(len(T), (len(empty),), generator=g).to(Xt.device)]
        return C

    def __getstate__(self):
        state = self.__dict__.copy()
        for key in ("_Xaug", "_Caug"):
            if key in state:
                state[key] = state[key].cpu()
        return state

    def _exact_search(self, Q, k):
        if self._exact is None:
            self._exact = TorchBruteForce(device=self.device, n_jobs=self.n_jobs).fit(self._X)
        return self._exact.kneighbors(Q, k)

    def _candidates(self, qa, k2, buffers=None):
        """Candidate slot positions (b, k2) of the augmented queries ``qa`` (b, d+1);
        ``buffers``: a dict that keeps this worker's two key buffers between blocks."""
        import torch

        b = len(qa)
        p = int(min(self.nprobe, self.nlist_))
        cap = self.slot_
        probe = _smallest(qa @ self._Caug.T, self.nlist_, p, self._GROUP)[1]
        cells = probe.reshape(-1).cpu().numpy()
        order = np.argsort(cells, kind="stable")  # (query, probe) pairs grouped by cell
        counts = np.bincount(cells, minlength=self.nlist_)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        queries = order // p
        # one batched GEMM per size class of cells (queries per cell padded to a power of
        # two) instead of one GEMM per cell; `src` maps each (query, probe) pair to its row
        used = np.flatnonzero(counts)
        size = 2 ** np.ceil(np.log2(counts[used])).astype(np.int64)
        n_rows = int(size.sum())
        buffers = {} if buffers is None else buffers  # reused across a worker's blocks
        if buffers.get("keys") is None or buffers["keys"].shape[0] < n_rows or buffers["rows"].shape[0] < b * p:
            buffers["keys"] = torch.empty((max(n_rows, 2 * b * p), cap), dtype=torch.float32, device=qa.device)
            buffers["rows"] = torch.empty((b * p, cap), dtype=torch.float32, device=qa.device)
        keys, rows = buffers["keys"], buffers["rows"][:b * p]
        src = np.empty(b * p, dtype=np.int64)
        base = 0
        for m in np.unique(size):
            cs = used[size == m]
            local = np.arange(m)
            r = bounds[cs][:, None] + local[None, :]  # rows of these cells in cell order
            valid = local[None, :] < counts[cs][:, None]
            qi = np.where(valid, queries[np.minimum(r, b * p - 1)], 0)
            A = qa[torch.as_tensor(qi.reshape(-1), device=qa.device)].view(len(cs), m, -1)
            B = self._Xaug[torch.as_tensor(cs, device=qa.device)]
            out = keys[base:base + len(cs) * m].view(len(cs), m, cap)
            torch.bmm(A, B.transpose(1, 2), out=out)
            src[order[r[valid]]] = base + (np.arange(len(cs))[:, None] * m + local[None, :])[valid]
            base += len(cs) * m
        torch.index_select(keys, 0, torch.as_tensor(src, device=qa.device), out=rows)
        rows = rows.view(b, p * cap)
        kk = min(k2, p * cap)
        v, j = _smallest(rows, p * cap, kk, self._SELECT_GROUP)
        slot = probe.gather(1, j // cap) * cap + j % cap
        return torch.where(torch.isfinite(v), slot, torch.full_like(slot, -1))

    def kneighbors(self, Q, k):
        """See :meth:`TorchBruteForce.kneighbors` (approximate neighbour sets)."""
        import torch

        _check_k(k, self.n_samples_)
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        if self._exact_only:
            return self._exact.kneighbors(Q, k)
        k2 = int(min(self.n_samples_, k + self.margin))
        idx = np.empty((len(Q), k2), dtype=np.int64)
        Qc = Q - self._center
        q_norm = np.sqrt(np.einsum("ij,ij->i", Qc, Qc))
        big = self._max_norm ** 2 + 2.0 * q_norm * self._max_norm >= _FLOAT32_SAFE_KEY
        def work(starts):
            buffers = {}
            with torch.no_grad():
                for s in starts:
                    qa = torch.as_tensor(_query_aug(Qc[s:s + int(self.query_block)]), device=self._Xaug.device)
                    pos = self._candidates(qa, k2, buffers).cpu().numpy()
                    idx[s:s + len(qa)] = np.where(pos >= 0, self._slots[np.maximum(pos, 0)], -1)

        starts = list(range(0, len(Q), int(self.query_block)))
        if self._Xaug.device.type != "cpu":
            work(starts)
        else:  # as TorchBruteForce: threads over query blocks, one torch thread each
            run_one_thread_workers(work, starts, torch.get_num_threads() if self.n_jobs is None
                                    else effective_n_jobs(self.n_jobs))
        found = idx >= 0
        short = big | (found.sum(axis=1) < k)
        idx = np.where(found, idx, 0)
        sq = exact_sq_dist(Q, self._X, idx)
        sq[~found] = np.inf
        sq, idx = _sort_rows(sq, idx, k)
        if short.any():
            sq[short], idx[short] = self._exact_search(Q[short], k)
        return sq, idx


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
    seed : int, default=0
        IVF k-means seed and training subsample.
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
    >>> sq, idx = FaissNeighbors("flat").fit(X).kneighbors(X[:2], 1)  # doctest: +SKIP
    >>> idx.ravel().tolist()  # doctest: +SKIP
    [0, 1]
    """

    _INDEXES = ("flat", "ivf", "hnsw")

    def __init__(self, index="flat", nlist=None, nprobe=16, M=32, ef_search=None,
                 ef_construction=80, margin=8, max_train=262144, seed=0, device="cpu",
                 n_jobs=None, batch_size=65536):
        self.index = index
        self.nlist = nlist
        self.nprobe = nprobe
        self.M = M
        self.ef_search = ef_search
        self.ef_construction = ef_construction
        self.margin = margin
        self.max_train = max_train
        self.seed = seed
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
                index.cp.seed = int(self.seed)
                rows = np.arange(n)
                if n > self.max_train:
                    rows = np.sort(np.random.default_rng(self.seed).choice(n, self.max_train,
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
        ``n_features <= AUTO_TREE_MAX_FEATURES`` (6), else :class:`TorchBruteForce`.
        Measured with ``benchmarks/nuq_auto_crossover.py`` (2 shared CPU cores, k = 20,
        N = 500 to 100 000): the tree is 1.5--6x faster at d <= 4, about 2x at
        d = 5--6 (even at N = 100 000), and 1.5--3x slower from d = 8 on (10--25x at
        d = 16--64), where the blocked GEMM of the brute force wins; scikit-learn's own
        "auto" keeps trees up to d = 15, which is too far for this brute force. On a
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
            return TorchIVF(device=device, n_jobs=n_jobs)
        if algorithm in ("brute", "kd_tree", "ball_tree"):
            return SklearnNeighbors(algorithm=algorithm, n_jobs=n_jobs)
        if algorithm in _FAISS:
            import_faiss()
            return FaissNeighbors(_FAISS[algorithm], device=device, n_jobs=n_jobs)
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
