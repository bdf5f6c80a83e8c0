"""OpenCV StereoSGBM, the classical reference row of the tables.

OpenCV returns 16x fixed-point disparities; invalid pixels are ``(minDisparity - 1) * 16``
(docs/algorithms.md section 5). They are returned here as NaN-free float32 px with a validity mask;
pixels without a match are filled by :func:`fill_disparity_holes`, by default as the KITTI stereo
devkit fills a method's holes before scoring it (background interpolation), so that EPE is
defined everywhere and SGBM is scored the way its community scores it.
:func:`sgbm_left_right` adds a left-right consistency map ``|d_L(x) - d_R(x - d_L(x))|`` from a
second SGBM run on the mirrored, swapped pair.

OpenCV does not expose SGBM's cost volume, so :func:`sgbm_cost_uncertainty` recomputes a
simple windowed matching cost (census or ZNCC, :func:`matching_cost_volume`) and scores a
disparity map by its cost or peak ratio there: a heuristic ranking score, not a variance.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["FILLS", "SGBMPrediction", "fill_disparity_holes", "matching_cost_volume", "sgbm_cost_uncertainty",
           "sgbm_disparity", "sgbm_left_right", "sgbm_predictor"]

#: hole-filling rules of :func:`fill_disparity_holes`
FILLS = ("devkit", "left", "zero")


def _to_gray_uint8(image, name):
    import cv2

    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = np.moveaxis(arr, 0, -1)
    if arr.dtype != np.uint8:
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} contains NaN or inf values")
        arr = (np.clip(arr, 0, 1) * 255).round().astype(np.uint8)
    if arr.ndim == 3:
        arr = cv2.cvtColor(np.ascontiguousarray(arr[..., :3]), cv2.COLOR_RGB2GRAY)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) or (H, W, 3) image, got shape {np.asarray(image).shape}")
    return np.ascontiguousarray(arr)


def _neighbour_index(valid, axis):
    """Index along ``axis`` of the nearest valid entry before (``prev``, -1 if none) and after
    (``next``, ``n`` if none) each entry of a 2-D boolean array, entries themselves included."""
    n = valid.shape[axis]
    shape = [1, 1]
    shape[axis] = n
    pos = np.arange(n).reshape(shape)
    prev = np.maximum.accumulate(np.where(valid, pos, -1), axis=axis)
    nxt = np.flip(np.minimum.accumulate(np.flip(np.where(valid, pos, n), axis=axis), axis=axis), axis=axis)
    return prev, nxt


def _background(values_prev, values_next, has_prev, has_next):
    """The devkit's rule for one hole: the smaller neighbour, or the one neighbour there is."""
    both = np.minimum(values_prev, values_next)
    return np.where(has_prev & has_next, both, np.where(has_prev, values_prev, values_next))


def fill_disparity_holes(disparity, valid, method="devkit"):
    """Fill the invalid pixels of a disparity map so that every pixel can be scored.

    Parameters
    ----------
    disparity : (H, W) float, px
        Values at invalid pixels are ignored.
    valid : (H, W) bool
        True where ``disparity`` holds a match.
    method : {"devkit", "left", "zero"}
        "devkit" (default): the KITTI stereo devkit's background interpolation. Along each row,
        a run of invalid pixels between two valid ones takes the *smaller* of their two
        disparities (the background side of an occlusion); a run touching the left or right
        border takes the one valid neighbour it has. Rows without any valid pixel: above the
        first or below the last such row they copy the nearest filled row (the devkit's
        column extrapolation); between two filled rows they take, per column, the smaller of
        the two (the devkit leaves these invalid and scores them as -1; here the same
        background rule is applied vertically). A map without a valid pixel becomes zeros.
        "left": the nearest valid disparity to the left on the row, 0 where there is none
        (the whole left border of ``max_disp`` columns).
        "zero": 0 at every invalid pixel.

    Returns
    -------
    (H, W) float64, px: ``disparity`` at the valid pixels, filled elsewhere; finite.
    """
    if method not in FILLS:
        raise ValueError(f"method must be one of {FILLS}, got {method!r}")
    d = np.asarray(disparity, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if d.ndim != 2:
        raise ValueError(f"disparity must be an (H, W) map, got shape {d.shape}")
    if valid.shape != d.shape:
        raise ValueError(f"valid must have the shape of disparity {d.shape}, got {valid.shape}")
    valid = valid & np.isfinite(d)
    d = np.where(valid, d, 0.0)
    h, w = d.shape
    rows = np.arange(h)[:, None]
    prev, nxt = _neighbour_index(valid, axis=1)
    left = d[rows, np.clip(prev, 0, w - 1)]
    if method == "zero":
        return d
    if method == "left":
        return np.where(prev >= 0, left, 0.0)
    right = d[rows, np.clip(nxt, 0, w - 1)]
    out = np.where(valid, d, _background(left, right, prev >= 0, nxt < w))
    row_ok = valid.any(axis=1)
    if row_ok.all() or not row_ok.any():
        return out
    above, below = _neighbour_index(row_ok[:, None], axis=0)
    above, below = above[:, 0], below[:, 0]
    filled = _background(out[np.clip(above, 0, h - 1)], out[np.clip(below, 0, h - 1)],
                         (above >= 0)[:, None], (below < h)[:, None])
    return np.where(row_ok[:, None], out, filled)


def sgbm_disparity(left, right, max_disp=64, *, block_size=5, fill="devkit"):
    """Semi-global block matching disparity of a rectified pair.

    Parameters
    ----------
    left, right : (H, W[, 3]) uint8, (H, W, 3) or (3, H, W) float in [0, 1]
    max_disp : int
        Disparity search range in px (rounded up to a multiple of 16 as OpenCV requires).
    block_size : int
        Odd matching block size.
    fill : {"devkit", "left", "zero"}
        How pixels without a match are filled (:func:`fill_disparity_holes`): "devkit" (default)
        as the KITTI devkit does before scoring, "left" from the left neighbour (0 at the left
        border), "zero" with 0.

    Returns
    -------
    disparity : (H, W) float32, px
    matched : (H, W) bool, False where SGBM found no match
    """
    import cv2

    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    gl, gr = _to_gray_uint8(left, "left"), _to_gray_uint8(right, "right")
    if gl.shape != gr.shape:
        raise ValueError(f"left and right differ in shape: {gl.shape} vs {gr.shape}")
    if isinstance(max_disp, bool) or not np.isfinite(max_disp) or max_disp < 1:
        raise ValueError(f"max_disp must be a positive number of px, got {max_disp!r}")
    num = int(np.ceil(max_disp / 16.0)) * 16
    channels = 1
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num, blockSize=block_size,
        P1=8 * channels * block_size**2, P2=32 * channels * block_size**2,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = matcher.compute(gl, gr)
    matched = raw > -16  # invalid = (minDisparity - 1) * 16 = -16
    disp = fill_disparity_holes(raw.astype(np.float32) / 16.0, matched, method=fill)
    return disp.astype(np.float32), matched


def sgbm_left_right(left, right, max_disp=64, **kwargs):
    """StereoSGBM disparity with a left-right consistency uncertainty.

    The right view's disparity comes from SGBM on the horizontally mirrored, swapped pair; both
    views are filled the same way (``fill`` in ``kwargs``, default "devkit").

    Parameters
    ----------
    left, right : as in :func:`sgbm_disparity`
    max_disp : int
        Search range (px) of both runs.
    **kwargs : passed to :func:`sgbm_disparity` (``block_size``, ``fill``)

    Returns
    -------
    disparity : (H, W) float32 px; lr_error : (H, W) float32 px, ``|d_L(x) - d_R(x - d_L(x))|``
    (a cost-free heuristic, not a variance; large where matching is inconsistent; ``max_disp``
    where ``x - d_L(x)`` leaves the image); matched : (H, W) bool.
    """
    gl, gr = _to_gray_uint8(left, "left"), _to_gray_uint8(right, "right")
    d_l, matched = sgbm_disparity(gl, gr, max_disp, **kwargs)
    d_r_flip, _ = sgbm_disparity(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]),
                                 max_disp, **kwargs)
    d_r = d_r_flip[:, ::-1]
    h, w = d_l.shape
    xs = np.arange(w)[None, :] - np.round(d_l).astype(int)
    inside = xs >= 0
    rows = np.repeat(np.arange(h)[:, None], w, axis=1)
    lr = np.where(inside, np.abs(d_l - d_r[rows, np.clip(xs, 0, w - 1)]), float(max_disp))
    return d_l, lr.astype(np.float32), matched


class SGBMPrediction(NamedTuple):
    """StereoSGBM's maps in the fields of a :class:`~bayesrisk.stereo.pipeline.StereoPrediction`
    (what :func:`~bayesrisk.stereo.evaluation.evaluate_predictor` reads).

    ``disparity`` (H, W) float32 px; ``data_uncertainty`` (H, W) float32: the ranking score of
    :func:`sgbm_predictor` (unit-free, not a variance) or None; ``matched`` (H, W) bool. SGBM has
    no model part and no interval (None).
    """

    disparity: np.ndarray
    data_uncertainty: np.ndarray | None
    matched: np.ndarray
    model_uncertainty: None = None
    lower: None = None
    upper: None = None


#: SGBM uncertainty scores of :func:`sgbm_predictor`
SGBM_SCORES = ("lr", "pkrn", None)


def sgbm_predictor(max_disp=64, *, block_size=5, fill="devkit", score="lr", **score_params):
    """``predict(left, right) -> SGBMPrediction``: StereoSGBM with its own uncertainty score.

    Parameters
    ----------
    max_disp : int
        Search range (px).
    block_size, fill
        As in :func:`sgbm_disparity`.
    score : {"lr", "pkrn", None}
        "lr": the left-right check ``|d_L(x) - d_R(x - d_L(x))|`` of :func:`sgbm_left_right`
        (two SGBM runs); "pkrn": :func:`sgbm_cost_uncertainty` (``score_params`` passed on, e.g.
        ``window``, ``measure``; ``matched=True`` passes SGBM's match mask); None: no score.

    Returns
    -------
    callable ``predict(left, right)`` on images as :func:`sgbm_disparity` takes them (also
    (3, H, W) tensors in [0, 1]).
    """
    if score not in SGBM_SCORES:
        raise ValueError(f"score must be one of {SGBM_SCORES}, got {score!r}")
    if score != "pkrn" and score_params:
        raise ValueError(f"score_params {sorted(score_params)} only apply to score='pkrn'")
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    params = dict(score_params)
    with_mask = bool(params.pop("matched", False))

    def predict(left, right):
        gl, gr = _to_gray_uint8(left, "left"), _to_gray_uint8(right, "right")
        if score == "lr":
            disp, unc, matched = sgbm_left_right(gl, gr, max_disp, block_size=block_size, fill=fill)
            return SGBMPrediction(disp, unc, matched)
        disp, matched = sgbm_disparity(gl, gr, max_disp, block_size=block_size, fill=fill)
        unc = None if score is None else sgbm_cost_uncertainty(
            gl, gr, disp, int(np.ceil(max_disp)), matched=matched if with_mask else None, **params)
        return SGBMPrediction(disp, unc, matched)

    return predict


_MEASURES = ("pkrn", "cost")
_COSTS = ("census", "zncc")


