"""Readers and writers for stereo images and disparity ground truth.

Every reader names the offending file in its error and says what it expected. Every writer
refuses to replace an existing file unless ``overwrite=True`` and writes atomically (a
temporary file in the destination folder, then :func:`os.replace`).

Formats (see ``docs/algorithms.md`` section 6 and ``docs/datasets.md``):

* PFM: float32, header ``PF`` (3 channels) or ``Pf`` (1 channel), ``W H``, scale (negative =
  little endian), rows stored bottom-up.
* KITTI 2012/2015 and DrivingStereo disparity: uint16 PNG, ``d = value / 256``, 0 = unknown.
* Middlebury 2001-2006: 8-bit PNG/PGM, ``d = value / scale``, 0 = unknown.
* Middlebury 2014/2021: ``disp0GT.pfm`` (``inf`` = unknown) and ``calib.txt``.
* Virtual KITTI 2 depth: uint16 PNG in cm, ``d = f * B / depth_m`` with ``f = 725.0087`` px
  and ``B = 0.532725`` m.

I/O never imports the model.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from .._files import atomic_write_bytes

__all__ = [
    "StereoFileError",
    "read_pfm",
    "write_pfm",
    "read_image",
    "read_kitti_disparity",
    "write_kitti_disparity",
    "read_drivingstereo_disparity",
    "read_middlebury_scaled",
    "read_middlebury2014",
    "read_calib",
    "read_vkitti2_depth",
    "read_vkitti2_depth_as_disparity",
    "VKITTI2_FOCAL_PX",
    "VKITTI2_BASELINE_M",
    "MAX_IMAGE_PIXELS",
    "max_image_pixels",
]

#: Largest image (width * height) the readers decode: 100 Mpx, e.g. 10000x10000 (a uint8 RGB copy
#: is 300 MB). A file whose header claims more is refused before decoding (a 389 KB PNG can
#: claim 20000x20000 and decode to 1.2 GB). Override here or with ``$BAYESRISK_MAX_IMAGE_PIXELS``.
MAX_IMAGE_PIXELS = 100_000_000
MAX_IMAGE_PIXELS_ENV = "BAYESRISK_MAX_IMAGE_PIXELS"

#: Largest disparity a KITTI uint16 PNG holds, px (65535 / 256).
KITTI_MAX_DISPARITY = 65535 / 256.0

#: Virtual KITTI 2 focal length of both cameras, px.
VKITTI2_FOCAL_PX = 725.0087
#: Virtual KITTI 2 stereo baseline, m.
VKITTI2_BASELINE_M = 0.532725


class StereoFileError(ValueError):
    """A stereo file exists but is not what it should be (corrupt, truncated, wrong format).

    The message always names the file and what was expected.
    """


# --------------------------------------------------------------------------- helpers
def _existing_file(path) -> Path:
    path = Path(path)
    if not path.is_file():
        if path.exists():
            raise StereoFileError(f"{path}: expected a file, found a directory or special file")
        raise FileNotFoundError(f"{path}: file not found")
    return path


def _imread_unchanged(path) -> np.ndarray:
    """Decode an image file with cv2 (``IMREAD_UNCHANGED``), raising a clear error."""
    path = _existing_file(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise StereoFileError(f"{path}: file is empty, expected an image (PNG/PGM/JPEG)")
    _check_decoded_size(data, path)
    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # e.g. a header beyond OpenCV's own CV_IO_MAX_IMAGE_PIXELS
        reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise StereoFileError(f"{path}: cannot decode image (OpenCV: {reason})") from None
    if img is None:
        raise StereoFileError(
            f"{path}: cannot decode image (corrupt, truncated or not a PNG/PGM/JPEG file)"
        )
    if data[:8].tobytes() == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-64:].tobytes():
        # libpng may return a partially decoded image for a truncated file.
        raise StereoFileError(f"{path}: truncated PNG (no IEND chunk at the end of the file)")
    return img


def _image_size(data: np.ndarray):
    """(width, height) from an image header without decoding it, or None if unknown."""
    head = data[:32].tobytes()
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    try:
        from PIL import Image  # a matplotlib dependency; reads only the header here
    except ImportError:  # pragma: no cover
        return None
    import io as _bytesio

    try:
        with Image.open(_bytesio.BytesIO(data.tobytes())) as im:
            return im.size
    except Exception:  # not a format Pillow knows: let OpenCV decide
        return None


def _check_decoded_size(data: np.ndarray, path) -> None:
    size = _image_size(data)
    limit = max_image_pixels()
    if size is not None and size[0] * size[1] > limit:
        raise StereoFileError(
            f"{path}: image header claims {size[0]}x{size[1]} px ({size[0] * size[1]:,} px), more than the "
            f"decode limit of {limit:,} px (a guard against decompression bombs); raise "
            f"bayesrisk.stereo.io.MAX_IMAGE_PIXELS or the {MAX_IMAGE_PIXELS_ENV} environment variable "
            "if the file is genuine"
        )


def max_image_pixels() -> int:
    """The decode-size cap in px: ``$BAYESRISK_MAX_IMAGE_PIXELS`` if set, else :data:`MAX_IMAGE_PIXELS`."""
    env = os.environ.get(MAX_IMAGE_PIXELS_ENV)
    if env:
        try:
            return int(float(env))
        except ValueError:
            raise ValueError(f"{MAX_IMAGE_PIXELS_ENV} must be a number of pixels, got {env!r}") from None
    return int(MAX_IMAGE_PIXELS)


def _check_dtype(img: np.ndarray, dtype, path, what: str) -> None:
    if img.dtype != dtype:
        bits = {np.uint8: 8, np.uint16: 16}
        raise StereoFileError(
            f"{path}: expected a {bits.get(dtype, '?')}-bit {what}, got dtype {img.dtype} "
            f"with shape {img.shape}"
        )


def _check_single_channel(img: np.ndarray, path, what: str) -> None:
    if img.ndim != 2:
        raise StereoFileError(
            f"{path}: expected a single-channel {what}, got shape {img.shape}"
        )


# --------------------------------------------------------------------------- PFM
def read_pfm(path) -> np.ndarray:
    """Read a PFM file.

    Parameters
    ----------
    path : str or Path
        ``.pfm`` file. Header ``PF`` (3 channels) or ``Pf`` (1 channel), then ``W H``, then
        the scale (negative = little endian), then float32 rows stored bottom-up.

    Returns
    -------
    ndarray
        float32, shape (H, W) for ``Pf`` or (H, W, 3) for ``PF``, top row first, native
        byte order. Values are returned as stored (the scale's magnitude is ignored, as in
        SceneFlow and Middlebury).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    StereoFileError
        If the header is malformed or the data is truncated.
    """
    path = _existing_file(path)
    with open(path, "rb") as fh:
        magic = fh.readline().strip()
        if magic not in (b"PF", b"Pf"):
            raise StereoFileError(
                f"{path}: not a PFM file (expected header 'PF' or 'Pf', got {magic[:16]!r})"
            )
        channels = 3 if magic == b"PF" else 1
        dims = fh.readline()
        m = re.fullmatch(rb"\s*(\d+)\s+(\d+)\s*", dims)
        if m is None:
            raise StereoFileError(
                f"{path}: malformed PFM header, expected 'width height', got {dims[:32]!r}"
            )
        width, height = int(m.group(1)), int(m.group(2))
        if width == 0 or height == 0:
            raise StereoFileError(f"{path}: PFM header gives an empty image ({width}x{height})")
        scale_line = fh.readline()
        try:
            scale = float(scale_line.strip())
        except ValueError:
            raise StereoFileError(
                f"{path}: malformed PFM header, expected a scale, got {scale_line[:32]!r}"
            ) from None
        if scale == 0 or not np.isfinite(scale):
            raise StereoFileError(f"{path}: PFM scale must be finite and non-zero, got {scale}")
        dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
        count = width * height * channels
        # compare with the bytes left before reading: a corrupt header must not allocate gigabytes
        available = os.fstat(fh.fileno()).st_size - fh.tell()
        if available < count * 4:
            raise StereoFileError(
                f"{path}: truncated PFM data, expected {count * 4} bytes for {width}x{height}x"
                f"{channels} float32, got {available}"
            )
        raw = fh.read(count * 4)
    if len(raw) < count * 4:
        raise StereoFileError(
            f"{path}: truncated PFM data, expected {count * 4} bytes for {width}x{height}x"
            f"{channels} float32, got {len(raw)}"
        )
    data = np.frombuffer(raw, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(data.reshape(shape)))


def write_pfm(path, array, *, little_endian: bool = True, overwrite: bool = False) -> Path:
    """Write a float32 PFM file (rows bottom-up, scale magnitude 1).

    Parameters
    ----------
    path : str or Path
        Destination file.
    array : array_like
        Shape (H, W), (H, W, 1) or (H, W, 3); cast to float32. Finite values beyond the
        float32 range raise ValueError (they would turn into inf); NaN and inf are stored.
    little_endian : bool, default True
        Byte order of the data (written as scale ``-1`` or ``1``).
    overwrite : bool, default False
        Replace an existing file; otherwise raise :class:`FileExistsError`.

    Returns
    -------
    Path
        The written path.
    """
    src = np.asarray(array)
    if src.dtype != np.float32 and np.issubdtype(src.dtype, np.number):
        big = np.isfinite(src) & (np.abs(src.astype(np.float64)) > np.finfo(np.float32).max)
        if big.any():
            raise ValueError(f"{path}: {int(big.sum())} finite values are beyond the float32 range "
                             f"(±{np.finfo(np.float32).max:.4g}) that PFM stores, e.g. "
                             f"{float(src[big].flat[0]):.4g}; they would be read back as inf")
    arr = src.astype(np.float32)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 2:
        magic = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"{path}: PFM needs shape (H, W), (H, W, 1) or (H, W, 3), got {arr.shape}")
    height, width = arr.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    header = magic + b"\n" + f"{width} {height}\n".encode() + (b"-1\n" if little_endian else b"1\n")
    payload = header + np.flipud(arr).astype(dtype).tobytes()
    return atomic_write_bytes(payload, path, overwrite=overwrite, make_parents=False)


# --------------------------------------------------------------------------- images
def read_image(path, *, allow_16bit: bool = False) -> np.ndarray:
    """Read an image as RGB uint8.

    Parameters
    ----------
    path : str or Path
        PNG, PGM/PPM or JPEG file. Grayscale images are expanded to 3 channels; an alpha
        channel is dropped.
    allow_16bit : bool, default False
        16-bit images are rejected unless True, in which case they are scaled to 8 bits
        (``round(v / 257)``).

    Returns
    -------
    ndarray
        uint8, shape (H, W, 3), RGB channel order.
    """
    img = _imread_unchanged(path)
    if img.dtype == np.uint16:
        if not allow_16bit:
            raise StereoFileError(
                f"{path}: expected an 8-bit image, got a 16-bit one "
                "(pass allow_16bit=True to scale it to 8 bits)"
            )
        img = np.round(img.astype(np.float32) / 257.0).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise StereoFileError(f"{path}: expected an 8-bit image, got dtype {img.dtype}")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.ndim == 3 and img.shape[2] == 1:
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if img.ndim == 3 and img.shape[2] == 3:
        return np.ascontiguousarray(img[:, :, ::-1])
    if img.ndim == 3 and img.shape[2] == 4:
        return np.ascontiguousarray(img[:, :, 2::-1])
    raise StereoFileError(f"{path}: expected a gray, RGB or RGBA image, got shape {img.shape}")


# --------------------------------------------------------------------------- KITTI-style
def _read_uint16_div256(path, what: str):
    img = _imread_unchanged(path)
    _check_dtype(img, np.uint16, path, f"{what} PNG (value = disparity * 256)")
    _check_single_channel(img, path, f"{what} PNG")
    valid = img > 0
    disp = img.astype(np.float32) / 256.0
    return disp, valid


def read_kitti_disparity(path):
    """Read a KITTI 2012/2015 disparity PNG.

    Parameters
    ----------
    path : str or Path
        uint16 single-channel PNG, ``disparity = value / 256``, value 0 = no ground truth.

    Returns
    -------
    disparity : ndarray
        float32 (H, W), px; 0 where unknown.
    valid : ndarray
        bool (H, W), True where the ground truth is known.
    """
    return _read_uint16_div256(path, "KITTI disparity")


def read_drivingstereo_disparity(path):
    """Read a DrivingStereo disparity PNG (uint16, ``value / 256``, 0 = unknown).

    Returns
    -------
    disparity : ndarray
        float32 (H, W), px; 0 where unknown.
    valid : ndarray
        bool (H, W).
    """
    return _read_uint16_div256(path, "DrivingStereo disparity")


def write_kitti_disparity(path, disparity, valid=None, *, overwrite: bool = False) -> Path:
    """Write a disparity map as a KITTI uint16 PNG (``round(d * 256)``, 0 = unknown).

    Parameters
    ----------
    path : str or Path
        Destination ``.png``.
    disparity : array_like
        (H, W), px. Valid values above 65535/256 = 255.996 px raise ValueError (the format
        cannot hold them); valid values below 1/256 px are stored as 1/256.
    valid : array_like of bool, optional
        (H, W). Default: ``isfinite(d) & (d > 0)``. Invalid pixels are stored as 0.
    overwrite : bool, default False
        Replace an existing file; otherwise raise :class:`FileExistsError`.

    Returns
    -------
    Path
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{path}: disparity must have shape (H, W), got {d.shape}")
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != d.shape:
            raise ValueError(f"{path}: valid shape {valid.shape} != disparity shape {d.shape}")
        ok &= valid
    too_big = ok & (d > KITTI_MAX_DISPARITY)
    if too_big.any():
        raise ValueError(
            f"{path}: {int(too_big.sum())} valid disparities exceed {KITTI_MAX_DISPARITY:.3f} px (max "
            f"{float(d[too_big].max()):.6g}), the largest value a KITTI uint16 PNG (d * 256) holds; "
            "mark them invalid or store the map as PFM/npy"
        )
    out = np.zeros(d.shape, dtype=np.uint16)
    out[ok] = np.clip(np.round(d[ok] * 256.0), 1, 65535).astype(np.uint16)
    success, buf = cv2.imencode(".png", out)
    if not success:
        raise StereoFileError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(buf.tobytes(), path, overwrite=overwrite, make_parents=False)


