"""Exact top-k selection on torch shared by the brute force and IVF backends.

The ranking key ``||x||^2 - 2 <q, x>`` of centred points comes from one float32 GEMM of the
augmented rows ``[-2q, 1]`` and ``[x, ||x||^2]``; :func:`_smallest` is the exact two-stage
selection over interleaved column groups, :func:`_merge_best` / :func:`_merge_pool` merge a
block's candidates into the running best, and the numba kernel (``_select_numba``, the
``fast`` extra) replaces them when it pays.
"""
from __future__ import annotations

import sys

import numpy as np


_SELECTIONS = ("auto", "torch", "numba")

#: TorchBruteForce(selection="auto") takes the numba selection for a call of this many
#: (query, point) pairs or more (and for any call once its kernel is loaded): from here its
#: per-pair saving over the torch selection repays its once-per-process cost (import + kernel
#: load); one NUQ predict chunk of 10 000 queries against 50 000 points. See docs/performance.md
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
