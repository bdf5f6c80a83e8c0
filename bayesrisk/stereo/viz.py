"""Colour maps and figures: the paper's Figure-1 panel and sparsification curves.

Uses matplotlib's non-interactive Agg backend; nothing here opens a window.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["colorize", "save_colorized", "uncertainty_figure", "sparsification_figure"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def colorize(values, *, cmap="magma", vmin=None, vmax=None, mask=None, robust=True) -> np.ndarray:
    """Map a 2-D array to an (H, W, 3) uint8 RGB image.

    ``vmin``/``vmax`` default to the 1st/99th percentile of the finite (masked-in) values when
    ``robust``, else their min/max. Pixels outside ``mask`` or non-finite are drawn black.
    """
    import matplotlib

    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"colorize expects a 2-D map, got shape {values.shape}")
    ok = np.isfinite(values) if mask is None else (np.asarray(mask, bool) & np.isfinite(values))
    finite = values[ok]
    if finite.size == 0:
        return np.zeros(values.shape + (3,), np.uint8)
    lo = vmin if vmin is not None else (np.percentile(finite, 1) if robust else finite.min())
    hi = vmax if vmax is not None else (np.percentile(finite, 99) if robust else finite.max())
    span = max(hi - lo, 1e-12 * max(abs(hi), abs(lo)), np.finfo(np.float64).tiny)
    scaled = np.clip((values - lo) / span, 0, 1)
    rgb = (matplotlib.colormaps[cmap](scaled)[..., :3] * 255).astype(np.uint8)
    rgb[~ok] = 0
    return rgb


def save_colorized(values, path, *, overwrite=False, **kwargs) -> Path:
    """Write :func:`colorize` of ``values`` as a PNG (atomic; no silent overwrite)."""
    import cv2

    from ..persistence import atomic_write_bytes

    rgb = colorize(values, **kwargs)
    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise RuntimeError(f"could not encode {path} as PNG")
    return atomic_write_bytes(buf.tobytes(), path, overwrite=overwrite)


def uncertainty_figure(left, gt, valid, prediction, path=None, *, title=None):
    """Figure-1-style panel: left image, GT, prediction, |error|, data, model, total uncertainty.

    ``left`` is (H, W, 3) uint8 or (3, H, W) float in [0, 1]; ``prediction`` a
    :class:`~bayesrisk.stereo.pipeline.StereoPrediction` for one pair. Returns the figure, and
    saves it to ``path`` (PNG) when given.
    """
    plt = _pyplot()
    img = np.asarray(left)
    if img.ndim == 3 and img.shape[0] == 3:
        img = np.moveaxis(img, 0, -1)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    gt = np.asarray(gt, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    dmax = float(np.percentile(gt[valid], 99)) if valid.any() else float(np.nanmax(prediction.disparity))
    err = np.abs(prediction.disparity - gt)
    panels = [
        ("left image", img, None),
        ("ground truth (px)", colorize(gt, cmap="turbo", vmin=0, vmax=dmax, mask=valid), None),
        ("prediction (px)", colorize(prediction.disparity, cmap="turbo", vmin=0, vmax=dmax), None),
        ("|error| (px)", colorize(err, cmap="inferno", mask=valid, vmin=0, vmax=max(3.0, float(np.percentile(err[valid], 99)) if valid.any() else 3.0)), None),
        ("data uncertainty U_d (px²)", colorize(np.log1p(prediction.data_uncertainty), cmap="magma"), None),
        # tau**2 can be ~1e-35 px**2 for high-dimensional embeddings: show its log (same ranking)
        ("model uncertainty log₁₀ τ² (px²)",
         colorize(np.log10(np.maximum(prediction.model_uncertainty, 1e-300)), cmap="magma")
         if prediction.model_uncertainty is not None else np.zeros(gt.shape + (3,), np.uint8), None),
        ("total U_d + τ² (px²)", colorize(np.log1p(prediction.total_uncertainty), cmap="magma"), None),
    ]
    h, w = gt.shape
    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels) * w / max(h, 1) * 0.75, 2.8))
    for ax, (label, image, _) in zip(axes, panels):
        ax.imshow(image)
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def sparsification_figure(curves: dict, path=None, *, title=None):
    """Plot sparsification curves: ``curves[label] = {"fractions", "curve", "oracle"}``.

    One line per label, the oracle of the first label dashed. Saves to ``path`` when given.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    oracle_drawn = False
    for label, c in curves.items():
        ax.plot(c["fractions"], c["curve"], label=label)
        if not oracle_drawn:
            ax.plot(c["fractions"], c["oracle"], "k--", label="oracle (sorted by true error)")
            oracle_drawn = True
    ax.set_xlabel("fraction of pixels removed (highest uncertainty first)")
    ax.set_ylabel("EPE of the rest / EPE")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig
