"""Training augmentation for real-world stereo: spatial scale, crop, asymmetric photometry, occlusion.

The strong real-data stereo methods (RAFT-Stereo, CREStereo) train with augmentation that makes
the two views disagree the way real cameras do; this module follows their recipe in our own
terms:

- **spatial**: a random zoom (log-uniform ``scale_range``) with an optional extra horizontal
  stretch; the disparity is multiplied by the horizontal factor (it is a horizontal distance in
  px). Ground truth is resampled by nearest neighbour, so no disparity is ever invented between
  a foreground and a background pixel. Then a random crop.
- **photometric**: brightness, contrast, saturation, hue and gamma jitter, the same for both
  views or (with probability ``asymmetric_prob``) drawn independently per view; per-view blur,
  Gaussian noise and JPEG re-compression.
- **occlusion**: with probability ``eraser_prob`` one or two rectangles of the *right* view are
  filled with the view's mean colour (CREStereo/RAFT's "eraser"), so the network learns to
  fall back on context where the match is missing.
- **vertical flip** (``vflip_prob``): both views and the ground truth, which keeps the epipolar
  geometry.

Every draw comes from the ``numpy.random.Generator`` passed in, so an item is a pure function of
``(seed, epoch, index)`` (:class:`AugmentedCrops`).
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from .training import EpochSeeded

__all__ = ["StereoAugment", "AugmentedCrops"]


def _rgb_to_gray(img: np.ndarray) -> np.ndarray:
    return (0.299 * img[..., 0] + 0.587 * img[..., 1] + 0.114 * img[..., 2])[..., None]


class StereoAugment:
    """Random zoom/stretch + crop + photometric and occlusion augmentation of a stereo sample.

    Parameters
    ----------
    crop_size : (int, int)
        Output (H, W), px. Samples smaller than the crop after scaling are zero-padded
        (padded pixels are invalid).
    scale_range : (float, float)
        Range of the zoom factor (log-uniform); 1 keeps the size.
    stretch_prob, stretch_range : float, (float, float)
        Probability and range of an extra horizontal factor (log-uniform).
    brightness, contrast, saturation : float
        Jitter amplitudes: factors drawn from ``[1 - a, 1 + a]``.
    hue : float
        Hue shift amplitude as a fraction of the colour circle.
    gamma : (float, float)
        Range of the gamma exponent.
    asymmetric_prob : float
        Probability that the two views get independent colour jitter.
    blur_prob, blur_sigma : float, (float, float)
        Per-view probability and sigma range (px) of a Gaussian blur.
    noise_std : (float, float)
        Range of the std of additive Gaussian noise, intensity units in [0, 1].
    jpeg_prob, jpeg_quality : float, (int, int)
        Per-view probability and quality range of JPEG re-compression.
    eraser_prob, eraser_size : float, (int, int)
        Probability of occluding 1-2 rectangles of the right view, and their side range (px).
    vflip_prob : float
        Probability of flipping both views and the ground truth upside down.
    max_disp : float or None
        Pixels whose scaled disparity is not in (0, max_disp) become invalid.
    """

    def __init__(self, crop_size=(128, 320), *, scale_range=(0.6, 1.1), stretch_prob=0.2,
                 stretch_range=(0.9, 1.1), brightness=0.4, contrast=0.4, saturation=0.4, hue=0.08,
                 gamma=(0.75, 1.33), asymmetric_prob=0.2, blur_prob=0.2, blur_sigma=(0.3, 1.2),
                 noise_std=(0.0, 0.02), jpeg_prob=0.2, jpeg_quality=(30, 95), eraser_prob=0.5,
                 eraser_size=(30, 90), vflip_prob=0.1, max_disp=None):
        self.crop_size = (int(crop_size[0]), int(crop_size[1]))
        self.scale_range = tuple(float(v) for v in scale_range)
        self.stretch_prob = float(stretch_prob)
        self.stretch_range = tuple(float(v) for v in stretch_range)
        self.brightness, self.contrast = float(brightness), float(contrast)
        self.saturation, self.hue = float(saturation), float(hue)
        self.gamma = tuple(float(v) for v in gamma)
        self.asymmetric_prob = float(asymmetric_prob)
        self.blur_prob, self.blur_sigma = float(blur_prob), tuple(float(v) for v in blur_sigma)
        self.noise_std = tuple(float(v) for v in noise_std)
        self.jpeg_prob, self.jpeg_quality = float(jpeg_prob), tuple(int(v) for v in jpeg_quality)
        self.eraser_prob, self.eraser_size = float(eraser_prob), tuple(int(v) for v in eraser_size)
        self.vflip_prob = float(vflip_prob)
        self.max_disp = None if max_disp is None else float(max_disp)
        if min(self.crop_size) < 16:
            raise ValueError(f"crop_size must be at least 16x16, got {crop_size}")
        if not 0 < self.scale_range[0] <= self.scale_range[1]:
            raise ValueError(f"scale_range must be 0 < low <= high, got {scale_range}")
        for name in ("stretch_prob", "asymmetric_prob", "blur_prob", "jpeg_prob", "eraser_prob", "vflip_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")

    def __repr__(self):
        return f"StereoAugment(crop_size={self.crop_size}, scale_range={self.scale_range})"

    # ------------------------------------------------------------------ spatial
    @staticmethod
    def _log_uniform(rng, lo, hi) -> float:
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))

    def _spatial(self, left, right, disp, valid, rng):
        """Zoom/stretch, then crop; returns numpy arrays (h, w, 3), (h, w, 3), (h, w), (h, w)."""
        ch, cw = self.crop_size
        h, w = disp.shape
        sy = self._log_uniform(rng, *self.scale_range)
        sx = sy * (self._log_uniform(rng, *self.stretch_range) if rng.uniform() < self.stretch_prob else 1.0)
        # never shrink below the crop (a crop of padding teaches nothing)
        sy = max(sy, (ch + 1) / h)
        sx = max(sx, (cw + 1) / w)
        nh, nw = max(ch, int(round(h * sy))), max(cw, int(round(w * sx)))
        if (nh, nw) != (h, w):
            interp = cv2.INTER_AREA if sx * sy < 1 else cv2.INTER_LINEAR
            left = cv2.resize(left, (nw, nh), interpolation=interp)
            right = cv2.resize(right, (nw, nh), interpolation=interp)
            disp = cv2.resize(disp, (nw, nh), interpolation=cv2.INTER_NEAREST) * np.float32(nw / w)
            valid = cv2.resize(valid.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
        y0 = int(rng.integers(0, nh - ch + 1))
        x0 = int(rng.integers(0, nw - cw + 1))
        sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
        return left[sl], right[sl], disp[sl], valid[sl]

    # ------------------------------------------------------------------ photometric
    def _colour_params(self, rng) -> dict:
        return {
            "brightness": rng.uniform(1 - self.brightness, 1 + self.brightness),
            "contrast": rng.uniform(1 - self.contrast, 1 + self.contrast),
            "saturation": rng.uniform(1 - self.saturation, 1 + self.saturation),
            "hue": rng.uniform(-self.hue, self.hue),
            "gamma": self._log_uniform(rng, *self.gamma),
            "order": rng.permutation(4),
        }

    @staticmethod
    def _apply_colour(img: np.ndarray, p: dict) -> np.ndarray:
        for op in p["order"]:
            if op == 0:
                img = img * p["brightness"]
            elif op == 1:
                mean = float(_rgb_to_gray(img).mean())
                img = (img - mean) * p["contrast"] + mean
            elif op == 2:
                gray = _rgb_to_gray(img)
                img = (img - gray) * p["saturation"] + gray
            elif op == 3 and p["hue"] != 0:
                hsv = cv2.cvtColor(np.clip(img, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
                hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * p["hue"], 360.0)
                img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
            img = np.clip(img, 0, 1)
        return np.clip(img, 0, 1) ** p["gamma"]

    def _degrade(self, img: np.ndarray, rng) -> np.ndarray:
        if rng.uniform() < self.blur_prob:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(*self.blur_sigma))
        std = rng.uniform(*self.noise_std)
        if std > 0:
            img = img + std * rng.standard_normal(img.shape).astype(np.float32)
        if rng.uniform() < self.jpeg_prob:
            quality = int(rng.integers(self.jpeg_quality[0], self.jpeg_quality[1] + 1))
            u8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
            if ok:
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0
        return np.clip(img, 0, 1).astype(np.float32)

    def _erase(self, right: np.ndarray, rng) -> np.ndarray:
        if rng.uniform() >= self.eraser_prob:
            return right
        right = right.copy()
        h, w = right.shape[:2]
        fill = right.reshape(-1, 3).mean(axis=0)
        for _ in range(int(rng.integers(1, 3))):
            eh = int(rng.integers(self.eraser_size[0], self.eraser_size[1] + 1))
            ew = int(rng.integers(self.eraser_size[0], self.eraser_size[1] + 1))
            y0, x0 = int(rng.integers(0, max(1, h - eh))), int(rng.integers(0, max(1, w - ew)))
            right[y0:y0 + eh, x0:x0 + ew] = fill
        return right

    # ------------------------------------------------------------------ call
    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        """Augmented crop of a stereo sample (contract keys: left, right, disparity, valid)."""
        left = sample["left"].permute(1, 2, 0).numpy().astype(np.float32)
        right = sample["right"].permute(1, 2, 0).numpy().astype(np.float32)
        disp = sample["disparity"].numpy().astype(np.float32)
        valid = sample["valid"].numpy().astype(bool)
        left, right, disp, valid = self._spatial(left, right, disp, valid, rng)
        if rng.uniform() < self.asymmetric_prob:
            left = self._apply_colour(left, self._colour_params(rng))
            right = self._apply_colour(right, self._colour_params(rng))
        else:
            params = self._colour_params(rng)
            left, right = self._apply_colour(left, params), self._apply_colour(right, params)
        left, right = self._degrade(left, rng), self._degrade(right, rng)
        right = self._erase(right, rng)
        if rng.uniform() < self.vflip_prob:
            left, right, disp, valid = left[::-1], right[::-1], disp[::-1], valid[::-1]
        valid = valid & np.isfinite(disp) & (disp > 0)
        if self.max_disp is not None:
            valid &= disp < self.max_disp
        disp = np.where(valid, disp, 0).astype(np.float32)
        out = {
            "left": torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1), dtype=np.float32)),
            "right": torch.from_numpy(np.ascontiguousarray(right.transpose(2, 0, 1), dtype=np.float32)),
            "disparity": torch.from_numpy(np.ascontiguousarray(disp)),
            "valid": torch.from_numpy(np.ascontiguousarray(valid)),
        }
        if "name" in sample:
            out["name"] = str(sample["name"])
        return out


class AugmentedCrops(EpochSeeded):
    """Items of ``dataset`` passed through ``augment`` with a generator seeded by (seed, epoch, index).

    Call :meth:`set_epoch` before each epoch (the training loop does). Items keep only the stereo
    contract keys, so datasets with extra entries can be batched together.
    """

    def __init__(self, dataset, augment: StereoAugment, seed: int = 0):
        super().__init__(dataset, seed)
        self.augment = augment

    def __getitem__(self, index):
        return self.augment(self.dataset[int(index)], self.rng(index))
