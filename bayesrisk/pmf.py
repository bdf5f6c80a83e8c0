"""Statistics of a PMF over bins on torch logits: moments, intervals, entropy, point estimates.

A model with ``K`` outputs per sample (per pixel) defines the PMF ``p = softmax(eta)`` over
bins (see :mod:`bayesrisk.bins`; conventions of docs/algorithms.md section 2, as
:class:`bayesrisk.distribution.BinnedDistribution`, the numpy counterpart). The functions
work directly on logits with the class axis at ``dim`` (e.g. ``(B, K, H, W)`` stereo cost
volumes, ``dim=1``), are vectorised and stable for logits of magnitude ``1e4``;
:func:`pmf_moments` is differentiable (the training losses use it).

Point estimates other than the mean (:func:`pmf_point_estimate`): the median
(:func:`pmf_median`, absolute loss) and the mean of the densest window around the most
probable bin (:func:`pmf_mode_mean`, a tolerance loss such as stereo's D1).
"""
from __future__ import annotations

import numpy as np

from ._validation import check_confidence_level
from .distribution import POINT_ESTIMATES, _check_radius

__all__ = [
    "pmf_moments",
    "pmf_interval",
    "pmf_entropy",
    "pmf_confidence",
    "pmf_median",
    "pmf_mode_mean",
    "pmf_point_estimate",
    "POINT_ESTIMATES",
]


def _torch():
    import torch

    return torch


def _along(values, logits, dim, name):
    """Turn a (K,) vector into a tensor broadcasting along ``dim`` of ``logits``."""
    torch = _torch()
    values = torch.as_tensor(np.asarray(values) if not torch.is_tensor(values) else values)
    values = values.to(device=logits.device, dtype=logits.dtype)
    if values.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(values.shape)}")
    shape = [1] * logits.ndim
    shape[dim] = -1
    return values.reshape(shape)


def _norm_dim(logits, dim):
    torch = _torch()
    if not torch.is_tensor(logits):
        raise TypeError(f"logits must be a torch.Tensor, got {type(logits).__name__}")
    if not logits.is_floating_point():
        raise TypeError(f"logits must be a floating-point tensor, got dtype {logits.dtype}")
    if logits.ndim == 0:
        raise ValueError("logits must have at least one dimension (the bins)")
    if not -logits.ndim <= dim < logits.ndim:
        raise ValueError(f"dim={dim} is out of range for logits with {logits.ndim} dimensions")
    return dim % logits.ndim


def pmf_moments(logits, centers, dim=-1, widths=None):
    """Mean and variance of ``softmax(logits)`` over bin centres (differentiable).

    Without autograd (``torch.no_grad()`` or logits that do not require grad) on the CPU,
    float32/float64 logits take a tiled path (:func:`_moments_tiled`: one ``exp`` and one
    small float64 GEMM per cache-sized tile, no softmax tensor; faster, see
    docs/performance.md) that returns the same values up to float
    rounding (more accurately: its sums are float64).

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
        Logits with the bins on axis ``dim``, floating point.
    centers : torch.Tensor or array-like of shape (K,)
        Bin centres, target units.
    dim : int, default=-1
        The bin axis.
    widths : torch.Tensor or array-like of shape (K,), optional
        Bin widths; when given, the within-bin variance ``sum_k p_k w_k**2 / 12`` is
        added to ``var``.

    Returns
    -------
    mean : torch.Tensor, logits' shape without ``dim``, target units.
    var : torch.Tensor, same shape, target units squared (``>= 0``).

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_moments
    >>> logits = torch.zeros(2, 4, 3, 5)                    # (B, K, H, W)
    >>> mean, var = pmf_moments(logits, torch.arange(4.0), dim=1)
    >>> mean.shape, float(mean[0, 0, 0]), float(var[0, 0, 0])
    (torch.Size([2, 3, 5]), 1.5, 1.25)
    """
    torch = _torch()
    dim = _norm_dim(logits, dim)
    c = _along(centers, logits, dim, "centers")
    if c.shape[dim] != logits.shape[dim]:
        raise ValueError(f"centers has {c.shape[dim]} entries but logits has {logits.shape[dim]} bins")
    w = None
    if widths is not None:
        w = _along(widths, logits, dim, "widths")
        if w.shape[dim] != logits.shape[dim]:
            raise ValueError(f"widths has {w.shape[dim]} entries but logits has {logits.shape[dim]} bins")
    if _tiled_eligible(logits):
        return _moments_tiled(logits, c.reshape(-1), dim, None if w is None else w.reshape(-1))
    p = torch.softmax(logits, dim=dim)
    mean = (p * c).sum(dim)
    var = (p * (c - mean.unsqueeze(dim)).square()).sum(dim)
    if w is not None:
        var = var + (p * (w.square() / 12.0)).sum(dim)
    return mean, var


