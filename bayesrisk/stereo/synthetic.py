"""Seeded procedural stereo scenes in the spirit of FlyingThings3D.

A scene is a textured background plane (possibly slanted) plus several textured objects
(random star-shaped polygons or ellipses), each a layer with a constant or slanted disparity
plane ``d(x, y) = a + b (x - cx) + c (y - cy)`` defined in left-image coordinates. Both views
are rendered with a per-pixel z-buffer (larger disparity = nearer), so nearer objects occlude
farther ones consistently in the left and the right view.

* Left view: every layer's texture lives on a canvas in left coordinates (wider than the
  image by ``max_disp`` so the right view can see beyond the left image's right edge); the
  left image and its dense GT disparity are read at integer pixels.
* Right view: for right pixel ``(xr, y)`` and layer ``k`` the matching left coordinate solves
  ``xl - d_k(xl, y) = xr`` (closed form for a plane); texture and mask are sampled there by
  bilinear interpolation (sub-pixel disparities), then z-buffered.
* ``occluded``: left pixels whose match ``x - d`` leaves the right image or lies on another
  layer in the right view (within a pixel, i.e. conservative at occluding edges).
* Photometric differences: independent gain/colour cast, slight Gaussian blur and noise per
  view. Some layers are textureless (flat colour) or carry a horizontally repeated pattern,
  where data uncertainty should rise.

Scene ``i`` is a pure function of ``(seed, i)`` (``numpy.random.default_rng([seed, i])``), so
items are reproducible and DataLoader-worker safe. Natural textures come from scikit-learn's
``load_sample_images`` (``china.jpg``, ``flower.jpg``) and, optionally, user images such as
the bundled Middlebury left images (:func:`bayesrisk.stereo.datasets.bundled_left_images`).
"""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

__all__ = ["SyntheticStereo", "render_scene", "render_street_scene", "sample_textures"]


@functools.lru_cache(maxsize=1)
def sample_textures() -> tuple[np.ndarray, ...]:
    """scikit-learn's sample images (china, flower) as float32 (H, W, 3) in [0, 1] (cached)."""
    from sklearn.datasets import load_sample_images

    return tuple(np.ascontiguousarray(im, dtype=np.float32) / 255.0
                 for im in load_sample_images().images)


def _as_texture(img) -> np.ndarray:
    arr = np.asarray(img)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"texture images must have shape (H, W, 3) or (H, W), got {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    arr = arr.astype(np.float32)
    if arr.min() < 0 or arr.max() > 1:
        raise ValueError("float texture images must have values in [0, 1]")
    return arr


