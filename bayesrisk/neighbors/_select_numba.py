"""numba kernel of :class:`bayesrisk.neighbors.TorchBruteForce`'s ``selection="numba"``.

Optional: needs numba (``pip install 'bayesrisk[fast]'``). Importing this module
compiles nothing; the kernel is compiled on its first call (``cache=True``: once per
machine, then loaded from numba's on-disk cache).
"""
from __future__ import annotations

from numba import int64, njit, uint64

#: columns per vectorised "any key below the row's threshold?" check: 128 compiles to SIMD
#: compares, narrower chunks to slower gathers (docs/performance.md)
CHUNK = 128


@njit(nogil=True, cache=True)
def _insert(keys, cols, v, c):
    """Insert ``(v, c)`` into the ascending ``keys`` (k,) and their ``cols`` (k,),
    dropping the last (largest) entry; requires ``v < keys[-1]``."""
    p = keys.shape[0] - 1
    while p > 0 and keys[p - 1] > v:
        keys[p] = keys[p - 1]
        cols[p] = cols[p - 1]
        p -= 1
    keys[p] = v
    cols[p] = c


@njit(nogil=True, cache=True)
def merge_block(D, m, offset, keys, cols):
    """Merge the key block ``D[:, :m]`` into each row's ``k`` best, in place.

    Parameters
    ----------
    D : float32 array (b, >= m), C-contiguous
        Ranking keys of ``b`` queries against the indexed points ``offset .. offset + m``.
    m, offset : int
    keys : float32 array (b, k)
        Each row's ``k`` smallest keys so far, ascending (``+inf`` where none yet).
    cols : int64 array (b, k)
        Their column indices in the whole index.

    Each row is read in chunks of :data:`CHUNK` columns; a chunk is scanned element
    by element only when one of its keys is below the row's current ``k``-th best
    (``keys[i, -1]``), which after the first blocks is rare. Keys equal to the ``k``-th
    best are not inserted (ties broken by column order).
    """
    b = keys.shape[0]
    k = keys.shape[1]
    n_full = m // CHUNK
    for i in range(b):
        row = D[i]
        rk = keys[i]
        rc = cols[i]
        thr = rk[k - 1]
        for c in range(n_full):
            base = uint64(c) * uint64(CHUNK)  # unsigned: no wraparound, so SIMD loads
            hit = False
            for j in range(CHUNK):
                hit |= row[base + uint64(j)] < thr
            if hit:
                for j in range(CHUNK):
                    v = row[base + uint64(j)]
                    if v < thr:
                        _insert(rk, rc, v, int64(offset) + int64(base) + j)
                        thr = rk[k - 1]
        for j in range(n_full * CHUNK, m):
            v = row[j]
            if v < thr:
                _insert(rk, rc, v, offset + j)
                thr = rk[k - 1]