#: elements (bins x pixels) per tile of :func:`_moments_tiled`: 4 MiB of float32 (measured best of 2-16 MiB)
_MOMENT_TILE = 1 << 20


def _tiled_eligible(logits) -> bool:
    """Whether :func:`_moments_tiled` serves ``logits`` (CPU float, no autograd, not empty)."""
    torch = _torch()
    return (logits.device.type == "cpu" and logits.dtype in (torch.float32, torch.float64)
            and not (torch.is_grad_enabled() and logits.requires_grad) and logits.numel() > 0)


def _tiled(logits, dim, tile_fn, n_out):
    """Apply ``tile_fn`` to cache-sized tiles of ``logits`` (CPU, no autograd): ``n_out`` maps of
    the logits' shape without ``dim``.

    ``tile_fn(t, buffers)`` gets a (K, n) view of ``_MOMENT_TILE`` values or fewer (bins first)
    and a per-worker dict for reusable buffers, and returns ``n_out`` tensors of shape (n,).
    Tiles are spread over ``torch.get_num_threads()`` threads, each running torch with one
    intra-op thread (``torch.set_num_threads(1)`` meanwhile, restored afterwards).
    """
    torch = _torch()
    x = logits.movedim(dim, 0)
    K, rest = x.shape[0], x.shape[1:]
    inner = rest[-1] if rest else 1
    x = x.reshape(K, -1, inner)  # a view for the usual layouts (a copy otherwise)
    outer = x.shape[1]
    cols = max(1, _MOMENT_TILE // K)
    rows, chunk = (max(1, cols // inner), inner) if inner <= cols else (1, cols)
    outs = [torch.empty((outer, inner), dtype=logits.dtype) for _ in range(n_out)]
    tiles = [(o, i) for o in range(0, outer, rows) for i in range(0, inner, chunk)]

    def work(part):
        buffers = {}
        for o, i in part:
            t = x[:, o:o + rows, i:i + chunk]
            for out, value in zip(outs, tile_fn(t.reshape(K, -1), buffers)):
                out[o:o + rows, i:i + chunk] = value.view(t.shape[1:])

    # threads over tiles, one torch thread each (as the NUQ search, bayesrisk.neighbors):
    # torch's own threads on these cache-sized ops stall on a loaded machine (measured
    # 0.14-0.7 s for the same call, against 0.19-0.20 s with these threads)
    from .scale.backends import run_one_thread_workers

    run_one_thread_workers(work, tiles, torch.get_num_threads())
    return tuple(out.view(rest) for out in outs)


def _buffer(buffers, name, n, dtype):
    """A reusable 1-d buffer of at least ``n`` values from a worker's ``buffers``: its first ``n``."""
    torch = _torch()
    buf = buffers.get(name)
    if buf is None or buf.numel() < n:
        buf = buffers[name] = torch.empty(n, dtype=dtype)
    return buf[:n]


def _moments_tiled(logits, c, dim, w=None, radius=None):
    """:func:`pmf_moments` without autograd, tile by tile (CPU); with ``radius``, also
    :func:`pmf_mode_mean` from the same tiles (returns mean, var, mode).

    Per cache-sized tile (:func:`_tiled`): shift by the maximum, one ``exp``, then the mass and
    the first two moments (and the within-bin term) in one small float64 GEMM with
    ``[1, c, c**2 (, w**2/12)]``; no softmax tensor of the logits' size is written. The float64
    sums make ``E[c**2] - mean**2`` exact to ~1e-12 relative, so the result is at least as
    accurate as the float32 two-pass formulas. The mode window reads the most probable bin from
    the same maximum and sums its ``2 radius + 1`` weights from the tile's ``exp`` while the tile
    is in cache (:func:`_window_mean`).
    """
    torch = _torch()
    c_t = c.to(logits.dtype)
    step = _uniform_step(c_t)
    c64 = c.double()
    W = torch.stack([torch.ones_like(c64), c64, c64 * c64]
                    + ([w.double().square() / 12.0] if w is not None else []))

    def tile(t, buffers):
        K, n = t.shape
        e = _buffer(buffers, "exp", K * n, logits.dtype).view(K, n)
        if radius is None:
            torch.sub(t, t.amax(0, keepdim=True), out=e).exp_()
        else:
            top_value, top = t.max(0, keepdim=True)
            torch.sub(t, top_value, out=e).exp_()
        e64 = _buffer(buffers, "exp64", K * n, torch.float64).view(K, n)
        e64.copy_(e)
        S = W @ e64
        mu = S[1] / S[0]
        v = (S[2] / S[0] - mu * mu).clamp_min_(0.0)
        if w is not None:
            v += S[3] / S[0]
        if radius is None:
            return mu, v
        return mu, v, _window_mean(e, c_t, top, radius, step=step)

    return _tiled(logits, dim, tile, 2 if radius is None else 3)


def _mode_tiled(logits, c, dim, radius):
    """:func:`pmf_mode_mean` tile by tile (CPU, no autograd): the maximum with its index, then
    ``exp`` of the ``2 radius + 1`` window logits only (no ``exp`` of the whole tile)."""
    c = c.to(logits.dtype)
    step = _uniform_step(c)

    def tile(t, buffers):
        top_value, top = t.max(0, keepdim=True)
        return (_window_mean(t, c, top, radius, top_value=top_value, step=step),)

    return _tiled(logits, dim, tile, 1)[0]


def _uniform_step(c):
    """The spacing of the bin centres ``c`` (K,) when they are evenly spaced (to 1e-6 of it), else None."""
    if c.numel() < 2:
        return None
    d = (c[1:] - c[:-1]).double()
    step = float(d[0])
    if step == 0.0 or float((d - step).abs().max()) > 1e-6 * abs(step):
        return None
    return step


def _window_mean(v, c, top, radius, top_value=None, step=None):
    """Mean of the bin centres ``c`` (K,) over the ``2 radius + 1`` bins around ``top`` (1, n),
    weighted by ``v`` (K, n), or by ``exp(v - top_value)`` when ``top_value`` (1, n) is given
    (``v`` are then logits); bins outside ``[0, K)`` weigh 0. One gather of the (2 radius + 1, n)
    window; with evenly spaced centres (``step``: their spacing, :func:`_uniform_step`) the mean
    is ``c[top] + step * (mean offset)``, without gathering centres. Returns (n,)."""
    torch = _torch()
    K = v.shape[0]
    radius = min(radius, K - 1)  # a wider window holds the same bins
    offsets = torch.arange(-radius, radius + 1, device=v.device)[:, None]
    idx = top + offsets
    held = idx.clamp(0, K - 1)
    weight = v.gather(0, held)
    if top_value is not None:
        weight = weight.sub_(top_value).exp_()
    weight = torch.where(held == idx, weight, torch.zeros((), dtype=weight.dtype, device=weight.device))
    den = weight.sum(0)
    if step is not None:
        shift = (offsets.to(weight.dtype).T @ weight)[0] / den
        return c[top[0]] + step * shift
    return (weight * c[held]).sum(0) / den


def pmf_interval(logits, edges, confidence_level=0.95, dim=-1):
    """Central edge interval of ``softmax(logits)`` (docs/algorithms.md section 2).

    ``k_lo = min{k : F_k >= (1-c)/2}``, ``k_hi = min{k : F_k >= (1+c)/2}``; the
    interval is ``[t_{k_lo-1}, t_{k_hi}]``. Not differentiable (computed without
    gradient tracking).

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
        Logits with the bins on axis ``dim``.
    edges : torch.Tensor or array-like of shape (K + 1,)
        Bin edges, target units.
    confidence_level : float in (0, 1), default=0.95
    dim : int, default=-1

    Returns
    -------
    lo, hi : torch.Tensor, logits' shape without ``dim``, target units.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_interval
    >>> logits = torch.log(torch.tensor([[0.01, 0.98, 0.01]]))
    >>> pmf_interval(logits, torch.tensor([0.0, 1.0, 2.0, 3.0]))
    (tensor([1.]), tensor([2.]))
    """
    torch = _torch()
    dim = _norm_dim(logits, dim)
    c = check_confidence_level(confidence_level, scalar=True)
    a, b = (1.0 - c) / 2.0, (1.0 + c) / 2.0
    n_bins = logits.shape[dim]
    e = torch.as_tensor(np.asarray(edges) if not torch.is_tensor(edges) else edges)
    e = e.to(device=logits.device, dtype=logits.dtype)
    if e.ndim != 1 or e.shape[0] != n_bins + 1:
        raise ValueError(f"edges must have shape ({n_bins + 1},) for {n_bins} bins, got {tuple(e.shape)}")
    with torch.no_grad():
        F = torch.softmax(logits, dim=dim).cumsum_(dim).narrow(dim, 0, n_bins - 1)
        lo_idx = (F < a).sum(dim)
        hi_idx = (F < b).sum(dim) + 1
        return e[lo_idx], e[hi_idx]


def pmf_entropy(logits, dim=-1):
    """Entropy ``-sum_k p_k log p_k`` of ``softmax(logits)`` in nats (differentiable).

    Stable for large logits (uses ``log_softmax``); bins with ``p_k = 0`` (e.g. logits of
    ``-inf``) contribute 0.

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
    dim : int, default=-1

    Returns
    -------
    torch.Tensor, logits' shape without ``dim``, nats, in ``[0, log K]``.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_entropy
    >>> round(float(pmf_entropy(torch.zeros(4))), 6) == round(float(torch.log(torch.tensor(4.0))), 6)
    True
    """
    torch = _torch()
    dim = _norm_dim(logits, dim)
    logp = torch.log_softmax(logits, dim=dim)
    p = logp.exp()
    return -(p * logp.masked_fill(p == 0, 0.0)).sum(dim)


def pmf_confidence(logits, dim=-1):
    """Largest probability ``max_k softmax(logits)_k`` (differentiable, stable).

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
    dim : int, default=-1

    Returns
    -------
    torch.Tensor, logits' shape without ``dim``, in ``(0, 1]``.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_confidence
    >>> float(pmf_confidence(torch.tensor([0.0, 0.0])))
    0.5
    """
    torch = _torch()
    dim = _norm_dim(logits, dim)
    return torch.exp(logits.amax(dim) - torch.logsumexp(logits, dim))


def pmf_median(logits, centers, dim=-1):
    """Median of ``softmax(logits)`` read as a piecewise-uniform density (no gradient).

    Bin ``k`` spans the midpoints between neighbouring centres (the outer bins extend half
    their neighbour's spacing), its mass spread evenly; the median is where that CDF
    crosses 1/2. Bayes estimate under the absolute loss.

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
    centers : torch.Tensor or array-like of shape (K,), increasing, target units.
    dim : int, default=-1

    Returns
    -------
    torch.Tensor, logits' shape without ``dim``, target units.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_median
    >>> float(pmf_median(torch.log(torch.tensor([0.25, 0.5, 0.25])), [0.0, 1.0, 2.0]))
    1.0
    """
    torch = _torch()
    dim = _norm_dim(logits, dim)
    n_bins = logits.shape[dim]
    c = _centers_vector(centers, logits, dim)
    if n_bins == 1:
        return c[0].expand(logits.select(dim, 0).shape).clone()
    mid = (c[1:] + c[:-1]) / 2
    lower = torch.cat([c[:1] - (mid[:1] - c[:1]), mid])
    upper = torch.cat([mid, c[-1:] + (c[-1:] - mid[-1:])])
    with torch.no_grad():
        p = torch.softmax(logits, dim=dim)
        cdf = p.cumsum(dim)
        j = (cdf < 0.5).sum(dim, keepdim=True).clamp_(max=n_bins - 1)
        below = (cdf.gather(dim, (j - 1).clamp_(min=0)) * (j > 0)).squeeze(dim)
        pj = p.gather(dim, j).squeeze(dim).clamp_(min=torch.finfo(p.dtype).tiny)
        j = j.squeeze(dim)
        frac = ((0.5 - below) / pj).clamp_(0.0, 1.0)
        return lower[j] + frac * (upper[j] - lower[j])


def _centers_vector(centers, logits, dim):
    """``centers`` as a (K,) tensor on the logits' device and dtype (K = ``logits.shape[dim]``)."""
    torch = _torch()
    n_bins = logits.shape[dim]
    c = torch.as_tensor(np.asarray(centers) if not torch.is_tensor(centers) else centers)
    c = c.to(device=logits.device, dtype=logits.dtype)
    if c.ndim != 1 or c.shape[0] != n_bins:
        raise ValueError(f"centers must have shape ({n_bins},), got {tuple(c.shape)}")
    return c


def pmf_mode_mean(logits, centers, dim=-1, radius=4):
    """Mean of ``softmax(logits)`` restricted to the bins within ``radius`` bins of its most
    probable bin (no gradient).

    A point on the PMF's main mode (the Bayes estimate under a tolerance loss, approximately);
    the window is summed by :func:`_window_mean`, as in the tiled moment pass.

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
    centers : torch.Tensor or array-like of shape (K,), target units.
    dim : int, default=-1
    radius : int >= 0
        Half-width of the window, in bins (0: the centre of the most probable bin).

    Returns
    -------
    torch.Tensor, logits' shape without ``dim``, target units.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_mode_mean
    >>> p = torch.tensor([0.3, 0.05, 0.0, 0.05, 0.6])       # bimodal: mean 2.6, between the modes
    >>> round(float(pmf_mode_mean(torch.log(p), [0.0, 1.0, 2.0, 3.0, 4.0], radius=1)), 3)
    3.923
    """
    torch = _torch()
    dim = _norm_dim(logits, dim)
    _check_radius(radius)
    n_bins = logits.shape[dim]
    c = _centers_vector(centers, logits, dim)
    with torch.no_grad():
        if _tiled_eligible(logits):
            return _mode_tiled(logits, c, dim, int(radius))
        x = logits.movedim(dim, 0)
        rest = x.shape[1:]
        x = x.reshape(n_bins, -1)
        top_value, top = x.max(0, keepdim=True)  # the first most probable bin on ties, as argmax
        return _window_mean(x, c, top, int(radius), top_value=top_value,
                            step=_uniform_step(c)).reshape(rest)


def pmf_point_estimate(logits, centers, dim=-1, estimate="mean", radius=4, widths=None, return_risk=True):
    """A point estimate of ``softmax(logits)`` and its expected squared error under the PMF.

    Parameters
    ----------
    logits, centers, dim, widths : as in :func:`pmf_moments`.
    estimate : {"mean", "median", "mode"}
        "mean": :func:`pmf_moments` (squared loss; differentiable); "median":
        :func:`pmf_median` (absolute loss); "mode": :func:`pmf_mode_mean` with ``radius``
        (tolerance loss).
    radius : int >= 0
        Window half-width in bins for "mode".
    return_risk : bool, default=True
        False: return the point only (for "median" and "mode" the moments are then not
        computed: on the CPU the mode reads only the window's ``exp``, about half the cost).

    Returns
    -------
    point : torch.Tensor, logits' shape without ``dim``, target units.
    risk : torch.Tensor, same shape, target units squared: ``E_p[(Y - point)**2] = var +
        (mean - point)**2`` (the PMF variance for "mean"), the data uncertainty of that point.
        Only with ``return_risk=True``.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.pmf import pmf_point_estimate
    >>> logits = torch.log(torch.tensor([0.5, 0.0, 0.0, 0.5]))
    >>> [float(v) for v in pmf_point_estimate(logits, [0.0, 1.0, 2.0, 3.0], estimate="mode", radius=0)]
    [0.0, 4.5]
    """
    if estimate not in POINT_ESTIMATES:
        raise ValueError(f"estimate must be one of {POINT_ESTIMATES}, got {estimate!r}")
    if not return_risk:
        if estimate == "mean":
            return pmf_moments(logits, centers, dim=dim, widths=widths)[0]
        if estimate == "median":
            return pmf_median(logits, centers, dim=dim)
        return pmf_mode_mean(logits, centers, dim=dim, radius=radius)
    if estimate == "mode" and widths is None and _tiled_eligible(logits):
        # one tiled pass for the moments and the window (CPU, no autograd)
        _check_radius(radius)
        dim = _norm_dim(logits, dim)
        mean, var, point = _moments_tiled(logits, _centers_vector(centers, logits, dim), dim, radius=int(radius))
        return point, var + (mean - point) ** 2
    mean, var = pmf_moments(logits, centers, dim=dim, widths=widths)
    if estimate == "mean":
        return mean, var
    point = pmf_median(logits, centers, dim=dim) if estimate == "median" else pmf_mode_mean(
        logits, centers, dim=dim, radius=radius)
    return point, var + (mean - point) ** 2
