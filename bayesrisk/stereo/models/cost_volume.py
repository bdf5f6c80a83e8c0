"""Cost volumes of GwcNet (Guo et al., CVPR 2019, section 3.2).

Both volumes live on the 1/4 feature grid with ``D4 = max_disp // 4`` disparity planes; plane
``i`` pairs the left pixel ``x`` with the right pixel ``x - i`` (a shift of ``4 i`` full-resolution
pixels).  Positions with ``x < i`` have no partner and are zero.

- **Group-wise correlation** (``groupwise_correlation``): the ``C`` feature channels are split
  into ``G`` groups of ``C / G`` channels; each group gives the mean of the channel-wise product,
  ``V[g, i, y, x] = <f_l^g(y, x), f_r^g(y, x - i)> / (C / G)``.  Output (B, G, D4, H, W).
- **Concatenation volume** (``concat_volume``): left and right features stacked,
  ``V[:, i, y, x] = [f_l(y, x), f_r(y, x - i)]``.  Output (B, 2 C_c, D4, H, W).
- GwcNet-gc feeds ``cat(gwc, concat)`` along channels (``build_cost_volume``).

Implementation
--------------
Two implementations of the correlation are offered and give identical values:

``"loop"``
    one vectorised product per disparity plane (D4 iterations of a full (B, C, H, W) product
    and a group mean).  Peak extra memory: one (B, C, H, W) product.
``"unfold"``
    no Python loop: the right features are zero-padded on the left by ``D4 - 1`` columns and
    ``Tensor.unfold`` gives a (B, G, C/G, H, W, D4) *view* of all shifted copies; one
    ``einsum`` contracts the group channels.  It materialises C x D4 x H x W values, i.e.
    ``C/G`` times the output, which is several GiB at KITTI size with the paper widths.

Measured on 2 CPU threads (``docs/stereo_model.md``) the loop is as fast or faster at every size
tried and far leaner in memory, so it is the default.  The concatenation volume is written plane by
plane into a preallocated tensor for the same reason.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

__all__ = ["groupwise_correlation", "concat_volume", "build_cost_volume"]


def _check_pair(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> None:
    if left.dim() != 4 or left.shape != right.shape:
        raise ValueError(f"features must be (B, C, H, W) and equal, got {tuple(left.shape)} "
                         f"and {tuple(right.shape)}")
    if num_disp < 1:
        raise ValueError(f"num_disp must be >= 1, got {num_disp}")


def groupwise_correlation(left: torch.Tensor, right: torch.Tensor, num_disp: int,
                          num_groups: int, method: str = "loop") -> torch.Tensor:
    """Group-wise correlation volume.

    Parameters
    ----------
    left, right : Tensor (B, C, H, W)
        Unary features of the two views on the 1/4 grid.
    num_disp : int
        Number of disparity planes ``D4`` (``max_disp // 4``).
    num_groups : int
        Number of groups ``G``; must divide ``C`` (paper: 40 groups of 8 channels).
    method : {"loop", "unfold"}
        See the module docstring; results are identical.

    Returns
    -------
    Tensor (B, G, D4, H, W)
        Mean over each group's channels of the left x shifted-right product.
    """
    _check_pair(left, right, num_disp)
    b, c, h, w = left.shape
    if num_groups < 1 or c % num_groups:
        raise ValueError(f"num_groups={num_groups} must divide the {c} feature channels")
    cpg = c // num_groups
    if method == "loop":
        volume = left.new_zeros((b, num_groups, num_disp, h, w))
        for i in range(min(num_disp, w)):
            prod = left[..., i:] * right[..., : w - i]
            volume[:, :, i, :, i:] = prod.view(b, num_groups, cpg, h, w - i).mean(dim=2)
        return volume
    if method == "unfold":
        padded = F.pad(right, (num_disp - 1, 0))                      # (B, C, H, W + D4 - 1)
        windows = padded.unfold(-1, num_disp, 1)                       # (B, C, H, W, D4) view
        # windows[..., x, j] = right[..., x - (D4 - 1) + j]; plane i = D4 - 1 - j
        windows = windows.view(b, num_groups, cpg, h, w, num_disp)
        volume = torch.einsum("bgchw,bgchwd->bgdhw", left.view(b, num_groups, cpg, h, w), windows)
        return volume.flip(2) / cpg
    raise ValueError(f"method must be 'loop' or 'unfold', got {method!r}")


def concat_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """Concatenation volume of GwcNet-gc (and PSMNet).

    Parameters
    ----------
    left, right : Tensor (B, C, H, W)
        Reduced concat features of the two views.
    num_disp : int
        Number of disparity planes ``D4``.

    Returns
    -------
    Tensor (B, 2 C, D4, H, W)
        Channels ``[:C]`` hold the left features, ``[C:]`` the right ones shifted by the plane
        index; zero where ``x < i``.
    """
    _check_pair(left, right, num_disp)
    b, c, h, w = left.shape
    volume = left.new_zeros((b, 2 * c, num_disp, h, w))
    for i in range(min(num_disp, w)):
        volume[:, :c, i, :, i:] = left[..., i:]
        volume[:, c:, i, :, i:] = right[..., : w - i]
    return volume


def build_cost_volume(left_gwc: torch.Tensor, right_gwc: torch.Tensor, num_disp: int,
                      num_groups: int, left_concat: Optional[torch.Tensor] = None,
                      right_concat: Optional[torch.Tensor] = None,
                      method: str = "loop") -> torch.Tensor:
    """Combined GwcNet cost volume.

    Parameters
    ----------
    left_gwc, right_gwc : Tensor (B, C, H, W)
        Unary features for the group-wise correlation.
    num_disp, num_groups : int
        ``D4`` and ``G``.
    left_concat, right_concat : Tensor (B, C_c, H, W), optional
        Concat features; when given the concatenation volume is appended (GwcNet-gc).
    method : str
        Correlation implementation, see :func:`groupwise_correlation`.

    Returns
    -------
    Tensor (B, G + 2 C_c, D4, H, W)
        Group-wise correlation first, then the concatenation volume if any.
    """
    volume = groupwise_correlation(left_gwc, right_gwc, num_disp, num_groups, method)
    if (left_concat is None) != (right_concat is None):
        raise ValueError("give both concat features or neither")
    if left_concat is not None:
        volume = torch.cat((volume, concat_volume(left_concat, right_concat, num_disp)), dim=1)
    return volume
