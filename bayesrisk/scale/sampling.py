"""Seeded per-image pixel budgets for NUQ training sets.

A KITTI-sized training set has ~93 million labelled pixels (200 images x ~465 000); NUQ
needs far fewer, and docs/algorithms.md section 9 asks for a fixed budget of valid cells per
image on the network's native 1/4 grid (upsampled embeddings create near-duplicate
neighbours that inflate the kernel mass). :func:`sample_pixels` draws that budget:

- ``"random"``: uniform without replacement among the valid cells (what
  :meth:`StereoUncertaintyPipeline.extract_embeddings` does);
- ``"stratified"``: the valid cells are split into ``n_strata`` bins of ``values``
  (ground-truth disparity, or the trained network's error; equal-width bins over the
  image's range by default, or quantile bins, or given edges) and the budget is spread
  evenly over the bins (a bin with too few cells gives its remainder to the
  others), so that rare disparities / large errors are represented in the kernel sums
  instead of being drowned by the road and the sky.

Stratifying changes the training distribution that NUQ's density ``S(x)`` estimates:
the kernel mass (hence ``tau^2``) becomes relative to the stratified sample. That is the
point when the rare regions are under-sampled; compare AUSE on held-out images before
adopting it (docs/scaling.md has the recipe).
"""
from __future__ import annotations

import numpy as np

__all__ = ["sample_pixels"]


def _even_split(budget, capacity):
    """Split ``budget`` over bins with ``capacity`` cells each, as evenly as possible."""
    take = np.zeros(len(capacity), dtype=np.int64)
    left = int(budget)
    open_ = capacity > 0
    while left > 0 and open_.any():
        share = max(1, left // int(open_.sum()))
        for b in np.flatnonzero(open_):
            add = min(share, capacity[b] - take[b], left)
            take[b] += add
            left -= add
            if left == 0:
                break
        open_ = take < capacity
    return take


def sample_pixels(valid, budget, *, strategy="random", values=None, n_strata=8, bins="uniform",
                  seed=0):
    """Flat indices of at most ``budget`` valid pixels, drawn reproducibly.

    Parameters
    ----------
    valid : array-like of bool, any shape (e.g. the (H/4, W/4) valid-cell map)
    budget : int
        Pixels per image (all valid ones when there are fewer).
    strategy : {"random", "stratified"}
    values : array-like like ``valid`` or None
        Stratification variable (disparity in px, or absolute error); required for
        "stratified". Non-finite values are treated as invalid.
    n_strata : int
        Number of strata (ignored when ``bins`` is an array of edges).
    bins : {"uniform", "quantile"} or array-like of edges
        "uniform": equal-width bins between the smallest and largest valid value (a
        rare disparity range gets as many pixels as a common one); "quantile": bins with
        equal numbers of pixels (variance reduction only: the sample keeps the image's
        distribution); an increasing array: inner bin edges in ``values`` units (e.g.
        ``[1, 3, 10]`` px of error).
    seed : int or sequence of int
        Seed of ``numpy.random.default_rng``; use e.g. ``[random_state, image_index]``
        so that every image gets its own stream.

    Returns
    -------
    ndarray of int64, sorted flat indices into ``valid.ravel()``.

    Examples
    --------
    >>> import numpy as np
    >>> valid = np.ones((4, 5), bool)
    >>> sample_pixels(valid, 3, seed=0).shape
    (3,)
    >>> disp = np.arange(20.0).reshape(4, 5)
    >>> idx = sample_pixels(valid, 4, strategy="stratified", values=disp, n_strata=4)
    >>> np.sort(disp.ravel()[idx] // 5).tolist()   # one pixel per disparity quartile
    [0.0, 1.0, 2.0, 3.0]
    """
    valid = np.asarray(valid, dtype=bool).ravel()
    budget = int(budget)
    if budget < 1:
        raise ValueError(f"budget must be >= 1, got {budget}")
    if strategy not in ("random", "stratified"):
        raise ValueError(f"strategy must be 'random' or 'stratified', got {strategy!r}")
    rng = np.random.default_rng(seed)
    if strategy == "stratified":
        if values is None:
            raise ValueError("strategy='stratified' needs values (disparity or error per pixel)")
        v = np.asarray(values, dtype=np.float64).ravel()
        if v.shape != valid.shape:
            raise ValueError(f"values has {v.size} entries, valid has {valid.size}")
        valid = valid & np.isfinite(v)
    cand = np.flatnonzero(valid)
    if len(cand) <= budget:
        return cand.astype(np.int64)
    if strategy == "random":
        return np.sort(rng.choice(cand, size=budget, replace=False)).astype(np.int64)
    vc = v[cand]
    if isinstance(bins, str):
        if int(n_strata) < 1:
            raise ValueError(f"n_strata must be >= 1, got {n_strata}")
        inner = np.linspace(0, 1, int(n_strata) + 1)[1:-1]
        if bins == "uniform":
            edges = vc.min() + inner * (vc.max() - vc.min())
        elif bins == "quantile":
            edges = np.quantile(vc, inner)
        else:
            raise ValueError(f"bins must be 'uniform', 'quantile' or an array of edges, got {bins!r}")
    else:
        edges = np.asarray(bins, dtype=np.float64).ravel()
        if np.any(np.diff(edges) <= 0):
            raise ValueError("bins edges must be strictly increasing")
    label = np.searchsorted(edges, vc, side="right")
    capacity = np.bincount(label, minlength=len(edges) + 1)
    take = _even_split(budget, capacity)
    out = [rng.choice(cand[label == b], size=int(t), replace=False)
           for b, t in enumerate(take) if t > 0]
    return np.sort(np.concatenate(out)).astype(np.int64)