# --------------------------------------------------------------------------- Middlebury
def read_middlebury_scaled(path, scale: float):
    """Read a Middlebury 2001-2006 disparity map (8-bit PNG/PGM).

    Parameters
    ----------
    path : str or Path
        8-bit single-channel PNG or PGM.
    scale : float
        ``disparity = value / scale`` (Tsukuba 16, Venus 8, Teddy/Cones 4, 2005/2006
        HalfSize 2).

    Returns
    -------
    disparity : ndarray
        float32 (H, W), px; 0 where unknown (value 0).
    valid : ndarray
        bool (H, W).
    """
    if not (isinstance(scale, (int, float, np.number)) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"{path}: scale must be a finite number > 0, got {scale!r}")
    img = _imread_unchanged(path)
    _check_dtype(img, np.uint8, path, f"Middlebury disparity (value = disparity * {scale})")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        # Some copies are stored as gray RGB: accept only if the channels agree.
        if not (np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2])):
            raise StereoFileError(
                f"{path}: expected a single-channel disparity image, got a colour image"
            )
        img = img[..., 0]
    _check_single_channel(img, path, "Middlebury disparity image")
    valid = img > 0
    return img.astype(np.float32) / np.float32(scale), valid


def read_middlebury2014(path):
    """Read a Middlebury 2014/2021 ``disp0GT.pfm`` (``inf`` = unknown).

    Returns
    -------
    disparity : ndarray
        float32 (H, W), px; 0 where unknown.
    valid : ndarray
        bool (H, W), finite and > 0.
    """
    d = read_pfm(path)
    if d.ndim != 2:
        raise StereoFileError(f"{path}: expected a single-channel PFM ('Pf'), got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    return np.where(valid, d, 0).astype(np.float32), valid


_MATRIX_RE = re.compile(r"\[(.*)\]", re.S)


def read_calib(path) -> dict:
    """Read a Middlebury 2014 ``calib.txt``.

    Parameters
    ----------
    path : str or Path
        Lines ``key=value``; ``cam0``/``cam1`` are 3x3 matrices ``[f 0 cx; 0 f cy; 0 0 1]``.

    Returns
    -------
    dict
        ``cam0``, ``cam1``: float64 (3, 3); ``doffs`` (px), ``baseline`` (mm), ``vmin``,
        ``vmax``, ``dyavg``, ``dymax`` as float; ``width``, ``height``, ``ndisp``, ``isint``
        as int; other keys kept as float where possible, else str.
    """
    path = _existing_file(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise StereoFileError(f"{path}: expected a text calib.txt file") from None
    out: dict = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        if "=" not in line:
            raise StereoFileError(f"{path}:{lineno}: expected 'key=value', got {line[:40]!r}")
        key, value = (s.strip() for s in line.split("=", 1))
        if key in ("cam0", "cam1"):
            m = _MATRIX_RE.fullmatch(value)
            try:
                rows = [[float(v) for v in r.split()] for r in m.group(1).split(";")]
                mat = np.array(rows, dtype=np.float64)
                if mat.shape != (3, 3):
                    raise ValueError
            except (AttributeError, ValueError):
                raise StereoFileError(
                    f"{path}:{lineno}: expected {key}=[f 0 cx; 0 f cy; 0 0 1], got {value[:60]!r}"
                ) from None
            out[key] = mat
        elif key in ("width", "height", "ndisp", "isint"):
            try:
                out[key] = int(float(value))
            except ValueError:
                raise StereoFileError(f"{path}:{lineno}: expected an integer {key}, got {value!r}") from None
        else:
            try:
                out[key] = float(value)
            except ValueError:
                out[key] = value
    missing = [k for k in ("cam0", "cam1", "doffs", "baseline") if k not in out]
    if missing:
        raise StereoFileError(f"{path}: calib.txt lacks required keys {missing}")
    return out


# --------------------------------------------------------------------------- Virtual KITTI 2
def read_vkitti2_depth(path) -> np.ndarray:
    """Read a Virtual KITTI 2 depth PNG.

    Returns
    -------
    ndarray
        float32 (H, W), depth in metres (stored uint16 value in cm / 100). The sky is stored
        as 65535 (655.35 m).
    """
    img = _imread_unchanged(path)
    _check_dtype(img, np.uint16, path, "Virtual KITTI 2 depth PNG (depth in cm)")
    if img.ndim == 3:
        # Some tools save the depth as 3 identical channels.
        if img.shape[2] == 3 and (img[..., 0] == img[..., 1]).all() and (img[..., 0] == img[..., 2]).all():
            img = img[..., 0]
    _check_single_channel(img, path, "Virtual KITTI 2 depth PNG")
    return img.astype(np.float32) / 100.0


def read_vkitti2_depth_as_disparity(path, *, focal_px: float = VKITTI2_FOCAL_PX,
                                    baseline_m: float = VKITTI2_BASELINE_M):
    """Read a Virtual KITTI 2 depth PNG and convert it to disparity.

    Parameters
    ----------
    path : str or Path
        uint16 depth PNG in cm.
    focal_px : float, default 725.0087
        Focal length, px.
    baseline_m : float, default 0.532725
        Baseline, m.

    Returns
    -------
    disparity : ndarray
        float32 (H, W), px: ``focal_px * baseline_m / depth_m``; 0 where depth is 0.
    valid : ndarray
        bool (H, W), depth > 0.
    """
    depth = read_vkitti2_depth(path)
    valid = depth > 0
    disp = np.zeros_like(depth)
    disp[valid] = np.float32(focal_px * baseline_m) / depth[valid]
    return disp, valid