def _census(gray, size):
    """Census transform, (H, W) uint64 codes of ``size x size`` windows (bit = neighbour < centre)."""
    r = size // 2
    img = gray.astype(np.int16)
    pad = np.pad(img, r, mode="edge")
    h, w = gray.shape
    code = np.zeros((h, w), np.uint64)
    bit = 0
    for dy in range(size):
        for dx in range(size):
            if dy == r and dx == r:
                continue
            code |= (pad[dy:dy + h, dx:dx + w] < img).astype(np.uint64) << np.uint64(bit)
            bit += 1
    return code, bit


def _box(volume, window):
    """Mean over ``window x window`` boxes of each (H, W) slice of a (D, H, W) float32 volume."""
    import cv2

    out = np.empty_like(volume)
    for d in range(volume.shape[0]):
        cv2.boxFilter(volume[d], -1, (window, window), dst=out[d], borderType=cv2.BORDER_REFLECT)
    return out


def matching_cost_volume(left, right, max_disp, *, window=9, cost="census", census_size=7):
    """Windowed matching cost of every disparity ``0 .. max_disp - 1`` of a rectified pair.

    Parameters
    ----------
    left, right : (H, W[, 3]) uint8, (H, W, 3) or (3, H, W) float in [0, 1]
    max_disp : int
        Number of disparities D (px).
    window : int
        Odd side (px) of the square box over which the pixel costs are averaged.
    cost : {"census", "zncc"}
        "census": Hamming distance of ``census_size x census_size`` census codes divided by
        the number of bits; "zncc": ``(1 - ZNCC) / 2`` of the grey levels over the window.
    census_size : int
        Odd census window side (px), at most 7 (48 bits).

    Returns
    -------
    (D, H, W) float32 in [0, 1], lower = better match. Disparities whose match ``x - d``
    falls outside the right image get cost 1.
    """
    import cv2

    gl, gr = _to_gray_uint8(left, "left"), _to_gray_uint8(right, "right")
    if gl.shape != gr.shape:
        raise ValueError(f"left and right differ in shape: {gl.shape} vs {gr.shape}")
    h, w = gl.shape
    if isinstance(max_disp, bool) or int(max_disp) != max_disp or not 2 <= int(max_disp) <= w:
        raise ValueError(f"max_disp must be an integer in [2, image width {w}], got {max_disp!r}")
    if isinstance(window, bool) or int(window) != window or window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd integer (px), got {window!r}")
    if cost not in _COSTS:
        raise ValueError(f"cost must be one of {_COSTS}, got {cost!r}")
    n_disp, window = int(max_disp), int(window)
    vol = np.ones((n_disp, h, w), np.float32)
    if cost == "census":
        if isinstance(census_size, bool) or census_size not in (3, 5, 7):
            raise ValueError(f"census_size must be 3, 5 or 7, got {census_size!r}")
        cl, n_bits = _census(gl, int(census_size))
        cr, _ = _census(gr, int(census_size))
        for d in range(n_disp):
            vol[d, :, d:] = np.bitwise_count(cl[:, d:] ^ cr[:, : w - d]) / np.float32(n_bits)
        vol = _box(vol, window)
    else:
        fl, fr = gl.astype(np.float32) / 255, gr.astype(np.float32) / 255
        def box(a):
            return cv2.boxFilter(a, -1, (window, window), borderType=cv2.BORDER_REFLECT)

        mu_l = box(fl)
        var_l = np.maximum(box(fl * fl) - mu_l**2, 0)
        for d in range(n_disp):
            shifted = np.empty_like(fr)
            shifted[:, d:] = fr[:, : w - d]
            shifted[:, :d] = fr[:, :1]
            mu_r = box(shifted)
            var_r = np.maximum(box(shifted * shifted) - mu_r**2, 0)
            cov = box(fl * shifted) - mu_l * mu_r
            zncc = cov / np.sqrt(var_l * var_r + 1e-8)
            vol[d] = np.clip((1 - zncc) / 2, 0, 1)
    for d in range(1, n_disp):
        vol[d, :, :d] = 1.0
    return vol


