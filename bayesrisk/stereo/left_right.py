"""The network's left-right disagreement with itself: a second estimate of the model part.

The network predicts the left view's disparity d_L from (left, right). Run on the mirrored
pair (flip(right), flip(left)) and flipped back, the same network predicts the right view's
disparity d_R (:func:`right_view_disparity`). The surface point seen at column x of the left
image lies at x - d_L(x) in the right image, so d_L(x) and d_R(x - d_L(x)) are two predictions
of the same disparity. If their errors about the Bayes predictor g* are independent and of the
same size, ``E[(d_L(x) - d_R(x - d_L(x)))**2] = 2 E[(g_hat - g*)**2]``: half the squared
disagreement estimates the network's excess risk, the paper's model part U_m (a two-member
ensemble over the views; the ground truth and its noise do not enter). One pixel gives one
sample of it, so :func:`left_right_disagreement` averages it over a square window
(:data:`LEFT_RIGHT_WINDOW`, chosen by the calibration likelihood; docs/algorithms.md).

Price: a second network pass per prediction (twice the network's time). Shapes: disparity
maps (B, H, W) px of the network's input; the map (B, H, W) px**2.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["LEFT_RIGHT_WINDOW", "check_window", "right_view_disparity", "left_right_disagreement"]

#: Side of the averaging window, px of the network's input (odd). Chosen among 1, 5, 9, 15, 25
#: and 41 by the Gaussian likelihood of the calibration scenes' errors (docs/algorithms.md).
LEFT_RIGHT_WINDOW = 15


def check_window(window) -> int:
    """``window`` checked: an odd integer >= 1 (px)."""
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1 or window % 2 == 0:
        raise ValueError(f"left_right_window must be an odd integer >= 1 (px), got {window!r}")
    return int(window)


def right_view_disparity(disparity_of_pair, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """(B, H, W) disparity of the right view, px: ``disparity_of_pair(left, right)`` (a (B, 3, H, W)
    pair -> its left view's (B, H, W) disparity) run on the mirrored pair and flipped back."""
    mirrored = disparity_of_pair(torch.flip(right, dims=(-1,)), torch.flip(left, dims=(-1,)))
    return torch.flip(mirrored, dims=(-1,))


def left_right_disagreement(left_disparity: torch.Tensor, right_disparity: torch.Tensor,
                            window: int = LEFT_RIGHT_WINDOW) -> torch.Tensor:
    """Half the squared disagreement ``(d_L(x) - d_R(x - d_L(x)))**2 / 2``, averaged over a
    ``window`` x ``window`` box, (B, H, W) float64 px**2.

    d_R is read at the non-integer column ``x - d_L(x)`` by linear interpolation. A pixel whose
    match falls outside the right image has no second prediction: the box averages only the
    pixels that have one, and a pixel with none in its box takes the image's mean.
    """
    if left_disparity.shape != right_disparity.shape or left_disparity.ndim != 3:
        raise ValueError("left_disparity and right_disparity must be (B, H, W) maps of one shape, got "
                         f"{tuple(left_disparity.shape)} and {tuple(right_disparity.shape)}")
    window = check_window(window)
    d, d_right = left_disparity.double(), right_disparity.double()
    width = d.shape[-1]
    column = torch.arange(width, dtype=torch.float64) - d
    has_match = (column >= 0) & (column <= width - 1)
    column = column.clamp(0, width - 1)
    x0 = column.floor().long()
    x1 = (x0 + 1).clamp_max(width - 1)
    t = column - x0
    matched = d_right.gather(-1, x0) * (1 - t) + d_right.gather(-1, x1) * t
    sq = torch.where(has_match, 0.5 * (d - matched) ** 2, 0.0)
    weight = has_match.double()
    if window > 1:
        box = dict(kernel_size=window, stride=1, padding=window // 2, count_include_pad=False)
        sq = F.avg_pool2d(sq[:, None], **box)[:, 0]
        weight = F.avg_pool2d(weight[:, None], **box)[:, 0]
    image_mean = sq.sum((-2, -1), keepdim=True) / weight.sum((-2, -1), keepdim=True).clamp_min(1e-12)
    return torch.where(weight > 0, sq / weight.clamp_min(1e-12), image_mean)
