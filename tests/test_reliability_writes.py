"""Issue 13, files: values a format cannot hold, symlinks and special files as targets,
file modes, decompression bombs, and the messages for files that are not bayesrisk files."""
import os
import stat
import struct
import zlib

import cv2
import numpy as np
import pytest
import torch

from bayesrisk import persistence
from bayesrisk.persistence import load_checked, save_checked
from bayesrisk.stereo import io


# --------------------------------------------------------------------------- item 8: out-of-range values
def test_middlebury_scale_must_be_finite(tmp_path):
    p = tmp_path / "disp.png"
    cv2.imwrite(str(p), np.full((8, 8), 40, np.uint8))
    for scale in (float("inf"), float("nan"), 0, -2):
        with pytest.raises(ValueError, match=r"disp\.png: scale must be a finite number > 0"):
            io.read_middlebury_scaled(p, scale)


def test_kitti_writer_refuses_disparities_it_cannot_hold(tmp_path):
    d = np.full((4, 5), 10.0)
    d[1, 2] = 300.0
    with pytest.raises(ValueError, match=r"k\.png: 1 valid disparities exceed 255\.996 px"):
        io.write_kitti_disparity(tmp_path / "k.png", d)
    assert not (tmp_path / "k.png").exists()
    # marked invalid, the same value is fine (stored as 0 = unknown)
    io.write_kitti_disparity(tmp_path / "k.png", d, valid=d < 256)
    back, valid = io.read_kitti_disparity(tmp_path / "k.png")
    assert not valid[1, 2] and np.allclose(back[valid], 10.0)


def test_pfm_writer_refuses_values_beyond_float32(tmp_path):
    a = np.ones((3, 4))
    a[0, 0] = 1e300
    with pytest.raises(ValueError, match=r"x\.pfm: 1 finite values are beyond the float32 range"):
        io.write_pfm(tmp_path / "x.pfm", a)
    assert not (tmp_path / "x.pfm").exists()
    a[0, 0] = np.inf  # inf (Middlebury's "unknown") is stored as such
    io.write_pfm(tmp_path / "x.pfm", a)
    assert np.isinf(io.read_pfm(tmp_path / "x.pfm")[0, 0])


# --------------------------------------------------------------------------- item 9: symlinks, special files
def test_overwrite_through_a_symlink_keeps_the_link(tmp_path):
    target = save_checked({"v": 1}, tmp_path / "real.bayesrisk", kind="t")
    link = tmp_path / "link.bayesrisk"
    link.symlink_to(target.name)
    save_checked({"v": 2}, link, kind="t", overwrite=True)
    assert link.is_symlink() and os.readlink(link) == "real.bayesrisk"
    assert load_checked(target, kind="t")["v"] == 2
    with pytest.raises(FileExistsError, match=r"link\.bayesrisk already exists"):
        save_checked({"v": 3}, link, kind="t")
    # the same for the stereo writers
    io.write_pfm(tmp_path / "a.pfm", np.zeros((2, 2)))
    (tmp_path / "b.pfm").symlink_to("a.pfm")
    io.write_pfm(tmp_path / "b.pfm", np.ones((2, 2)), overwrite=True)
    assert (tmp_path / "b.pfm").is_symlink() and io.read_pfm(tmp_path / "a.pfm").sum() == 4


def test_special_files_are_never_replaced(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match=r"fifo exists and is not a regular file"):
        save_checked({"v": 1}, fifo, kind="t", overwrite=True)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    (tmp_path / "dev").symlink_to("/dev/null")  # a link to a device: refused too
    with pytest.raises(ValueError, match=r"dev exists and is not a regular file"):
        io.write_pfm(tmp_path / "dev", np.zeros((2, 2)), overwrite=True)
    assert os.path.islink(tmp_path / "dev")


def test_new_files_get_umask_mode_and_replaced_files_keep_theirs(tmp_path):
    old = os.umask(0o022)
    try:
        p = save_checked({"v": 1}, tmp_path / "m.bayesrisk", kind="t")
        q = io.write_pfm(tmp_path / "m.pfm", np.zeros((2, 2)))
        r = io.write_kitti_disparity(tmp_path / "m.png", np.ones((2, 2)))
        for f in (p, q, r):
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o644, f
        os.chmod(p, 0o600)
        save_checked({"v": 2}, p, kind="t", overwrite=True)
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    finally:
        os.umask(old)


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    dead = tmp_path / ".m.bayesrisk.tmp-999999999"  # above Linux's pid_max: no such process
    dead.write_bytes(b"half")
    alive = tmp_path / f".m.bayesrisk.tmp-{os.getppid()}"
    alive.write_bytes(b"another writer")
    save_checked({"v": 1}, tmp_path / "m.bayesrisk", kind="t")
    assert not dead.exists() and alive.exists()


