"""Colour maps and figures: the paper's Figure-1 panel and sparsification curves.

Uses matplotlib's non-interactive Agg backend; nothing here opens a window.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["colorize", "color_range", "add_colorbar", "save_colorized", "uncertainty_figure", "sparsification_figure"]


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
    if not ok.any():
        return np.zeros(values.shape + (3,), np.uint8)
    lo, hi = color_range(values, vmin=vmin, vmax=vmax, mask=ok, robust=robust)
    span = max(hi - lo, 1e-12 * max(abs(hi), abs(lo)), np.finfo(np.float64).tiny)
    scaled = np.clip((values - lo) / span, 0, 1)
    rgb = (matplotlib.colormaps[cmap](scaled)[..., :3] * 255).astype(np.uint8)
    rgb[~ok] = 0
    return rgb


def color_range(values, *, vmin=None, vmax=None, mask=None, robust=True) -> tuple[float, float]:
    """The (low, high) of the colour scale :func:`colorize` uses (see there); (0, 1) when no
    finite value is masked in."""
    values = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(values) if mask is None else (np.asarray(mask, bool) & np.isfinite(values))
    finite = values[ok]
    if finite.size == 0:
        return (0.0 if vmin is None else float(vmin), 1.0 if vmax is None else float(vmax))
    lo = vmin if vmin is not None else (np.percentile(finite, 1) if robust else finite.min())
    hi = vmax if vmax is not None else (np.percentile(finite, 99) if robust else finite.max())
    return float(lo), float(hi)


def add_colorbar(rgb, lo, hi, *, cmap="magma", unit="", label=None) -> np.ndarray:
    """Append a colour bar under an (H, W, 3) map: a gradient from ``lo`` to ``hi`` and a text row
    with the values at its ends and middle. ``label(v)`` turns a colour-scale value into the
    number printed (e.g. ``np.expm1`` for a map coloured by ``log1p``); ``unit`` follows it."""
    import cv2
    import matplotlib

    rgb = np.asarray(rgb, np.uint8)
    h, w = rgb.shape[:2]
    scale = max(0.3, min(1.0, w / 640))
    text_h = int(round(22 * scale)) + 4
    bar = (matplotlib.colormaps[cmap](np.linspace(0, 1, w))[:, :3] * 255).astype(np.uint8)
    bar = np.repeat(bar[None], max(6, h // 30), axis=0)
    text = np.zeros((text_h, w, 3), np.uint8)
    label = label or (lambda v: v)
    for frac, align in ((0.0, "left"), (0.5, "center"), (1.0, "right")):
        s = f"{float(label(lo + frac * (hi - lo))):.3g}" + (f" {unit}" if unit and frac == 1.0 else "")
        (tw, th), _ = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, 1)
        x = {"left": 2, "center": (w - tw) // 2, "right": w - tw - 2}[align]
        cv2.putText(text, s, (max(0, x), text_h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return np.concatenate([rgb, bar, text], axis=0)


def save_colorized(values, path, *, overwrite=False, colorbar=False, unit="", label=None, **kwargs) -> Path:
    """Write :func:`colorize` of ``values`` as a PNG (atomic; no silent overwrite).

    ``colorbar`` appends :func:`add_colorbar` (the scale in use; ``unit`` and ``label`` as
    there), so the PNG is taller than the map by the bar.
    """
    import cv2

    from ..persistence import atomic_write_bytes

    rgb = colorize(values, **kwargs)
    if colorbar:
        lo, hi = color_range(values, vmin=kwargs.get("vmin"), vmax=kwargs.get("vmax"), mask=kwargs.get("mask"),
                             robust=kwargs.get("robust", True))
        rgb = add_colorbar(rgb, lo, hi, cmap=kwargs.get("cmap", "magma"), unit=unit, label=label)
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
