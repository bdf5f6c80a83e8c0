"""Output heads of GwcNet and of the bayesrisk ordinal model.

Every aggregated volume (pre-hourglass and each hourglass) has a :class:`CostClassifier`
(3x3x3 conv-BN-ReLU then a 3x3x3 conv to one channel), giving a cost per disparity plane on the
1/4 grid, (B, D4, H4, W4).  :func:`upsample_costs` brings it to (B, D, H, W) by trilinear
interpolation (``align_corners=False``), D = ``max_disp``.

Bin convention (shared with ``bayesrisk.bins.make_bin_edges(max_disp, 0, max_disp)``)
-----------------------------------------------------------------------------------------
Disparity channel ``k`` (k = 0 .. D-1) of the logits is the one-pixel bin ``(k, k+1]`` with centre
``k + 0.5``.  ``softmax(logits, dim=1)`` is the PMF over these bins.  Both heads use these centres,
so the soft-argmin of the regression head equals the PMF mean of the ordinal head on the same
logits, and every predicted disparity lies in ``[0.5, D - 0.5]``.

The mapping from channel to bin is fixed by the supervision (the OR loss or the smooth-L1 on the
soft-argmin), not by geometry: with ``align_corners=False`` the upsampled channel ``k`` samples the
1/4-grid plane ``(k - 1.5) / 4``, i.e. a shift of about ``k - 1.5`` px, and the learnt 3-D
convolutions absorb this constant offset (GwcNet has the same one with centres ``k``).

- :class:`OrdinalHead`: returns the logits; the PMF statistics live in
  ``bayesrisk.distribution`` (``pmf_moments``, ``pmf_interval``).
- :class:`RegressionHead`: GwcNet's soft-argmin ``sum_k softmax_k * (k + 0.5)``, trained with
  smooth-L1 (the baseline); it returns the logits too, for var / entropy / confidence baselines.
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .aggregation import conv_bn_3d

__all__ = ["disparity_centers", "CostClassifier", "upsample_costs", "soft_argmin",
           "OrdinalHead", "RegressionHead", "make_head"]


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
    """Ordinal head: the K = max_disp logits per pixel; softmax over channels is the PMF.

    Parameters
    ----------
    max_disp : int
        Number of one-pixel bins ``K``.
    """

    kind = "ordinal"

    def __init__(self, max_disp: int):
        super().__init__()
        self.max_disp = int(max_disp)

    def forward(self, costs: torch.Tensor, image_size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
        """Upsample 1/4-grid costs.

        Parameters
        ----------
        costs : Tensor (B, D4, H4, W4)
        image_size : tuple (H, W)

        Returns
        -------
        dict
            ``"logits"``: (B, max_disp, H, W).
        """
        return {"logits": upsample_costs(costs, (self.max_disp, *image_size))}

    def extra_repr(self) -> str:
        return f"max_disp={self.max_disp}"


class RegressionHead(OrdinalHead):
    """GwcNet regression head: logits plus their soft-argmin disparity (smooth-L1 baseline)."""

    kind = "regression"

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


def make_head(kind: str, max_disp: int) -> OrdinalHead:
    """Build the head named ``kind`` (``"ordinal"`` or ``"regression"``)."""
    heads = {"ordinal": OrdinalHead, "regression": RegressionHead}
    if kind not in heads:
        raise ValueError(f"head must be one of {sorted(heads)}, got {kind!r}")
    return heads[kind](max_disp)