# --------------------------------------------------------------------------- item 12: decode errors and size cap
def _png_header_only(width, height) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


@pytest.mark.parametrize("reader", [io.read_image, io.read_kitti_disparity,
                                    lambda p: io.read_middlebury_scaled(p, 4)])
def test_png_claiming_a_huge_size_is_refused_before_decoding(tmp_path, reader):
    p = tmp_path / "bomb.png"
    p.write_bytes(_png_header_only(100_000, 100_000))
    assert p.stat().st_size < 400
    with pytest.raises(io.StereoFileError, match=r"bomb\.png: image header claims 100000x100000 px"):
        reader(p)


def test_opencv_errors_become_stereo_file_errors(tmp_path, monkeypatch):
    p = tmp_path / "big.png"
    p.write_bytes(_png_header_only(100_000, 100_000))
    monkeypatch.setattr(io, "MAX_IMAGE_PIXELS", 10**11)  # past our cap: OpenCV's own limit speaks
    with pytest.raises(io.StereoFileError, match=r"big\.png: cannot decode image \(OpenCV"):
        io.read_image(p)


def test_decode_cap_is_configurable(tmp_path, monkeypatch):
    p = tmp_path / "img.png"
    cv2.imwrite(str(p), np.zeros((40, 50, 3), np.uint8))
    assert io.read_image(p).shape == (40, 50, 3)
    monkeypatch.setenv("BAYESRISK_MAX_IMAGE_PIXELS", "1000")
    with pytest.raises(io.StereoFileError, match=r"img\.png: image header claims 50x40 px.*1,000 px"):
        io.read_image(p)
    monkeypatch.delenv("BAYESRISK_MAX_IMAGE_PIXELS")
    monkeypatch.setattr(io, "MAX_IMAGE_PIXELS", 1999)
    with pytest.raises(io.StereoFileError, match="decode limit"):
        io.read_image(tmp_path / "img.png")
    jpg = tmp_path / "img.jpg"  # sizes of other formats come from Pillow's header reader
    cv2.imwrite(str(jpg), np.zeros((40, 50, 3), np.uint8))
    with pytest.raises(io.StereoFileError, match=r"img\.jpg: image header claims 50x40"):
        io.read_image(jpg)


# --------------------------------------------------------------------------- messages for foreign files
class _Code:
    def __reduce__(self):
        return (os.system, ("true",))


def test_pickled_file_refusal_never_advises_turning_protection_off(tmp_path):
    p = tmp_path / "evil.bayesrisk"
    torch.save({"x": _Code()}, p)
    with pytest.raises(ValueError) as err:
        load_checked(p, kind="t")
    text = str(err.value)
    assert "evil.bayesrisk" in text and "could run code" in text
    assert "weights_only" not in text and "False" not in text
    env = {"format": "bayesrisk", "kind": "t", "format_version": 1, "library_version": "x"}
    inner = __import__("io").BytesIO()
    torch.save({"x": _Code()}, inner)
    data = inner.getvalue()
    env.update(sha256=__import__("hashlib").sha256(data).hexdigest(),
               payload=torch.frombuffer(bytearray(data), dtype=torch.uint8))
    torch.save(env, p)
    with pytest.raises(ValueError) as err:
        load_checked(p, kind="t")
    assert "could run code" in str(err.value) and "weights_only" not in str(err.value)


def test_non_model_files_get_a_plain_message(tmp_path):
    p = tmp_path / "report.md"
    p.write_text("# report\n\nEPE 1.2 px\n")
    with pytest.raises(ValueError) as err:
        load_checked(p, kind="t")
    assert "report.md is not a readable bayesrisk file: not a torch archive" in str(err.value)
    assert "weights_only" not in str(err.value) and "torch.load" not in str(err.value)


def test_model_path_that_is_a_directory(tmp_path):
    save_checked({"v": 1}, tmp_path / "model.bayesrisk", kind="t")
    with pytest.raises(IsADirectoryError, match=r"is a directory, expected a bayesrisk file; did you mean .*model\.bayesrisk"):
        load_checked(tmp_path, kind="t")
    assert persistence.atomic_write_bytes  # still exported from persistence
