"""The per-pixel result of a stereo prediction, and the conversion of user images to tensors."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

from ..decomposition import HALF_GAUSSIAN_FACTOR, UncertaintyDecomposition

__all__ = ["StereoPrediction", "to_image_tensor", "is_grayscale", "image_pair"]


@dataclass
class StereoPrediction:
    """Per-pixel prediction of :class:`StereoUncertaintyPipeline`.

    All maps have shape (H, W) for one pair or (B, H, W) for a batch; float32 except the
    model-uncertainty maps (and the total), which are float64.

    Attributes
    ----------
    disparity : the PMF's point estimate (the pipeline's ``point_estimate``; the mean by default), px.
    data_uncertainty : the PMF's expected squared error of ``disparity`` (its variance for the mean),
        px**2; calibrated: ``a U_d``.
    model_uncertainty : the model part U_m, px**2 (float64: it can be tiny, see the user guide):
        NUQ's model variance tau**2 (``nuq_target="disparity"``) or the network's estimated squared
        local bias (residual ``nuq_target`` values, docs/algorithms.md §3); calibrated: ``b U_m``.
    raw_model_uncertainty : U_m before calibration, px**2 float64, when ``model_uncertainty`` is
        calibrated (None otherwise); :attr:`tau2` reads whichever is raw.
    model_uncertainty_bound : the paper's U_m = 2 sqrt(2/pi) tau, px (of ``model_uncertainty``).
    total_uncertainty : data + model variance, px**2 (squared-loss Bayes risk).
    lower, upper : the interval at ``confidence_level``, px: the PMF's central interval (bin
        edges), or calibrated the conformal ``disparity -/+ q sqrt(total)``.
    pmf : (K, H, W) or (B, K, H, W) probabilities, only when asked for.
    inference_scale : the resize factor the network ran at (1 = input size); every map is
        nevertheless in px (px**2) of the input images.
    tau2_cells : NUQ's raw tau**2 on its query cells (every ``nuq_query_stride``-th cell of the
        network's 1/4 grid, row-major) before upsampling, float64 (n_cells,) or (B, n_cells), in
        px**2 of the *network's* input (not rescaled by ``inference_scale``): the per-cell values
        that :func:`bayesrisk.stereo.tools.shift_values` gives for ``quantity="tau2"``, so a shift
        score needs no second pass. None without NUQ.
    model_parts : the raw estimates of U_m that ``model_uncertainty`` combines, px**2 float64, when
        there are several (``left_right=True``: NUQ's map, then the left-right disagreement; raw,
        ``model_uncertainty`` is their mean, calibrated their scaled sum); None otherwise.
    """

    disparity: np.ndarray
    data_uncertainty: np.ndarray
    model_uncertainty: np.ndarray | None
    lower: np.ndarray
    upper: np.ndarray
    confidence_level: float
    pmf: np.ndarray | None = None
    inference_scale: float = 1.0
    raw_model_uncertainty: np.ndarray | None = None
    tau2_cells: np.ndarray | None = None
    model_parts: tuple | None = None

    @property
    def tau2(self) -> np.ndarray | None:
        """The model part before any calibration, px**2 (None without one): NUQ's tau**2 for
        disparity targets, the squared local bias for residual ``nuq_target`` values (the name is
        the older one); what the acquisition tools read, since a calibrated ``b U_m`` is 0 when b = 0."""
        return self.model_uncertainty if self.raw_model_uncertainty is None else self.raw_model_uncertainty

    @property
    def model_uncertainty_bound(self) -> np.ndarray | None:
        if self.model_uncertainty is None:
            return None
        return HALF_GAUSSIAN_FACTOR * np.sqrt(self.model_uncertainty)

    @property
    def total_uncertainty(self) -> np.ndarray:
        if self.model_uncertainty is None:
            return self.data_uncertainty
        return self.data_uncertainty + self.model_uncertainty

    @property
    def decomposition(self) -> UncertaintyDecomposition:
        return UncertaintyDecomposition(mean=self.disparity, data=self.data_uncertainty, model=self.model_uncertainty)

    @classmethod
    def from_tensors(cls, mean, data, model, lower, upper, *, confidence_level, pmf=None, inference_scale=1.0,
                     single=False, raw_model=None, tau2_cells=None, model_parts=None) -> "StereoPrediction":
        """From (B, H, W) tensors (``pmf`` (B, K, H, W)): float32 maps, float64 model maps
        (``raw_model``: tau**2 before calibration; ``model_parts``: a tuple of raw model maps;
        ``tau2_cells``: (B, n_cells) ndarray); ``single`` drops the batch axis of B = 1."""
        def out(t, dtype=np.float32):
            if t is None:
                return None
            a = t.numpy().astype(dtype, copy=False)
            return a[0] if single else a

        return cls(disparity=out(mean), data_uncertainty=out(data), model_uncertainty=out(model, np.float64),
                   lower=out(lower), upper=out(upper), confidence_level=float(confidence_level), pmf=out(pmf),
                   inference_scale=inference_scale, raw_model_uncertainty=out(raw_model, np.float64),
                   tau2_cells=None if tau2_cells is None else (tau2_cells[0] if single else tau2_cells),
                   model_parts=None if model_parts is None else tuple(out(t, np.float64) for t in model_parts))

    def maps(self) -> dict:
        """The named maps (those that exist), for writing to disk."""
        maps = {
            "disparity": self.disparity,
            "data_uncertainty": self.data_uncertainty,
            "model_uncertainty": self.model_uncertainty,
            "model_uncertainty_bound": self.model_uncertainty_bound,
            "total_uncertainty": self.total_uncertainty,
            "lower": self.lower,
            "upper": self.upper,
        }
        return {k: v for k, v in maps.items() if v is not None}


def is_grayscale(image) -> bool:
    if torch.is_tensor(image):
        return image.ndim >= 3 and image.shape[-3] == 1
    return np.ndim(image) == 2


def image_pair(left, right):
    """A rectified pair (see :func:`to_image_tensor`) as two (B, 3, H, W) tensors of one shape,
    at least 16x16; a grayscale view beside a colour one is expanded, with a warning."""
    if is_grayscale(left) != is_grayscale(right):
        warnings.warn(f"{'left' if is_grayscale(left) else 'right'} image is grayscale and the other is colour; "
                      "the grayscale one is expanded to three channels", UserWarning, stacklevel=3)
    lt, rt = to_image_tensor(left, "left"), to_image_tensor(right, "right")
    if lt.shape != rt.shape:
        raise ValueError(f"left and right images differ in shape: {tuple(lt.shape)} vs {tuple(rt.shape)}")
    h, w = lt.shape[-2:]
    if min(h, w) < 16:
        raise ValueError(f"images must be at least 16x16 px, got {h}x{w}")
    return lt, rt


def to_image_tensor(image, name: str) -> torch.Tensor:
    """(H, W), (H, W, 3) uint8/uint16/float array or (3, H, W)/(B, 3, H, W) uint8/float tensor ->
    (B, 3, H, W) in [0, 1] (uint8 divided by 255, uint16 by 65535, floats as they are)."""
    if torch.is_tensor(image):
        dtype, integer = image.dtype, not (image.dtype.is_floating_point or image.dtype == torch.bool)
    else:
        dtype = np.asarray(image).dtype
        integer = dtype.kind in "iu"
    if torch.is_tensor(image):
        t = image.detach().to("cpu")
        if t.ndim == 3:
            t = t.unsqueeze(0)
        if t.ndim != 4 or t.shape[1] not in (1, 3):
            raise ValueError(f"{name} tensor must be (3, H, W) or (B, 3, H, W), got shape {tuple(image.shape)}")
        t = t.float() / 255.0 if t.dtype == torch.uint8 else t.float()  # as a uint8 array, and torchvision's ToDtype(scale=True)
        if t.shape[1] == 1:
            t = t.expand(-1, 3, -1, -1)
    else:
        arr = np.asarray(image)
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise TypeError(f"{name} must be a numeric image array, got dtype {arr.dtype}")
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=2)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise ValueError(f"{name} must be an (H, W) or (H, W, 3) image array, got shape {arr.shape}")
        arr = arr[..., :3]
        if arr.dtype == np.uint16 and arr.size and arr.max() <= 255:
            warnings.warn(f"{name} is a uint16 image whose values are all <= 255: it is read as 16-bit "
                          "(divided by 65535, nearly black); if it holds 8-bit values pass "
                          "image.astype(np.uint8)", UserWarning, stacklevel=4)
        scale = 255.0 if arr.dtype == np.uint8 else (65535.0 if arr.dtype == np.uint16 else 1.0)
        t = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32) / scale).permute(2, 0, 1).unsqueeze(0)
    if t.shape[0] == 0:
        raise ValueError(f"{name} holds no images (a batch of 0, shape {tuple(image.shape)}); pass at least one pair")
    if t.shape[-2] == 0 or t.shape[-1] == 0:
        raise ValueError(f"{name} is empty (shape {tuple(t.shape)})")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf values")
    if t.min() < 0 or t.max() > 1:
        hint = (f"an integer {dtype} image is read as is: if it holds 0..255 values pass it as uint8 "
                "(.astype(np.uint8) / .to(torch.uint8))" if integer else "divide by 255 (or pass a uint8 image)")
        raise ValueError(
            f"{name} {'float ' if not integer else ''}values of dtype {dtype} must lie in [0, 1] "
            f"(got {float(t.min()):.3g}..{float(t.max()):.3g}); {hint}"
        )
    return t
