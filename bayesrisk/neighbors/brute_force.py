"""Exact blocked brute-force neighbour search on torch (CPU or CUDA)."""
from __future__ import annotations

import numpy as np
from joblib import effective_n_jobs

from ..scale.backends import run_one_thread_workers
from ._topk import (_FLOAT32_SAFE_KEY, _SELECTIONS, AUTO_NUMBA_MIN_PAIRS, _merge_best, _merge_pool,
                    _numba_loaded, _query_aug, _select_numba, _smallest)
from .base import _check_k, _sort_rows, exact_sq_dist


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
        ``query_block``: a 4 MiB block per worker, where the GEMM runs faster than into
        larger blocks and pruning makes the per-block selection cheap enough), 1024
        with numba (a 1 MiB block that the kernel reads back from L2); see
        docs/performance.md.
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
        (``bayesrisk.neighbors._select_numba``; ``group`` is unused); same candidates, ties
        aside; less CPU time than ``"torch"`` on large searches. Its first use in a
        process has a fixed cost (importing numba, loading the compiled kernel from
        numba's disk cache; the first use on a machine compiles it; docs/performance.md).
        ``"auto"``: ``"numba"``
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
        thr = None  # (b,) the k2-th best distance so far, once best_d holds k2 columns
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
        :func:`bayesrisk.neighbors._select_numba.merge_block`."""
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