# --------------------------------------------------------------------------- textures
def _noise_texture(rng, h, w) -> np.ndarray:
    """Multi-scale coloured noise (random-dot like at the finest scale)."""
    out = np.zeros((h, w, 3), np.float32)
    amp_total = 0.0
    for scale in (1, 4, 16):
        sh, sw = max(2, h // scale + 2), max(2, w // scale + 2)
        small = rng.random((sh, sw, 3), dtype=np.float32)
        amp = rng.uniform(0.3, 1.0)
        out += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        amp_total += amp
    return np.clip(out / amp_total, 0, 1)


def _natural_texture(rng, sources, h, w) -> np.ndarray:
    """A random rotated/scaled/flipped window of a natural image, with a colour change."""
    src = sources[int(rng.integers(len(sources)))]
    sh, sw = src.shape[:2]
    scale = rng.uniform(0.5, 1.6)
    angle = rng.uniform(-math.pi, math.pi) if rng.random() < 0.5 else rng.uniform(-0.3, 0.3)
    ca, sa = math.cos(angle) / scale, math.sin(angle) / scale
    # Map output pixel (x, y) -> source (u, v) = R (x - w/2, y - h/2) + (u0, v0).
    u0, v0 = rng.uniform(0.25 * sw, 0.75 * sw), rng.uniform(0.25 * sh, 0.75 * sh)
    m = np.array([[ca, -sa, u0 - ca * w / 2 + sa * h / 2],
                  [sa, ca, v0 - sa * w / 2 - ca * h / 2]], np.float32)
    tex = cv2.warpAffine(src, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT)
    if rng.random() < 0.5:
        tex = tex[:, ::-1]
    perm = rng.permutation(3) if rng.random() < 0.3 else np.arange(3)
    tex = tex[:, :, perm] * rng.uniform(0.7, 1.3, size=3).astype(np.float32)
    return np.clip(tex, 0, 1)


def _flat_texture(rng, h, w) -> np.ndarray:
    """Nearly textureless patch: one colour plus faint low-frequency shading."""
    colour = rng.uniform(0.1, 0.9, size=3).astype(np.float32)
    yy = np.linspace(-1, 1, h, dtype=np.float32)[:, None, None]
    xx = np.linspace(-1, 1, w, dtype=np.float32)[None, :, None]
    shade = 1 + 0.03 * (rng.uniform(-1, 1) * xx + rng.uniform(-1, 1) * yy)
    return np.clip(colour * shade, 0, 1).astype(np.float32)


def _repeated_texture(rng, h, w) -> np.ndarray:
    """Horizontally periodic pattern (stripes or tiled patch): ambiguous matches."""
    period = int(rng.integers(4, 17))
    if rng.random() < 0.5:
        c1, c2 = rng.uniform(0, 1, size=(2, 3)).astype(np.float32)
        x = np.arange(w, dtype=np.float32)
        phase = 0.5 + 0.5 * np.sin(2 * np.pi * x / period)[None, :, None]
        return np.broadcast_to(c1 * phase + c2 * (1 - phase), (h, w, 3)).astype(np.float32).copy()
    tile = rng.random((int(rng.integers(4, 17)), period, 3), dtype=np.float32)
    reps = (h // tile.shape[0] + 1, w // period + 1, 1)
    return np.tile(tile, reps)[:h, :w].copy()


# --------------------------------------------------------------------------- shapes
def _shape_mask(rng, h, w, x_range, y_range, size_range) -> np.ndarray:
    """uint8 mask (h, w) of a random star-shaped polygon or ellipse."""
    mask = np.zeros((h, w), np.uint8)
    cx, cy = rng.uniform(*x_range), rng.uniform(*y_range)
    r = rng.uniform(*size_range)
    shift = 4  # sub-pixel vertices for cv2
    if rng.random() < 0.4:
        axes = (int(r * 2**shift), int(r * rng.uniform(0.4, 1.0) * 2**shift))
        cv2.ellipse(mask, (int(cx * 2**shift), int(cy * 2**shift)), axes,
                    rng.uniform(0, 180), 0, 360, 1, -1, cv2.LINE_8, shift)
    else:
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = r * rng.uniform(0.5, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
        cv2.fillPoly(mask, [np.round(pts * 2**shift).astype(np.int32)], 1, cv2.LINE_8, shift)
    return mask


def _thin_mask(rng, h, w) -> np.ndarray:
    """uint8 mask (h, w) of a thin, nearly vertical bar (a pole, a branch, a chair leg)."""
    mask = np.zeros((h, w), np.uint8)
    x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
    length = rng.uniform(0.3, 0.9) * h
    angle = np.pi / 2 + rng.uniform(-0.35, 0.35)
    x1, y1 = x0 + length * np.cos(angle), y0 + length * np.sin(angle)
    thickness = int(rng.integers(2, 7))
    cv2.line(mask, (int(x0), int(y0)), (int(x1), int(y1)), 1, thickness, cv2.LINE_8)
    return mask


# --------------------------------------------------------------------------- rendering
def _compose_views(rng, layers, tex, masks, disp_c, h, w, cx, cy, d_lo, d_hi, photometric) -> dict:
    """Render both views of planar layers by z-buffering (larger disparity = nearer).

    ``layers`` are ``(a, b, c)`` planes ``d = a + b (x - cx) + c (y - cy)``; ``tex`` (n, h, wc, 3),
    ``masks`` (n, h, wc) and ``disp_c`` (n, h, wc) live on the left-coordinate canvas; layer 0 is
    the background and covers everything. Returns the :func:`render_scene` dict.
    """
    n = len(layers)
    ys = np.arange(h, dtype=np.float32)[:, None]
    # Left view: z-buffer at integer pixels.
    zl = np.where(masks[:, :, :w] > 0.5, disp_c[:, :, :w], -np.inf)
    zl[0] = disp_c[0, :, :w]
    layer_l = np.argmax(zl, axis=0)
    disp_l = np.take_along_axis(disp_c[:, :, :w], layer_l[None], 0)[0]
    left = np.take_along_axis(tex[:, :, :w], layer_l[None, :, :, None], 0)[0]

    # Right view: per layer, inverse-warp to left coordinates and z-buffer.
    xr = np.arange(w, dtype=np.float32)[None, :]
    map_y = np.broadcast_to(ys, (h, w)).astype(np.float32)
    zr = np.empty((n, h, w), np.float32)
    col_r = np.empty((n, h, w, 3), np.float32)
    for i, (a, b, c) in enumerate(layers):
        # xl - (a + b (xl - cx) + c (y - cy)) = xr  ->  xl = (xr + a - b cx + c (y - cy)) / (1 - b)
        xl = (xr + a - b * cx + c * (ys - cy)) / (1.0 - b)
        # Where the plane was clipped, fall back to the clipped constant (rare, harmless).
        dl = np.clip(a + b * (xl - cx) + c * (ys - cy), d_lo, d_hi)
        xl = (xr + dl).astype(np.float32)
        map_x = np.ascontiguousarray(xl)
        col_r[i] = cv2.remap(tex[i], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if i == 0:
            zr[i] = dl
        else:
            m = cv2.remap(masks[i], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)
            zr[i] = np.where(m > 0.5, dl, -np.inf)
    layer_r = np.argmax(zr, axis=0)
    right = np.take_along_axis(col_r, layer_r[None, :, :, None], 0)[0]

    # Occlusion: the match x - d leaves the image or falls on another layer (either neighbour).
    xm = np.arange(w, dtype=np.float32)[None, :] - disp_l
    x0 = np.floor(xm).astype(np.int64)
    x1 = x0 + 1
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    inside = x0 >= 0
    x0c, x1c = np.clip(x0, 0, w - 1), np.clip(x1, 0, w - 1)
    same = (layer_r[rows, x0c] == layer_l) & (layer_r[rows, x1c] == layer_l)
    occluded = ~(inside & same)

    if photometric:
        left = _photometric(rng, left)
        right = _photometric(rng, right)
    return {
        "left": np.clip(left, 0, 1).astype(np.float32),
        "right": np.clip(right, 0, 1).astype(np.float32),
        "disparity": disp_l.astype(np.float32),
        "occluded": occluded,
        "layer": layer_l.astype(np.int16),
    }


# One pass over the scene's layers in the order of the random draws: every seeded dataset (tests,
# demo, shipped recipe) depends on that order.
def render_scene(rng: np.random.Generator, height: int = 128, width: int = 160,
                 max_disp: float = 48, textures="natural", texture_images=None,
                 n_objects=(3, 8), textureless_prob=0.15, repeated_prob=0.15,
                 slant_prob=0.5, photometric=True, ground_prob=0.0, thin_prob=0.0,
                 street_prob=0.0) -> dict:
    """Render one random scene.

    Parameters
    ----------
    rng : numpy.random.Generator
    height, width : int
        Image size, px.
    max_disp : float
        Exclusive upper bound of the disparities, px (values lie in [0.5, max_disp - 1]).
    textures : {"natural", "noise"}
        Natural image windows or multi-scale noise.
    texture_images : sequence of ndarray, optional
        Extra natural images (H, W, 3), uint8 or float in [0, 1].
    n_objects : tuple of int
        Inclusive range of the number of foreground objects.
    textureless_prob, repeated_prob : float
        Per-layer probability of a flat or a periodic texture.
    slant_prob : float
        Per-layer probability of a slanted (rather than fronto-parallel) disparity plane.
    photometric : bool
        Apply gain/colour cast, blur and noise independently per view.
    ground_prob : float
        Probability that the background is a ground plane seen in perspective: its disparity
        grows linearly from a horizon row (far) to the bottom of the image (near, up to
        ~``max_disp``), with the region above the horizon at the smallest disparity (sky), as in
        street scenes. 0 (default) keeps the older generator exactly.
    thin_prob : float
        Per-object probability of a thin bar (2-6 px wide) instead of a blob. 0 (default) keeps
        the older generator exactly.
    street_prob : float
        Probability that the scene is a street scene instead (:func:`render_street_scene`).
        0 (default) keeps the older generator exactly.

    Returns
    -------
    dict of ndarray
        ``left``, ``right``: float32 (H, W, 3) in [0, 1]; ``disparity``: float32 (H, W),
        dense left-view GT, px; ``occluded``: bool (H, W); ``layer``: int16 (H, W) left-view
        layer index (0 = background).
    """
    h, w = int(height), int(width)
    if textures not in ("natural", "noise"):
        raise ValueError(f"textures must be 'natural' or 'noise', got {textures!r}")
    if max_disp < 4:
        raise ValueError(f"max_disp must be >= 4, got {max_disp}")
    if street_prob > 0 and rng.random() < street_prob:
        return render_street_scene(rng, h, w, max_disp, texture_images, photometric)
    sources = ()
    if textures == "natural":
        sources = sample_textures() + tuple(_as_texture(t) for t in (texture_images or ()))
    d_lo, d_hi = 0.5, float(max_disp) - 1.0
    margin = int(math.ceil(d_hi)) + 2
    wc = w + margin  # canvas width in left coordinates
    ys = np.arange(h, dtype=np.float32)[:, None]
    xs_c = np.arange(wc, dtype=np.float32)[None, :]
    cx, cy = w / 2.0, h / 2.0

    def texture(hh, ww):
        u = rng.random()
        if u < textureless_prob:
            return _flat_texture(rng, hh, ww)
        if u < textureless_prob + repeated_prob:
            return _repeated_texture(rng, hh, ww)
        if textures == "natural":
            return _natural_texture(rng, sources, hh, ww)
        return _noise_texture(rng, hh, ww)

    def plane(base):
        if rng.random() < slant_prob:
            return base, rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08)
        return base, 0.0, 0.0

    k = int(rng.integers(n_objects[0], n_objects[1] + 1))
    bg_base = rng.uniform(d_lo + 1, d_lo + 0.3 * (d_hi - d_lo))
    if ground_prob > 0 and rng.random() < ground_prob:
        horizon = rng.uniform(0.15, 0.5) * h
        d_bottom = rng.uniform(0.5, 0.97) * d_hi
        slope = (d_bottom - bg_base) / max(h - horizon, 1.0)
        layers = [(bg_base + slope * (cy - horizon), 0.0, slope)]  # d(y) = bg_base at the horizon
    else:
        layers = [plane(bg_base)]
    for _ in range(k):
        layers.append(plane(rng.uniform(bg_base + 1, d_hi)))
    n = len(layers)

    tex = np.empty((n, h, wc, 3), np.float32)
    masks = np.empty((n, h, wc), np.float32)
    disp_c = np.empty((n, h, wc), np.float32)
    for i, (a, b, c) in enumerate(layers):
        # Band-limit every texture (a camera PSF): sub-pixel resampling of per-pixel noise
        # would otherwise make the views disagree beyond what the GT explains.
        tex[i] = cv2.GaussianBlur(texture(h, wc), (0, 0), 0.8)
        if i == 0:
            masks[i] = 1.0
        elif thin_prob > 0 and rng.random() < thin_prob:
            masks[i] = _thin_mask(rng, h, wc)
        else:
            s = min(h, w)
            masks[i] = _shape_mask(rng, h, wc, (0, wc), (0, h), (0.1 * s, 0.45 * s))
        disp_c[i] = np.clip(a + b * (xs_c - cx) + c * (ys - cy), d_lo, d_hi)

    return _compose_views(rng, layers, tex, masks, disp_c, h, w, cx, cy, d_lo, d_hi, photometric)

def _street_ground_texture(rng, sources, h, wc, horizon, x_vp) -> np.ndarray:
    """Road texture seen in perspective, with lane markings, on the left canvas (h, wc, 3).

    A road point at lateral offset X and depth Z (both in camera heights) appears at
    ``y - horizon = f / Z`` and ``x - x_vp = f X / Z``; the texture is sampled at
    ``(X, 1 / (y - horizon))`` = ``(X, Z / f)``, so it is foreshortened towards the horizon as a
    real road.
    """
    ys = np.arange(h, dtype=np.float32)[:, None]
    xs = np.arange(wc, dtype=np.float32)[None, :]
    dy = np.maximum(ys - horizon, 0.5)
    lateral = (xs - x_vp) / dy  # X, camera heights
    depth = 1.0 / dy  # Z up to a constant
    src = (_noise_texture(rng, 256, 256) * rng.uniform(0.2, 0.6) + rng.uniform(0.2, 0.5)
           if rng.random() < 0.5 else _natural_texture(rng, sources, 256, 256))
    # one texture px per image px at the bottom row
    su, sv = (h - horizon) * rng.uniform(0.5, 1.0), (h - horizon) ** 2 * rng.uniform(0.5, 1.0)
    map_x = np.ascontiguousarray(lateral * su + rng.uniform(0, 256), dtype=np.float32)
    map_y = np.ascontiguousarray(np.broadcast_to(depth * sv + rng.uniform(0, 256), (h, wc)), dtype=np.float32)
    tex = cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    for _ in range(int(rng.integers(0, 4))):  # dashed or solid lane lines at a fixed X
        x_line, half_width = rng.uniform(-2.5, 2.5), rng.uniform(0.04, 0.08)
        line = np.abs(lateral - x_line) < half_width
        if rng.random() < 0.6:
            line &= np.mod(depth * (h - horizon) * rng.uniform(0.3, 0.6), 1.0) < 0.5
        tex[line] = rng.uniform(0.75, 0.95)
    return tex


def render_street_scene(rng: np.random.Generator, height: int = 128, width: int = 160,
                        max_disp: float = 48, texture_images=None, photometric=True) -> dict:
    """Render one random street scene: road, sky, house fronts, cars and poles.

    A camera at height 1 above a flat road: the road's disparity grows linearly from 0 at the
    horizon row to up to ``max_disp`` at the bottom (``d = k (y - horizon)``) and its texture is
    foreshortened accordingly (lane markings included); above the horizon a nearly flat sky at
    the smallest disparity. House fronts run along the road on either side (vertical planes
    whose disparity grows linearly away from the vanishing point, ``d = s |x - x_vp|``), cars
    are fronto-parallel boxes standing on the road (a body and a cabin, dark windows) and poles
    thin vertical bars, each as tall and wide as its distance makes it. Occlusions between all
    of them come from the same z-buffer as :func:`render_scene`, whose dict this returns.
    """
    h, w = int(height), int(width)
    sources = sample_textures() + tuple(_as_texture(t) for t in (texture_images or ()))
    d_lo, d_hi = 0.5, float(max_disp) - 1.0
    margin = int(math.ceil(d_hi)) + 2
    wc = w + margin
    ys = np.arange(h, dtype=np.float32)[:, None]
    xs_c = np.arange(wc, dtype=np.float32)[None, :]
    cx, cy = w / 2.0, h / 2.0
    horizon = rng.uniform(0.25, 0.5) * h
    x_vp = cx + rng.uniform(-0.15, 0.15) * w
    d_bottom = rng.uniform(0.4, 0.97) * d_hi
    k = d_bottom / (h - 1 - horizon)  # road disparity per row below the horizon

    def ground_row(d):  # the row where the road has disparity d
        return horizon + d / k

    layers, tex, masks = [], [], []

    def add(plane, texture, mask):
        layers.append(plane)
        tex.append(cv2.GaussianBlur(texture.astype(np.float32), (0, 0), 0.8))
        masks.append(mask.astype(np.float32))

    sky = _flat_texture(rng, h, wc) * 0.4 + rng.uniform(0.5, 0.9)
    add((d_lo, 0.0, 0.0), np.clip(sky, 0, 1), np.ones((h, wc)))
    add((k * (cy - horizon), 0.0, k),
        _street_ground_texture(rng, sources, h, wc, horizon, x_vp),
        np.broadcast_to(ys > horizon, (h, wc)))
    for side in (-1.0, 1.0):  # house fronts at lateral distance 2-8 camera heights
        if rng.random() < 0.7:
            s = k / rng.uniform(2.0, 8.0)
            d = np.clip(side * s * (xs_c - x_vp), 0, None)
            top = horizon - rng.uniform(1.0, 8.0) * d / k  # 2-9 camera heights tall
            x0, x1 = sorted(x_vp + side * rng.uniform(0.02, 1.2, size=2) * w)
            mask = (ys >= top) & (xs_c >= x0) & (xs_c <= x1) & (d > d_lo)
            add((side * s * (cx - x_vp), side * s, 0.0), _natural_texture(rng, sources, h, wc), mask)
    for _ in range(int(rng.integers(0, 5))):  # cars: 1.5 x (1.6-4.5) camera-height boxes
        d = rng.uniform(0.1, 0.9) * d_bottom
        row, scale = ground_row(d), d / k
        if row >= h + 0.3 * scale:
            continue
        xc = x_vp + rng.uniform(-4.0, 4.0) * scale
        half, body = rng.uniform(0.8, 2.2) * scale / 2, rng.uniform(0.45, 0.6) * scale
        mask = np.zeros((h, wc), np.uint8)
        cv2.rectangle(mask, (int(xc - half), int(row - body)), (int(xc + half), int(row)), 1, -1)
        cabin = (int(xc - half * 0.7), int(row - body - 0.4 * scale), int(xc + half * 0.7), int(row - body))
        cv2.rectangle(mask, cabin[:2], cabin[2:], 1, -1)
        paint = _flat_texture(rng, h, wc) if rng.random() < 0.6 else _natural_texture(rng, sources, h, wc)
        paint[cabin[1]:cabin[3], max(cabin[0], 0):max(cabin[2], 0)] *= rng.uniform(0.2, 0.5)
        add((d, 0.0, 0.0), paint, mask)
    for _ in range(int(rng.integers(0, 4))):  # poles: 0.1 wide, 3-6 camera heights tall
        d = rng.uniform(0.1, 0.9) * d_bottom
        row, scale = ground_row(d), d / k
        xc = x_vp + rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 5.0) * scale
        mask = np.zeros((h, wc), np.uint8)
        thickness = max(2, int(round(0.1 * scale)))
        cv2.line(mask, (int(xc), int(row)), (int(xc), int(row - rng.uniform(3.0, 6.0) * scale)), 1, thickness)
        texture = _flat_texture(rng, h, wc) if rng.random() < 0.5 else _natural_texture(rng, sources, h, wc)
        add((d, 0.0, 0.0), texture, mask)

    n = len(layers)
    disp_c = np.empty((n, h, wc), np.float32)
    for i, (a, b, c) in enumerate(layers):
        disp_c[i] = np.clip(a + b * (xs_c - cx) + c * (ys - cy), d_lo, d_hi)
    return _compose_views(rng, layers, np.stack(tex), np.stack(masks), disp_c, h, w, cx, cy, d_lo, d_hi,
                          photometric)


def _photometric(rng, img: np.ndarray) -> np.ndarray:
    img = img * (rng.uniform(0.9, 1.1) * rng.uniform(0.97, 1.03, size=3)).astype(np.float32)
    img = img + np.float32(rng.uniform(-0.02, 0.02))
    sigma = rng.uniform(0.0, 0.8)
    if sigma > 0.2:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    std = rng.uniform(0.0, 0.02)
    return img + std * rng.standard_normal(img.shape, dtype=np.float32)


class SyntheticStereo(Dataset):
    """Procedural FlyingThings-style stereo scenes with occlusions and dense GT.

    Parameters
    ----------
    n_scenes : int
        Number of items.
    height, width : int, default 128, 160
        Image size, px.
    max_disp : float, default 48
        Disparity range of the model, px; GT lies in [0.5, max_disp - 1], so ``valid`` is
        True everywhere.
    seed : int, default 0
        Scene ``i`` is a pure function of ``(seed, i)``.
    textures : {"natural", "noise"}, default "natural"
    texture_images : sequence of ndarray, optional
        Extra natural textures (H, W, 3), uint8 or float in [0, 1], e.g.
        ``bundled_left_images([...])`` of scenes not used for evaluation.
    n_objects : tuple of int, default (3, 8)
    textureless_prob, repeated_prob : float, default 0.15
    slant_prob : float, default 0.5
    photometric : bool, default True
    ground_prob, thin_prob : float, default 0
        Street-like ground plane backgrounds and thin bars (see :func:`render_scene`).
    street_prob : float, default 0
        Fraction of street scenes (road, sky, house fronts, cars, poles;
        :func:`render_street_scene`).
    with_occluded : bool, default True
        Add the ``occluded`` mask to each item (set False to yield only the contract's keys,
        e.g. to batch synthetic and real samples together with the default collate).
    transform : callable, optional
        ``transform(sample) -> sample`` applied last.

    Notes
    -----
    Items follow the stereo sample contract plus ``occluded`` (bool (H, W): left pixels not
    visible in the right view, conservative at edges). Valid pixels include occluded ones, as
    in FlyingThings3D.

    Examples
    --------
    >>> ds = SyntheticStereo(4, seed=1)
    >>> s = ds[0]
    >>> s["left"].shape, s["disparity"].shape
    (torch.Size([3, 128, 160]), torch.Size([128, 160]))
    """

    def __init__(self, n_scenes, height=128, width=160, max_disp=48, seed=0,
                 textures="natural", texture_images=None, n_objects=(3, 8),
                 textureless_prob=0.15, repeated_prob=0.15, slant_prob=0.5,
                 photometric=True, with_occluded=True, transform=None, ground_prob=0.0, thin_prob=0.0,
                 street_prob=0.0):
        if int(n_scenes) < 1:
            raise ValueError(f"n_scenes must be >= 1, got {n_scenes}")
        if textures not in ("natural", "noise"):
            raise ValueError(f"textures must be 'natural' or 'noise', got {textures!r}")
        if int(height) < 8 or int(width) < 8:
            raise ValueError(f"height and width must be >= 8, got {height}x{width}")
        if not max_disp >= 4:
            raise ValueError(f"max_disp must be >= 4, got {max_disp}")
        if not 0 <= n_objects[0] <= n_objects[1]:
            raise ValueError(f"n_objects must be (low, high) with 0 <= low <= high, got {n_objects}")
        self.n_scenes = int(n_scenes)
        self.height, self.width = int(height), int(width)
        self.max_disp = float(max_disp)
        self.seed = int(seed)
        self.textures = textures
        self.texture_images = (None if texture_images is None
                               else [_as_texture(t) for t in texture_images])
        self.n_objects = tuple(int(v) for v in n_objects)
        self.textureless_prob = float(textureless_prob)
        self.repeated_prob = float(repeated_prob)
        self.slant_prob = float(slant_prob)
        self.photometric = bool(photometric)
        self.ground_prob = float(ground_prob)
        self.thin_prob = float(thin_prob)
        self.street_prob = float(street_prob)
        self.with_occluded = bool(with_occluded)
        self.transform = transform

    def __len__(self) -> int:
        return self.n_scenes

    @property
    def names(self) -> list[str]:
        """Names of the items, in order (as the datasets of :mod:`bayesrisk.stereo.datasets`)."""
        return [self._name(i) for i in range(self.n_scenes)]

    def _name(self, index: int) -> str:
        return f"synthetic/{self.seed}/{index:06d}"

    def render(self, index: int) -> dict:
        """Scene ``index`` as numpy arrays (see :func:`render_scene`)."""
        if not 0 <= index < self.n_scenes:
            raise IndexError(f"index {index} out of range for {self.n_scenes} scenes")
        rng = np.random.default_rng([self.seed, int(index)])
        return render_scene(rng, self.height, self.width, self.max_disp, self.textures,
                            self.texture_images, self.n_objects, self.textureless_prob,
                            self.repeated_prob, self.slant_prob, self.photometric,
                            self.ground_prob, self.thin_prob, self.street_prob)

    def __getitem__(self, index: int) -> dict:
        if -self.n_scenes <= index < 0:
            index += self.n_scenes
        s = self.render(index)
        d = torch.from_numpy(s["disparity"])
        sample = {
            "left": torch.from_numpy(s["left"]).permute(2, 0, 1).contiguous(),
            "right": torch.from_numpy(s["right"]).permute(2, 0, 1).contiguous(),
            "disparity": d,
            "valid": torch.isfinite(d) & (d > 0) & (d < self.max_disp),
            "occluded": torch.from_numpy(s["occluded"]),
            "name": self._name(index),
        }
        if not self.with_occluded:
            del sample["occluded"]
        if self.transform is not None:
            sample = self.transform(sample)
        return sample
