"""Sample transforms: random crop, pad to a multiple, photometric augmentation, downscale.

:func:`pad_to_multiple` and :func:`unpad` are :mod:`bayesrisk.stereo.inference`'s, the one
padding convention of the library (bottom and right, the network's ``size_multiple``).

All functions work on samples that follow the stereo sample contract
(``docs/architecture.md``): ``left``/``right`` float32 tensors (3, H, W) in [0, 1],
``disparity`` float32 (H, W) in px (0 where unknown), ``valid`` bool (H, W); any other
(H, W) tensor entry (e.g. ``occluded``) is cropped/padded like ``valid``. They return new
dicts and never modify their input. Randomness comes from an explicit
:class:`numpy.random.Generator`, so a dataset item can be a pure function of
``(seed, epoch, index)``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .inference import pad_to_multiple, unpad

__all__ = [
    "random_crop",
    "center_crop",
    "pad_to_multiple",
    "unpad",
    "pad_sample",
    "PhotometricAugment",
    "downscale_sample",
]

_IMAGE_KEYS = ("left", "right")


def _hw(sample) -> tuple[int, int]:
    return int(sample["left"].shape[-2]), int(sample["left"].shape[-1])


def _crop(sample, y0: int, x0: int, h: int, w: int) -> dict:
    out = {}
    for key, value in sample.items():
        if isinstance(value, torch.Tensor) and value.ndim >= 2:
            out[key] = value[..., y0:y0 + h, x0:x0 + w]
        else:
            out[key] = value
    return out


def random_crop(sample: dict, crop_size, rng: np.random.Generator) -> dict:
    """Crop a random (h, w) window out of every (…, H, W) entry of a sample.

    Parameters
    ----------
    sample : dict
        Stereo sample (contract above).
    crop_size : tuple of int
        (h, w), px. A sample smaller than the crop is first padded (bottom/right, see
        :func:`pad_sample`; padded pixels are invalid).
    rng : numpy.random.Generator
        Source of the crop offset.

    Returns
    -------
    dict
        Cropped sample, entries of spatial shape (h, w).
    """
    ch, cw = (int(v) for v in crop_size)
    if ch <= 0 or cw <= 0:
        raise ValueError(f"crop_size must be positive, got {crop_size}")
    h, w = _hw(sample)
    if h < ch or w < cw:
        sample, _ = pad_sample(sample, target_size=(max(h, ch), max(w, cw)))
        h, w = _hw(sample)
    y0 = int(rng.integers(0, h - ch + 1))
    x0 = int(rng.integers(0, w - cw + 1))
    return _crop(sample, y0, x0, ch, cw)


def center_crop(sample: dict, crop_size) -> dict:
    """Crop the central (h, w) window of a sample (deterministic)."""
    ch, cw = (int(v) for v in crop_size)
    h, w = _hw(sample)
    if h < ch or w < cw:
        raise ValueError(f"cannot centre-crop {crop_size} out of a {h}x{w} sample")
    return _crop(sample, (h - ch) // 2, (w - cw) // 2, ch, cw)


def pad_sample(sample: dict, multiple: int = 1, mode: str = "replicate", target_size=None):
    """Pad a whole sample at the bottom and on the right (:func:`pad_to_multiple`).

    Images are padded with ``mode``; ``disparity`` with 0; ``valid`` and other bool maps
    with False (so padded pixels never count in losses or metrics).

    Returns
    -------
    padded : dict
    pad : tuple of int
        (bottom, right), px; :func:`unpad` crops predictions back.
    """
    h, w = _hw(sample)
    if target_size is None:
        target_size = (math.ceil(h / multiple) * multiple, math.ceil(w / multiple) * multiple)
    out, pad = {}, (0, 0)
    for key, value in sample.items():
        if isinstance(value, torch.Tensor) and value.ndim >= 2:
            m = mode if key in _IMAGE_KEYS else "zero"
            out[key], pad = pad_to_multiple(value, multiple, m, target_size=target_size)
        else:
            out[key] = value
    return out, pad


class PhotometricAugment:
    """Random gain, gamma and Gaussian noise applied independently to left and right.

    Parameters
    ----------
    gain : tuple of float, default (0.8, 1.2)
        Range of a global multiplicative gain per view.
    channel_gain : tuple of float, default (0.95, 1.05)
        Range of an extra per-channel gain per view (colour cast).
    gamma : tuple of float, default (0.8, 1.2)
        Range of the exponent ``I ** gamma`` per view.
    noise_std : tuple of float, default (0.0, 0.02)
        Range of the std of additive Gaussian noise per view, in [0, 1] intensity units.
    p : float, default 1.0
        Probability of augmenting a sample at all.

    Examples
    --------
    >>> import numpy as np, torch
    >>> aug = PhotometricAugment()
    >>> s = {"left": torch.rand(3, 4, 5), "right": torch.rand(3, 4, 5)}
    >>> out = aug(s, np.random.default_rng(0))
    >>> out["left"].shape
    torch.Size([3, 4, 5])
    """

    def __init__(self, gain=(0.8, 1.2), channel_gain=(0.95, 1.05), gamma=(0.8, 1.2),
                 noise_std=(0.0, 0.02), p=1.0):
        self.gain = gain
        self.channel_gain = channel_gain
        self.gamma = gamma
        self.noise_std = noise_std
        self.p = p

    def __repr__(self):
        return (f"PhotometricAugment(gain={self.gain}, channel_gain={self.channel_gain}, "
                f"gamma={self.gamma}, noise_std={self.noise_std}, p={self.p})")

    def _view(self, img: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        g = rng.uniform(*self.gain) * rng.uniform(*self.channel_gain, size=img.shape[0])
        gamma = rng.uniform(*self.gamma)
        std = rng.uniform(*self.noise_std)
        gen = torch.Generator().manual_seed(int(rng.integers(0, 2**63 - 1)))
        out = img.clamp(0, 1) ** gamma
        out = out * torch.as_tensor(g, dtype=img.dtype).view(-1, *([1] * (img.ndim - 1)))
        if std > 0:
            out = out + std * torch.randn(img.shape, generator=gen, dtype=img.dtype)
        return out.clamp_(0, 1)

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        """Return an augmented copy of ``sample`` (disparity and masks untouched)."""
        if self.p < 1 and rng.uniform() >= self.p:
            return dict(sample)
        out = dict(sample)
        for key in _IMAGE_KEYS:
            out[key] = self._view(sample[key], rng)
        return out


def downscale_sample(sample: dict, factor: float, min_valid_fraction: float = 0.5) -> dict:
    """Downscale a sample by ``factor`` (> 1 shrinks).

    Images are resized by area averaging. Disparities are averaged over the *valid* pixels
    of each output cell and divided by ``factor`` (disparity is in px of the new grid); an
    output pixel is valid when at least ``min_valid_fraction`` of its area was valid.
    Other bool maps (e.g. ``occluded``) become True where any covered pixel was True.

    Parameters
    ----------
    sample : dict
        Stereo sample with ``left``, ``right`` and optionally ``disparity``/``valid``.
    factor : float
        Scale factor >= 1; the output size is ``round(H / factor) x round(W / factor)``.
    min_valid_fraction : float, default 0.5
        See above.

    Returns
    -------
    dict
    """
    if factor is None or factor == 1:
        return dict(sample)
    if not factor >= 1:
        raise ValueError(f"downscale factor must be >= 1, got {factor}")
    h, w = _hw(sample)
    size = (max(1, round(h / factor)), max(1, round(w / factor)))

    def area(x):
        return F.interpolate(x[None].float() if x.ndim == 3 else x[None, None].float(),
                             size=size, mode="area")[0]

    out = dict(sample)
    for key in _IMAGE_KEYS:
        out[key] = area(sample[key]).clamp_(0, 1)
    valid = sample.get("valid")
    if "disparity" in sample:
        d = sample["disparity"]
        v = valid if valid is not None else torch.isfinite(d) & (d > 0)
        v = v & torch.isfinite(d)
        frac = area(v)[0]
        num = area(torch.where(v, d, torch.zeros_like(d)))[0]
        new_valid = frac >= max(min_valid_fraction, 1e-6)
        disp = torch.where(new_valid, num / frac.clamp_min(1e-6), torch.zeros_like(num))
        out["disparity"] = (disp / factor).float()
        out["valid"] = new_valid
    for key, value in sample.items():
        if key in ("valid", "disparity", *_IMAGE_KEYS):
            continue
        if isinstance(value, torch.Tensor) and value.dtype == torch.bool and value.ndim == 2:
            out[key] = area(value)[0] > 0
    return out
