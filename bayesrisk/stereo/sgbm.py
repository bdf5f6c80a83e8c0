"""OpenCV StereoSGBM, the classical reference row of the tables.

OpenCV returns 16x fixed-point disparities; invalid pixels are ``(minDisparity - 1) * 16``
(ALGORITHMS.md section 5). They are returned here as NaN-free float32 px with a validity mask;
invalid pixels are filled from the left neighbour so that EPE is defined everywhere.
"""
from __future__ import annotations

import numpy as np

__all__ = ["sgbm_disparity"]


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


def sgbm_disparity(left, right, max_disp=64, *, block_size=5, fill_invalid=True):
    """Semi-global block matching disparity of a rectified pair.

    Parameters
    ----------
    left, right : (H, W[, 3]) uint8, (H, W, 3) or (3, H, W) float in [0, 1]
    max_disp : int
        Disparity search range in px (rounded up to a multiple of 16 as OpenCV requires).
    block_size : int
        Odd matching block size.
    fill_invalid : bool
        Replace pixels without a match by the nearest valid disparity to their left.

    Returns
    -------
    disparity : (H, W) float32, px
    matched : (H, W) bool, False where SGBM found no match
    """
    import cv2

    gl, gr = _to_gray_uint8(left, "left"), _to_gray_uint8(right, "right")
    if gl.shape != gr.shape:
        raise ValueError(f"left and right differ in shape: {gl.shape} vs {gr.shape}")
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
    disp = raw.astype(np.float32) / 16.0
    if fill_invalid:
        disp = np.where(matched, disp, np.nan)
        for row in disp:
            idx = np.where(np.isfinite(row), np.arange(row.size), 0)
            np.maximum.accumulate(idx, out=idx)
            filled = row[idx]
            row[:] = np.where(np.isfinite(filled), filled, 0.0)
    else:
        disp[~matched] = 0.0
    return disp.astype(np.float32), matched
