"""Prediction at another scale (the pipeline's ``inference_scale``).

The pair is resized by a factor s (0 < s <= ``MAX_SCALE``) before the network, and every map is
brought back to the input size afterwards: disparities and interval bounds are divided by the
horizontal factor, variances (px**2) by its square, so outputs are always in px of the input
images. A factor below 1 fits wide disparity ranges into ``max_disp`` (and is faster); above 1 it
gives scenes with small disparities more bins and more feature cells per pixel of disparity
(and costs s**2 the time).

"auto" runs a coarse pass at a quarter of the size (:data:`AUTO_PROBE_SCALE`; half size for pairs
whose shorter side is under 128 px, none under 64 px) and picks the factor that brings the 98th percentile of
the disparity to 80 % of ``max_disp``, within ``[max(0.2, 32 / min(H, W)), max_auto_scale]``
(``max_auto_scale = 1``: never enlarge, the default); factors within 10 % of 1 become 1.
"auto" never enlarges a pair whose longer side is more than ``AUTO_MAX_ASPECT`` times its shorter
one (a ``UserWarning`` says so): the network's 3-D convolutions are slower per voxel on such thin
cost volumes (docs/performance.md), so an enlargement there costs minutes for a marginal gain. Pass a number as ``inference_scale`` to enlarge anyway.
"""
from __future__ import annotations

import warnings

import numpy as np
import torch
import torch.nn.functional as F

from ..pmf import pmf_moments

__all__ = ["resize_images", "resize_map", "resolve_scale", "check_max_auto_scale", "maps_to_input", "disparity_to_input", "variance_to_input",
           "MAX_SCALE", "AUTO_MAX_ASPECT", "AUTO_PROBE_SCALE"]

#: the largest resize factor accepted (an enlargement of 4 costs 16x the forward's time and memory)
MAX_SCALE = 4.0
#: "auto" does not enlarge pairs more elongated than this (longer side / shorter side)
AUTO_MAX_ASPECT = 8.0
#: Size factor of "auto"'s coarse pass (its choices against a half-size pass on the validation
#: groups, and its time: docs/performance.md)
AUTO_PROBE_SCALE = 0.25
#: The coarse pass's shorter side is at least this many px (else the next larger factor, 0.5; else none)
AUTO_PROBE_MIN_SIDE = 32


def _is_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))


def check_max_auto_scale(value) -> float:
    """``max_auto_scale`` checked: a number in [1, MAX_SCALE]."""
    if not _is_number(value) or not 1 <= value <= MAX_SCALE:
        raise ValueError(f"max_auto_scale must be a number in [1, {MAX_SCALE:g}], got {value!r}")
    return float(value)


def resize_images(images: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, 3, H, W) images resized by ``scale`` (antialiased bilinear), at least 16x16."""
    h, w = images.shape[-2:]
    size = (max(16, round(h * scale)), max(16, round(w * scale)))
    return F.interpolate(images, size=size, mode="bilinear", antialias=True, align_corners=False).clamp_(0, 1)


def resize_map(maps: torch.Tensor, size) -> torch.Tensor:
    """(B, h, w) maps bilinearly resampled to ``size`` (values unchanged: rescale them yourself)."""
    return F.interpolate(maps[:, None].double() if maps.dtype == torch.float64 else maps[:, None].float(),
                         size=tuple(size), mode="bilinear", align_corners=False)[:, 0].to(maps.dtype)


def disparity_to_input(disparity: torch.Tensor, size) -> torch.Tensor:
    """A (B, h, w) disparity map (px, or an interval bound) of the resized pair -> (B, H, W) in px
    of the input ``size`` (H, W): resampled and multiplied by the horizontal factor ``W / w``."""
    return resize_map(disparity, size) * (size[1] / disparity.shape[-1])


def variance_to_input(variance: torch.Tensor, size) -> torch.Tensor:
    """A (B, h, w) variance map (px**2 of the resized pair) -> (B, H, W) px**2 of the input
    ``size`` (H, W): resampled and multiplied by the square of the horizontal factor ``W / w``."""
    return resize_map(variance, size) * (size[1] / variance.shape[-1]) ** 2


def resolve_scale(inference_scale, forward, left, right, centers, max_disp, max_auto_scale=1.0) -> float:
    """The factor of one prediction: ``inference_scale`` checked, or "auto" resolved with a
    coarse ``forward`` of the (B, 3, H, W) pair (``centers``: bin centres px) within
    ``max_auto_scale``."""
    s = inference_scale
    if isinstance(s, str):
        if s != "auto":
            raise ValueError(f"inference_scale must be a number in (0, {MAX_SCALE:g}] or 'auto', got {s!r}")
        upper = check_max_auto_scale(max_auto_scale)
        h, w = left.shape[-2:]
        coarse = next((c for c in (AUTO_PROBE_SCALE, 0.5) if min(h, w) * c >= AUTO_PROBE_MIN_SIDE), None)
        if coarse is None:
            return 1.0
        logits, _ = forward(resize_images(left, coarse), resize_images(right, coarse))
        mean, _ = pmf_moments(logits, centers, dim=1)
        p98 = float(torch.quantile(mean.flatten()[:: max(1, mean.numel() // 200_000)], 0.98)) / coarse
        s = min(upper, 0.8 * float(max_disp) / max(p98, 1e-6))
        s = max(s, 32.0 / min(h, w), 0.2)
        if s >= 1.1 and max(h, w) > AUTO_MAX_ASPECT * min(h, w):
            warnings.warn(
                f"inference_scale='auto' would enlarge this {h}x{w} pair {s:.2f} times; it is more than "
                f"{AUTO_MAX_ASPECT:g} times longer than wide (or tall), where the network is several times slower "
                "per pixel, so it runs at scale 1; pass inference_scale=<number> to enlarge it anyway",
                UserWarning, stacklevel=4)
            return 1.0
        return 1.0 if 0.9 <= s < 1.1 else float(s)
    if not _is_number(s) or not 0 < s <= MAX_SCALE:
        raise ValueError(f"inference_scale must be a number in (0, {MAX_SCALE:g}] or 'auto', got {s!r}")
    return float(s)


def maps_to_input(mean, data, model, bounds, size, *, data_is_variance):
    """Maps of the resized pair -> maps of the input ``size`` (H, W), in its px (px**2).

    ``bounds`` is a list of interval bounds (px; may be empty); ``data`` is rescaled as a
    variance only when ``data_is_variance``. Returns (mean, data, model, bounds).
    """
    factor = size[1] / mean.shape[-1]  # px of the input per px of the resized pair, horizontally
    mean, *bounds = (disparity_to_input(t, size) for t in (mean, *bounds))
    data = resize_map(data, size) * (factor ** 2 if data_is_variance else 1.0)
    model = None if model is None else variance_to_input(model, size)
    return mean, data, model, bounds
