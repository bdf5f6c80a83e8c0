"""Output heads of GwcNet and of the bayesrisk ordinal model.

Every aggregated volume (pre-hourglass and each hourglass) has a :class:`CostClassifier`
(3x3x3 conv-BN-ReLU then a 3x3x3 conv to one channel), giving a cost per disparity plane on the
1/4 grid, (B, D4, H4, W4).  :func:`upsample_costs` brings it to (B, D, H, W) by trilinear
interpolation (``align_corners=False``), D = ``max_disp``.

Bin convention (shared with ``bayesrisk.bins.make_bin_edges(max_disp, 0, max_disp)``)
-----------------------------------------------------------------------------------------
Default bins (``edges=None``): disparity channel ``k`` (k = 0 .. D-1) of the logits is the one-pixel
bin ``(k, k+1]`` with centre ``k + 0.5``.  ``softmax(logits, dim=1)`` is the PMF over these bins.
Both heads use these centres, so the soft-argmin of the regression head equals the PMF mean of the
ordinal head on the same logits, and every predicted disparity lies in ``[0.5, D - 0.5]``.

The mapping from channel to bin is fixed by the supervision (the OR loss or the smooth-L1 on the
soft-argmin), not by geometry: with ``align_corners=False`` the upsampled channel ``k`` samples the
1/4-grid plane ``(k - 1.5) / 4``, i.e. a shift of about ``k - 1.5`` px, and the learnt 3-D
convolutions absorb this constant offset (GwcNet has the same one with centres ``k``).

Other bins (``edges`` given: K bins on ``[0, max_disp]``, uniform or log spaced)
---------------------------------------------------------------------------------
The trilinear upsampling above is the continuous interpolant ``C(d)`` of the 1/4-grid costs,
sampled at the centres ``d = k + 0.5``: along the disparity axis it reads plane
``(d - 2) / 4`` (clamped to ``[0, D4 - 1]``).  For arbitrary edges :func:`sample_costs` evaluates
the same interpolant at the bin centres ``c_k`` (linear along disparity on the 1/4 grid, then
bilinear in space, which is trilinear interpolation at ``(c_k, y, x)``) and adds ``log w_k``, the log
of the bin width in px::

    logit_k = C(c_k) + log w_k,   p_k = softmax(logit)_k ~ exp(C(c_k)) w_k

so ``exp(C)`` is a density over disparity and ``p_k`` its midpoint-rule mass on bin k.  Narrow
(log-spaced, small-disparity) bins sample the interpolant densely and get a proportionally small
mass; for uniform bins ``log w_k`` is one constant, which changes neither the PMF nor the OR loss,
and with ``K = max_disp`` uniform bins (``log w_k = 0``) the formula is exactly the default head (the
default keeps the :func:`upsample_costs` code path, bit for bit).

- :class:`OrdinalHead`: returns the logits; the PMF statistics live in
  ``bayesrisk.distribution`` (``pmf_moments``, ``pmf_interval``).
- :class:`RegressionHead`: GwcNet's soft-argmin ``sum_k softmax_k * (k + 0.5)``, trained with
  smooth-L1 (the baseline); it returns the logits too, for var / entropy / confidence baselines.
  Default bins only.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .aggregation import conv_bn_3d

__all__ = ["disparity_centers", "CostClassifier", "upsample_costs", "upsample_costs_x4", "cost_sample_positions",
           "sample_costs", "soft_argmin", "OrdinalHead", "RegressionHead", "make_head"]


def disparity_centers(max_disp: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Centres ``k + 0.5`` of the bins ``(k, k+1]``, k = 0 .. max_disp-1; shape (max_disp,)."""
    return torch.arange(max_disp, device=device, dtype=dtype) + 0.5


class CostClassifier(nn.Module):
    """Aggregated volume (B, C, D4, H4, W4) -> one cost per disparity plane (B, D4, H4, W4)."""

    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            conv_bn_3d(channels, channels), nn.ReLU(inplace=True),
            nn.Conv3d(channels, 1, 3, padding=1, bias=False),
        )

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """(B, C, D4, H4, W4) -> (B, D4, H4, W4)."""
        return self.body(volume).squeeze(1)


def upsample_costs(costs: torch.Tensor, size: Tuple[int, int, int]) -> torch.Tensor:
    """Trilinear upsampling of 1/4-grid costs.

    Parameters
    ----------
    costs : Tensor (B, D4, H4, W4)
    size : tuple (D, H, W)

    Returns
    -------
    Tensor (B, D, H, W)
    """
    return F.interpolate(costs.unsqueeze(1), size=tuple(size), mode="trilinear",
                         align_corners=False).squeeze(1)


