"""Training losses (torch): ordinal regression, smooth-L1, Laplace NLL, and TSUD.

All losses take an optional boolean ``mask`` shaped like the target (``False`` =
ignore, e.g. pixels without ground truth) and a ``reduction`` of ``"none"`` (per-target
loss, masked entries 0), ``"mean"`` (average over masked-in targets; 0 when there are
none) or ``"sum"``. Masked-out targets may hold any value, NaN included.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ._validation import check_tsud_quantile

__all__ = ["ordinal_regression_loss", "smooth_l1_loss", "laplace_nll_loss", "tsud_mask"]

_REDUCTIONS = ("none", "mean", "sum")


def _check_mask(mask, target, name="mask"):
    if mask is None:
        return None
    if not torch.is_tensor(mask):
        mask = torch.as_tensor(np.asarray(mask))
    mask = mask.to(device=target.device)
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must be a boolean tensor, got dtype {mask.dtype}")
    if mask.shape != target.shape:
        raise ValueError(f"{name} must have the target's shape {tuple(target.shape)}, got {tuple(mask.shape)}")
    return mask


def _reduce(loss, mask, reduction):
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if mask is not None:
        loss = torch.where(mask, loss, torch.zeros((), dtype=loss.dtype, device=loss.device))
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    count = loss.numel() if mask is None else mask.sum()
    if mask is None:
        return loss.mean() if count else loss.sum()
    return loss.sum() / count.clamp(min=1).to(loss.dtype)


def _as_target(target, like):
    if not torch.is_tensor(target):
        target = torch.as_tensor(np.asarray(target))
    return target.to(device=like.device, dtype=like.dtype)


def ordinal_regression_loss(logits, target, edges, dim=-1, mask=None, reduction="mean"):
    """Ordinal regression (cumulative binary cross-entropy) loss from logits.

    With ``p = softmax(logits)`` over the ``K`` bins, ``F_k = sum_{j<=k} p_j`` and labels
    ``z_k = 1[y <= t_k]``, the per-target loss is

    ``-(1 / (K - 1)) sum_{k=1}^{K-1} [z_k log F_k + (1 - z_k) log(1 - F_k)]``

    (docs/algorithms.md section 2; the last threshold, where ``F_K = 1``, is dropped).
    ``log F_k`` and ``log(1 - F_k)`` come from cumulative sums of the softmax where they
    cannot underflow and from ``logcumsumexp`` of the logits (forward and backward) where they
    could, never from clamped probabilities, so the loss and its gradient are finite for
    logits of magnitude ``1e4`` in float32.

    Parameters
    ----------
    logits : torch.Tensor of shape (..., K, ...)
        Logits with the bins on axis ``dim``; ``K >= 2``.
    target : torch.Tensor or array-like
        Targets, target units, shaped like ``logits`` without axis ``dim``.
        Targets below ``t_0`` get ``z_k = 1`` for every ``k`` (all mass pushed into the
        first bin) and targets above ``t_K`` get ``z_k = 0`` (last bin): the loss treats
        out-of-range targets as if clipped to the range.
    edges : torch.Tensor or array-like of shape (K + 1,)
        Bin edges ``t_0 < ... < t_K``, target units.
    dim : int, default=-1
        The bin axis of ``logits`` (1 for ``(B, K, H, W)`` stereo volumes).
    mask : torch.Tensor of bool, optional
        Shaped like ``target``; ``False`` entries are ignored.
    reduction : {"mean", "none", "sum"}, default="mean"

    Returns
    -------
    torch.Tensor
        Scalar, or the per-target loss (shape of ``target``) for ``reduction="none"``.
        Non-negative, in nats per threshold.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.losses import ordinal_regression_loss
    >>> edges = torch.tensor([0.0, 1.0, 2.0, 3.0])
    >>> logits = torch.tensor([[10.0, -10.0, -10.0], [-10.0, -10.0, 10.0]])
    >>> float(ordinal_regression_loss(logits, torch.tensor([0.5, 2.5]), edges)) < 1e-3
    True
    """
    if not torch.is_tensor(logits) or not logits.is_floating_point():
        raise TypeError("logits must be a floating-point torch.Tensor")
    if logits.ndim == 0:
        raise ValueError("logits must have at least one dimension (the bins)")
    if not -logits.ndim <= dim < logits.ndim:
        raise ValueError(f"dim={dim} is out of range for logits with {logits.ndim} dimensions")
    dim = dim % logits.ndim
    n_bins = logits.shape[dim]
    if n_bins < 2:
        raise ValueError(f"the ordinal regression loss needs K >= 2 bins, got K={n_bins}")
    target = _as_target(target, logits)
    expected = logits.shape[:dim] + logits.shape[dim + 1:]
    if target.shape != expected:
        raise ValueError(
            f"target must have the logits' shape without the bin axis, {tuple(expected)}, "
            f"got {tuple(target.shape)}"
        )
    mask = _check_mask(mask, target)
    e = edges if torch.is_tensor(edges) else torch.as_tensor(np.asarray(edges, dtype=np.float64))
    if e.ndim != 1 or e.shape[0] != n_bins + 1:
        raise ValueError(f"edges must have shape ({n_bins + 1},) for K={n_bins} bins, got {tuple(e.shape)}")
    shape = [1] * logits.ndim
    shape[dim] = n_bins - 1
    thresholds = e[1:-1].to(device=logits.device, dtype=logits.dtype).reshape(shape)
    z = target.unsqueeze(dim) <= thresholds  # NaN targets give False (masked anyway)
    log_cdf, log_sf = _cumulative_log_probs(logits, dim)
    loss = -torch.where(z, log_cdf, log_sf).mean(dim)
    return _reduce(loss, mask, reduction)


def _cumulative_log_probs_exact(logits, dim):
    """log F_k and log(1 - F_k), k = 1..K-1, by forward and reverse logcumsumexp (stable)."""
    n_bins = logits.shape[dim]
    fwd = torch.logcumsumexp(logits, dim)
    log_cdf = fwd.narrow(dim, 0, n_bins - 1) - fwd.narrow(dim, n_bins - 1, 1)
    rev = torch.logcumsumexp(logits.flip(dim), dim).flip(dim)
    log_sf = rev.narrow(dim, 1, n_bins - 1) - rev.narrow(dim, 0, 1)
    # rounding can leave a value a few ulp above 0; a log-probability is <= 0
    return log_cdf.clamp(max=0.0), log_sf.clamp(max=0.0)


def _cumulative_log_probs(logits, dim):
    """log F_k and log(1 - F_k), k = 1..K-1, fast where that is exact, stable everywhere.

    The fast path sums the softmax forward and backward (a sum of positive terms: no
    cancellation, relative error ~K ulp) and takes logs; it is faster than logcumsumexp on
    CPU (docs/performance.md). Targets whose cumulative probabilities fall below ``1e8 * tiny``
    (i.e. would underflow: logits spread over more than ~70 nats) are recomputed with
    :func:`_cumulative_log_probs_exact`, so losses and gradients stay finite and exact for
    extreme logits (+-1e4) without clamping any probability.
    """
    n_bins = logits.shape[dim]
    p = torch.softmax(logits, dim)
    cdf = torch.cumsum(p, dim).narrow(dim, 0, n_bins - 1)
    sf = torch.cumsum(p.flip(dim), dim).flip(dim).narrow(dim, 1, n_bins - 1)
    tiny = torch.finfo(logits.dtype).tiny * 1e8
    bad = ((cdf < tiny) | (sf < tiny)).any(dim, keepdim=True)
    one = torch.ones((), dtype=logits.dtype, device=logits.device)
    log_cdf = torch.log(torch.where(bad, one, cdf)).clamp(max=0.0)
    log_sf = torch.log(torch.where(bad, one, sf)).clamp(max=0.0)
    if not bool(bad.any()):
        return log_cdf, log_sf
    sel = bad.squeeze(dim) if logits.ndim > 1 else bad.reshape(())
    if logits.ndim == 1:
        return _cumulative_log_probs_exact(logits, dim)
    exact_cdf, exact_sf = _cumulative_log_probs_exact(logits.movedim(dim, -1)[sel], -1)
    log_cdf = log_cdf.movedim(dim, -1).index_put((sel,), exact_cdf).movedim(-1, dim)
    log_sf = log_sf.movedim(dim, -1).index_put((sel,), exact_sf).movedim(-1, dim)
    return log_cdf, log_sf


def _sanitise(target, pred, mask):
    """Replace masked-out targets so NaNs there cannot reach the gradients."""
    if mask is None:
        return target
    return torch.where(mask, target, pred.detach())


def smooth_l1_loss(pred, target, mask=None, reduction="mean", beta=1.0):
    """Smooth-L1 (Huber) loss ``0.5 d**2 / beta`` if ``|d| < beta`` else ``|d| - beta/2``.

    Parameters
    ----------
    pred : torch.Tensor
        Predictions, target units.
    target : torch.Tensor or array-like
        Same shape as ``pred``.
    mask : torch.Tensor of bool, optional
        ``False`` entries are ignored.
    reduction : {"mean", "none", "sum"}, default="mean"
    beta : float, default=1.0
        Transition point, target units (1 px as in PSMNet/GwcNet).

    Returns
    -------
    torch.Tensor
        Scalar, or per-target loss for ``reduction="none"``; target units.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.losses import smooth_l1_loss
    >>> float(smooth_l1_loss(torch.tensor([0.0, 3.0]), torch.tensor([0.5, 0.0])))
    1.3125
    """
    target = _as_target(target, pred)
    if target.shape != pred.shape:
        raise ValueError(f"target must have pred's shape {tuple(pred.shape)}, got {tuple(target.shape)}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta!r}")
    mask = _check_mask(mask, target)
    target = _sanitise(target, pred, mask)
    loss = F.smooth_l1_loss(pred, target, reduction="none", beta=beta)
    return _reduce(loss, mask, reduction)


def laplace_nll_loss(pred, log_sigma, target, mask=None, reduction="mean"):
    """Laplace negative log-likelihood ``|pred - y| / sigma + log sigma`` (SEDNet's KG loss).

    The constant ``log 2`` is omitted.

    Parameters
    ----------
    pred : torch.Tensor
        Location (prediction), target units.
    log_sigma : torch.Tensor
        Log of the Laplace scale ``sigma`` (target units), same shape as ``pred``.
    target : torch.Tensor or array-like
        Same shape as ``pred``.
    mask : torch.Tensor of bool, optional
    reduction : {"mean", "none", "sum"}, default="mean"

    Returns
    -------
    torch.Tensor, scalar or per-target (nats).

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.losses import laplace_nll_loss
    >>> float(laplace_nll_loss(torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([3.0])))
    2.0
    """
    target = _as_target(target, pred)
    if target.shape != pred.shape or log_sigma.shape != pred.shape:
        raise ValueError(
            f"pred, log_sigma and target must have the same shape, got {tuple(pred.shape)}, "
            f"{tuple(log_sigma.shape)} and {tuple(target.shape)}"
        )
    mask = _check_mask(mask, target)
    target = _sanitise(target, pred, mask)
    if mask is not None:
        log_sigma = torch.where(mask, log_sigma, log_sigma.detach())
    loss = (pred - target).abs() * torch.exp(-log_sigma) + log_sigma
    return _reduce(loss, mask, reduction)


def _kth_smallest(values, k):
    return torch.kthvalue(values, k).values


def tsud_mask(data_uncertainty, valid, quantile):
    """Training on small-uncertainty data (TSUD): keep the least uncertain targets.

    Keeps the valid targets whose detached data uncertainty is ``<=`` the ``quantile``
    of the data uncertainty over all valid targets of the batch (linear interpolation
    between order statistics, as ``numpy.quantile``'s default). This is the paper's
    description (docs/algorithms.md section 2), not the released code, which thresholds at
    the batch mean and never activates. When to switch TSUD on (after half the epochs
    in the paper) is the caller's business.

    Parameters
    ----------
    data_uncertainty : torch.Tensor
        Predicted data uncertainty ``U_d`` per target (any shape); detached here.
        Non-finite values are never kept.
    valid : torch.Tensor of bool or None
        Same shape; ``False`` marks targets without ground truth. ``None`` = all valid.
    quantile : float in (0, 1]
        Fraction ``q`` (0.95 in the paper); ``1`` keeps every valid target.

    Returns
    -------
    torch.Tensor of bool, same shape: ``valid & (U_d <= threshold)``.

    Examples
    --------
    >>> import torch
    >>> from bayesrisk.losses import tsud_mask
    >>> u = torch.arange(10.0)
    >>> int(tsud_mask(u, torch.ones(10, dtype=torch.bool), 0.5).sum())
    5
    """
    check_tsud_quantile(quantile, "quantile", allow_none=False)
    if not torch.is_tensor(data_uncertainty):
        data_uncertainty = torch.as_tensor(np.asarray(data_uncertainty))
    u = data_uncertainty.detach()
    if valid is None:
        valid = torch.ones_like(u, dtype=torch.bool)
    valid = _check_mask(valid, u, name="valid")
    usable = valid & torch.isfinite(u)
    values = u[usable]
    n = values.numel()
    if n == 0:
        return usable
    pos = float(quantile) * (n - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, n - 1)
    v_lo = _kth_smallest(values, lo + 1)
    threshold = v_lo if hi == lo else v_lo + (pos - lo) * (_kth_smallest(values, hi + 1) - v_lo)
    return usable & (u <= threshold)