def sgbm_cost_uncertainty(left, right, disparity, max_disp=64, *, window=9, measure="pkrn", cost="census",
                          census_size=7, matched=None, eps=1e-3):
    """Cost-based confidence of a disparity map (e.g. SGBM's), larger = less sure.

    OpenCV's StereoSGBM does not expose its cost volume, so a simple windowed matching cost
    is recomputed here (:func:`matching_cost_volume`) and read at the given disparity
    ``d_hat`` (rounded to the nearest integer, clipped to ``0 .. max_disp - 1``). The
    defaults (census 7x7, 9x9 box, ``measure="pkrn"``, no ``matched`` mask) had the lowest AUSE
    on the shipped model's training scenes with SGBM's devkit-filled disparity
    (docs/baselines.md; ``benchmarks/sgbm_fair.py select``); the mask helps only with
    ``fill="zero"``, whose holes it flags.

    Parameters
    ----------
    left, right : (H, W[, 3]) uint8, (H, W, 3) or (3, H, W) float in [0, 1]
    disparity : (H, W) float, px
        The disparity to score (e.g. ``sgbm_disparity(...)[0]``).
    max_disp : int
        Disparities searched: ``0 .. max_disp - 1`` px.
    window, cost, census_size
        Cost volume settings (:func:`matching_cost_volume`).
    measure : {"pkrn", "cost"}
        "pkrn": peak ratio ``(c(d_hat) + eps) / (c2 + eps)`` with ``c2`` the lowest cost of
        the disparities more than 1 px away from ``d_hat`` (non-adjacent second minimum):
        about 1 or more where another disparity matches as well or better, small where
        ``d_hat`` is a clear, distinct minimum. "cost": ``c(d_hat)`` in [0, 1], the
        matching cost at the scored disparity.
    matched : (H, W) bool or None
        SGBM's match mask (``sgbm_disparity(...)[1]``); pixels without a match are ranked
        above every matched pixel (their score is raised by ``1 + max score``).
    eps : float
        "pkrn" only: added to both costs of the ratio; keeps textureless areas, where
        every cost is near 0, at a ratio near 1.

    Returns
    -------
    (H, W) float32, finite, >= 0: a heuristic *ranking score* (unit-free), not a variance.
    """
    d = np.asarray(disparity)
    if measure not in _MEASURES:
        raise ValueError(f"measure must be one of {_MEASURES}, got {measure!r}")
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    vol = matching_cost_volume(left, right, max_disp, window=window, cost=cost, census_size=census_size)
    if d.shape != vol.shape[1:]:
        raise ValueError(f"disparity must be an (H, W) map of the image size {vol.shape[1:]}, got shape {d.shape}")
    if matched is not None and np.shape(matched) != d.shape:
        raise ValueError(f"matched must be an (H, W) mask of the image size {d.shape}, got shape {np.shape(matched)}")
    if not np.isfinite(d).all():
        raise ValueError("disparity contains NaN or inf values")
    n_disp = vol.shape[0]
    d_hat = np.clip(np.rint(d), 0, n_disp - 1).astype(np.int64)[None]
    c_hat = np.take_along_axis(vol, d_hat, axis=0)[0]
    if measure == "cost":
        score = c_hat
    else:
        for off in (-1, 0, 1):  # hide d_hat and its neighbours, then take the minimum
            np.put_along_axis(vol, np.clip(d_hat + off, 0, n_disp - 1), np.inf, axis=0)
        c2 = vol.min(axis=0)
        c2 = np.where(np.isfinite(c2), c2, 1.0)  # under 4 disparities: no second minimum
        score = (c_hat + eps) / (c2 + eps)
    if matched is not None:
        score = np.where(np.asarray(matched, dtype=bool), score, score + 1.0 + float(score.max()))
    return score.astype(np.float32)
