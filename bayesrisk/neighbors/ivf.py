"""Approximate neighbour search on torch with k-means inverted lists (IVF), exact re-rank."""
from __future__ import annotations

import numpy as np
from joblib import effective_n_jobs

from ..scale.backends import run_one_thread_workers
from ._topk import _FLOAT32_SAFE_KEY, _float32_aug, _query_aug, _smallest
from .base import _check_k, _sort_rows, exact_sq_dist, int_seed
from .brute_force import TorchBruteForce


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
        queries) for a high recall at a fraction of the exact search's CPU time
        (docs/performance.md).
    n_iter : int, default=8
        k-means iterations.
    max_train_per_list : int, default=32
        k-means runs on at most this many points per cell (a seeded subsample). With
        ``n_iter`` it sets the fit time, which a pipeline pays at every load; larger values
        buy little recall (docs/performance.md).
    margin : int, default=2
        Spare candidates re-ranked in float64 (float32 near-ties at the k-th place).
    random_state : int, RandomState instance or None, default=None
        Seeds the k-means (its training subsample and initial centres); ``None``: a new
        seed at every ``fit``. NUQ's ``algorithm="torch-ivf"`` passes 0 (deterministic).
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

    def __init__(self, nlist=None, nprobe=12, n_iter=8, max_train_per_list=32, margin=2, random_state=None,
                 device="cpu", n_jobs=None, query_block=2048):
        self.nlist = nlist
        self.nprobe = nprobe
        self.n_iter = n_iter
        self.max_train_per_list = max_train_per_list
        self.margin = margin
        self.random_state = random_state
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
        Xc = self._prepare(X)
        if self._exact_only:
            return self
        import torch

        n = self.n_samples_
        nlist = self._resolved_nlist(n)
        Xt = torch.as_tensor(Xc.astype(np.float32), device=torch.device(self.device))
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
        pad = np.full((len(cells), cap), -1, dtype=np.int64)  # slot position -> point (-1: none)
        for c, rows in enumerate(cells):
            pad[c, :len(rows)] = rows
        self._build(Xc, pad)
        return self

    def _prepare(self, X):
        """Store X (float64) and its centring; returns the centred points."""
        self._check_params()
        X = np.ascontiguousarray(X, dtype=np.float64)
        self.n_samples_, self.n_features_ = n, _ = X.shape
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
        return Xc

    def _build(self, Xc, pad):
        """The search structures from the (n_cells, slot) table ``pad`` of point indices (-1: empty)."""
        import torch

        dev = torch.device(self.device)
        d = Xc.shape[1]
        self.nlist_, cap = pad.shape
        self.slot_ = cap
        self._slots = pad.reshape(-1)
        aug = np.zeros((self.nlist_ * cap, d + 1), dtype=np.float32)
        aug[:, -1] = np.inf  # empty positions: key +inf for any query (its last entry is 1)
        filled = self._slots >= 0
        aug[filled] = _float32_aug(Xc[self._slots[filled]].astype(np.float32))
        self._Xaug = torch.as_tensor(aug, device=dev).view(self.nlist_, cap, d + 1)
        centroids = np.stack([Xc[rows[rows >= 0]].mean(axis=0) for rows in pad]).astype(np.float32)
        g = self._GROUP
        caug = np.zeros((-(-self.nlist_ // g) * g, d + 1), dtype=np.float32)  # padded: key +inf
        caug[:, -1] = np.inf
        caug[:self.nlist_] = _float32_aug(centroids)
        self._Caug = torch.as_tensor(caug, device=dev)

    # ------------------------------------------------------------------ a stored index
    #: version of :meth:`index_state`'s layout (a model file stores it with the index)
    INDEX_STATE_VERSION = 1

    def index_state(self):
        """The fitted cell layout as plain arrays, for storing in a model file: ``{"version",
        "backend": "TorchIVF", "slots": (n_cells, slot) int32 point indices (-1: empty)}``; None when the index is an
        exact search (features too large for a float32 key). :meth:`restore` rebuilds the same
        index from it and the same points without the k-means."""
        if getattr(self, "_exact_only", True) or not hasattr(self, "_slots"):
            return None
        return {"version": self.INDEX_STATE_VERSION, "backend": "TorchIVF",
                "slots": self._slots.reshape(self.nlist_, self.slot_).astype(np.int32)}

    def restore(self, X, state):
        """Fit on X with the cells of ``state`` (:meth:`index_state` of an index fitted on the
        same X) instead of the k-means: the same index as that fit, in a fraction of its time.
        ValueError if ``state`` does not describe a partition of X's rows (a wrong version,
        shape or index); the search parameters (``nprobe``, ...) are this object's."""
        if (not isinstance(state, dict) or state.get("backend", "TorchIVF") != "TorchIVF"
                or state.get("version") != self.INDEX_STATE_VERSION):
            raise ValueError(f"unsupported TorchIVF index state (version "
                             f"{state.get('version') if isinstance(state, dict) else None!r}, "
                             f"expected {self.INDEX_STATE_VERSION})")
        pad = np.asarray(state.get("slots"))
        n = len(X)
        if pad.ndim != 2 or pad.shape[1] < 1 or pad.dtype.kind not in "iu":
            raise ValueError(f"the TorchIVF index state needs a 2-D integer 'slots' table, got {pad.shape}")
        pad = pad.astype(np.int64)
        filled = pad[pad >= 0]
        if pad.min(initial=0) < -1 or len(filled) != n or (n and (filled.max() >= n or
                                                            np.bincount(filled, minlength=n).max() != 1)):
            raise ValueError(f"the TorchIVF index state does not partition the {n} points "
                             f"(it holds {len(filled)} entries)")
        if (pad[:, 0] < 0).any():
            raise ValueError("the TorchIVF index state has an empty cell")
        Xc = self._prepare(X)
        if self._exact_only:
            return self
        self._build(Xc, pad)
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

        g = torch.Generator().manual_seed(int_seed(self.random_state))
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