def _linear_x4(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Linear x4 upsampling of ``x`` along ``dim`` (``align_corners=False``, edges clamped).

    Output ``4 j + r`` samples the input at ``j + (r - 1.5) / 4``: weights 0.625 / 0.875 on ``x[j]``
    against ``x[j - 1]`` for r = 0, 1 and 0.125 / 0.375 on ``x[j + 1]`` against ``x[j]`` for r = 2, 3
    (exact binary fractions); ``x[-1]`` and ``x[n]`` are the replicated edges.
    """
    n = x.shape[dim]
    if n == 1:
        return x.repeat_interleave(4, dim)
    lower = torch.cat((x.narrow(dim, 0, 1), x.narrow(dim, 0, n - 1)), dim)     # x[j - 1]
    upper = torch.cat((x.narrow(dim, 1, n - 1), x.narrow(dim, n - 1, 1)), dim)  # x[j + 1]
    if torch.is_grad_enabled() and x.requires_grad:
        out = torch.stack((torch.lerp(lower, x, 0.625), torch.lerp(lower, x, 0.875),
                           torch.lerp(x, upper, 0.125), torch.lerp(x, upper, 0.375)), dim + 1)
    else:  # no autograd: written in place, no temporaries of the output's size
        shape = list(x.shape)
        shape.insert(dim + 1, 4)
        out = x.new_empty(shape)  # (..., n, 4, ...): phase r of input j at [j, r]
        torch.lerp(lower, x, 0.625, out=out.select(dim + 1, 0))
        torch.lerp(lower, x, 0.875, out=out.select(dim + 1, 1))
        torch.lerp(x, upper, 0.125, out=out.select(dim + 1, 2))
        torch.lerp(x, upper, 0.375, out=out.select(dim + 1, 3))
    shape = list(x.shape)
    shape[dim] = 4 * n
    return out.reshape(shape)


def upsample_costs_x4(costs: torch.Tensor) -> torch.Tensor:
    """:func:`upsample_costs` to exactly four times each size, as three separable linear passes.

    The same trilinear interpolant (``align_corners=False``) up to float rounding (measured max
    |diff| 4e-6 on logits of magnitude 18), two to three times faster on the CPU (docs/performance.md).
    Width first, then height, then the disparity planes, so the last and largest pass mixes
    whole contiguous planes.

    Parameters
    ----------
    costs : Tensor (B, D4, H4, W4)

    Returns
    -------
    Tensor (B, 4 D4, 4 H4, 4 W4)
    """
    return _linear_x4(_linear_x4(_linear_x4(costs, 3), 2), 1)


def cost_sample_positions(centers: torch.Tensor, d4: int):
    """Where the bin centres read the 1/4-grid costs along the disparity axis.

    Disparity ``d`` px maps to the fractional plane ``(d - 2) / 4`` clamped to ``[0, d4 - 1]``,
    the convention of trilinear ``align_corners=False`` upsampling to ``4 * d4`` planes (channel
    ``k``, centre ``k + 0.5``, reads plane ``(k - 1.5) / 4``).

    Parameters
    ----------
    centers : Tensor (K,), px
    d4 : int
        Planes of the 1/4-grid cost volume.

    Returns
    -------
    lower, upper : LongTensor (K,)
        Neighbouring planes (equal at the clamped ends).
    frac : Tensor (K,)
        Weight of ``upper``, in [0, 1).
    """
    pos = ((centers.double() - 2.0) / 4.0).clamp(0.0, float(d4 - 1))
    lower = pos.floor().long().clamp(max=d4 - 1)
    upper = (lower + 1).clamp(max=d4 - 1)
    frac = (pos - lower.double()).to(centers.dtype)
    return lower, upper, frac


def sample_costs(costs: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, frac: torch.Tensor,
                 image_size: Tuple[int, int], offset: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Trilinear interpolant of 1/4-grid costs at given disparity positions (see module notes).

    Linear interpolation between the planes ``lower`` and ``upper`` (weights ``1 - frac``,
    ``frac``; from :func:`cost_sample_positions`), plus an optional per-channel ``offset``, then
    bilinear upsampling (``align_corners=False``) to ``image_size``.

    Parameters
    ----------
    costs : Tensor (B, D4, H4, W4)
    lower, upper : LongTensor (K,)
    frac : Tensor (K,)
    image_size : tuple (H, W)
    offset : Tensor (K,) or None
        Added to channel k (e.g. ``log w_k``), on the 1/4 grid.

    Returns
    -------
    Tensor (B, K, H, W)
    """
    w = frac.to(costs.dtype).view(1, -1, 1, 1)
    planes = costs.index_select(1, lower) * (1.0 - w) + costs.index_select(1, upper) * w
    if offset is not None:
        planes = planes + offset.to(costs.dtype).view(1, -1, 1, 1)
    return F.interpolate(planes, size=tuple(image_size), mode="bilinear", align_corners=False)


def soft_argmin(logits: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """PMF mean over bin centres: ``sum_k softmax(logits)_k (k + 0.5)``.

    Parameters
    ----------
    logits : Tensor (B, D, H, W) (disparity axis ``dim``)

    Returns
    -------
    Tensor (B, H, W)
        Disparity in px, inside ``[0.5, D - 0.5]``.
    """
    prob = torch.softmax(logits, dim=dim)
    shape = [1] * logits.dim()
    shape[dim] = logits.shape[dim]
    centers = disparity_centers(logits.shape[dim], logits.device, logits.dtype).view(shape)
    return (prob * centers).sum(dim=dim)


class OrdinalHead(nn.Module):
    """Ordinal head: K logits per pixel; softmax over channels is the PMF over the bins.

    Parameters
    ----------
    max_disp : int
        Disparity range ``[0, max_disp]`` px; the costs have ``max_disp // 4`` planes.
    edges : array-like (K + 1,) or None
        Bin edges in px on ``[0, max_disp]``. None (default): the ``K = max_disp`` one-pixel
        bins, by trilinear upsampling (:func:`upsample_costs`). Otherwise the interpolant is
        sampled at the bin centres plus ``log`` of the bin widths (:func:`sample_costs`).
    """

    kind = "ordinal"

    def __init__(self, max_disp: int, edges=None):
        super().__init__()
        self.max_disp = int(max_disp)
        self.edges = None
        if edges is not None:
            e = np.asarray(edges, dtype=np.float64)
            if e.ndim != 1 or len(e) < 3 or not np.all(np.diff(e) > 0):
                raise ValueError(f"edges must be a strictly increasing 1-D array of >= 3 values, got {e!r}")
            if e[0] != 0.0 or e[-1] != float(self.max_disp):
                raise ValueError(f"edges must cover [0, max_disp={self.max_disp}], got [{e[0]}, {e[-1]}]")
            self.edges = e
            centers = torch.from_numpy(0.5 * (e[1:] + e[:-1]))
            lower, upper, frac = cost_sample_positions(centers, self.max_disp // 4)
            # non-persistent: derived from the config, so state dicts do not depend on the bins
            self.register_buffer("sample_lower", lower, persistent=False)
            self.register_buffer("sample_upper", upper, persistent=False)
            self.register_buffer("sample_frac", frac.float(), persistent=False)
            self.register_buffer("log_widths", torch.from_numpy(np.log(np.diff(e))).float(), persistent=False)
        #: default bins only: upsample by :func:`upsample_costs_x4` where the sizes are exactly
        #: four times the costs' (set on the inference copy of ``run_network(..., fast=True)``)
        self.separable_upsampling = False

    @property
    def num_bins(self) -> int:
        """K, logit channels."""
        return self.max_disp if self.edges is None else len(self.edges) - 1

    def forward(self, costs: torch.Tensor, image_size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
        """Logits at full resolution from 1/4-grid costs.

        Parameters
        ----------
        costs : Tensor (B, D4, H4, W4)
        image_size : tuple (H, W)

        Returns
        -------
        dict
            ``"logits"``: (B, K, H, W), K = ``num_bins``.
        """
        if self.edges is None:
            size = (self.max_disp, *image_size)
            if getattr(self, "separable_upsampling", False) and tuple(size) == tuple(4 * n for n in costs.shape[1:]):
                return {"logits": upsample_costs_x4(costs)}
            return {"logits": upsample_costs(costs, size)}
        return {"logits": sample_costs(costs, self.sample_lower, self.sample_upper, self.sample_frac,
                                       image_size, self.log_widths)}

    def extra_repr(self) -> str:
        if self.edges is None:
            return f"max_disp={self.max_disp}"
        return f"max_disp={self.max_disp}, num_bins={self.num_bins}"


class RegressionHead(OrdinalHead):
    """GwcNet regression head: logits plus their soft-argmin disparity (smooth-L1 baseline).

    Only the default one-pixel bins (``edges=None``).
    """

    kind = "regression"

    def __init__(self, max_disp: int, edges=None):
        if edges is not None:
            raise ValueError("the regression head (soft-argmin) supports only the default K = max_disp "
                             "one-pixel bins: leave n_bins=None and bin_spacing='uniform'")
        super().__init__(max_disp)

    def forward(self, costs: torch.Tensor, image_size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
        """Upsample 1/4-grid costs and regress disparity.

        Parameters
        ----------
        costs : Tensor (B, D4, H4, W4)
        image_size : tuple (H, W)

        Returns
        -------
        dict
            ``"logits"``: (B, max_disp, H, W); ``"disparity"``: (B, H, W) in px.
        """
        out = super().forward(costs, image_size)
        out["disparity"] = soft_argmin(out["logits"], dim=1)
        return out


def make_head(kind: str, max_disp: int, edges=None) -> OrdinalHead:
    """Build the head named ``kind`` (``"ordinal"`` or ``"regression"``); ``edges`` as in
    :class:`OrdinalHead` (None: the default one-pixel bins)."""
    heads = {"ordinal": OrdinalHead, "regression": RegressionHead}
    if kind not in heads:
        raise ValueError(f"head must be one of {sorted(heads)}, got {kind!r}")
    return heads[kind](max_disp, edges)
