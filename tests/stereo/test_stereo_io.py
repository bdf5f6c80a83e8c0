"""Round trips and error messages of bayesrisk.stereo.io."""
import resource
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bayesrisk.stereo import io

MB = Path(io.__file__).parent / "data" / "middlebury"


@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
@pytest.mark.parametrize("little", [True, False])
def test_pfm_round_trip(tmp_path, shape, little):
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    a.flat[0] = np.inf
    p = io.write_pfm(tmp_path / "a.pfm", a, little_endian=little)
    b = io.read_pfm(p)
    assert b.dtype == np.float32 and b.shape == shape
    np.testing.assert_array_equal(a, b)


def test_pfm_layout_by_hand(tmp_path):
    # Big endian (positive scale), rows bottom-up: the first stored row is the image's last.
    data = np.array([[1, 2, 3], [4, 5, 6]], ">f4")
    (tmp_path / "h.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + data[::-1].tobytes())
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "h.pfm"), data.astype(np.float32))
    (tmp_path / "l.pfm").write_bytes(b"Pf\n3 2\n-1.0\n" + data[::-1].astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "l.pfm"), data.astype(np.float32))


def test_pfm_errors_name_file(tmp_path):
    p = tmp_path / "t.pfm"
    io.write_pfm(p, np.ones((8, 8), np.float32))
    with pytest.raises(FileExistsError, match="t.pfm"):
        io.write_pfm(p, np.zeros((8, 8), np.float32))
    io.write_pfm(p, np.zeros((8, 8), np.float32), overwrite=True)
    assert io.read_pfm(p).max() == 0
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(io.StereoFileError, match=r"t\.pfm.*truncated"):
        io.read_pfm(p)
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(io.StereoFileError, match=r"bad\.pfm.*PF"):
        io.read_pfm(tmp_path / "bad.pfm")
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        io.read_pfm(tmp_path / "missing.pfm")
    assert not list(tmp_path.glob("*.tmp"))


def test_kitti_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    d = rng.uniform(0.5, 200, size=(6, 9)).astype(np.float32)
    valid = rng.random((6, 9)) > 0.3
    p = io.write_kitti_disparity(tmp_path / "d.png", d, valid)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    d2, v2 = io.read_kitti_disparity(p)
    np.testing.assert_array_equal(v2, valid)
    assert np.abs(d2[valid] - d[valid]).max() <= 1 / 512 + 1e-6
    assert (d2[~valid] == 0).all()
    d3, v3 = io.read_drivingstereo_disparity(p)
    np.testing.assert_array_equal(d3, d2)
    with pytest.raises(FileExistsError):
        io.write_kitti_disparity(p, d)


def test_bit_depth_checks(tmp_path):
    cv2.imwrite(str(tmp_path / "u8.png"), np.full((4, 4), 7, np.uint8))
    with pytest.raises(io.StereoFileError, match=r"u8\.png.*16-bit"):
        io.read_kitti_disparity(tmp_path / "u8.png")
    with pytest.raises(io.StereoFileError, match=r"u8\.png.*16-bit"):
        io.read_vkitti2_depth_as_disparity(tmp_path / "u8.png")
    cv2.imwrite(str(tmp_path / "u16.png"), np.full((4, 4), 700, np.uint16))
    with pytest.raises(io.StereoFileError, match=r"u16\.png.*8-bit"):
        io.read_middlebury_scaled(tmp_path / "u16.png", 4)
    with pytest.raises(io.StereoFileError, match=r"u16\.png.*16-bit"):
        io.read_image(tmp_path / "u16.png")
    img = io.read_image(tmp_path / "u16.png", allow_16bit=True)
    assert img.dtype == np.uint8 and img.shape == (4, 4, 3) and img[0, 0, 0] == 3


def test_read_image_gray_and_rgb_order(tmp_path):
    cv2.imwrite(str(tmp_path / "g.png"), np.arange(12, dtype=np.uint8).reshape(3, 4))
    g = io.read_image(tmp_path / "g.png")
    assert g.shape == (3, 4, 3) and (g[..., 0] == g[..., 2]).all()
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 2] = 200  # red in OpenCV's BGR order
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    assert io.read_image(tmp_path / "c.png")[0, 0].tolist() == [200, 0, 0]


@pytest.mark.parametrize("name", ["im3.png", "disp3.pgm"])
def test_corrupt_and_truncated_files_name_the_file(tmp_path, name):
    src = open(f"{MB}/tsukuba/{name}", "rb").read()
    (tmp_path / f"trunc_{name}").write_bytes(src[: len(src) // 2])
    (tmp_path / f"junk_{name}").write_bytes(b"not an image at all" * 10)
    (tmp_path / f"empty_{name}").write_bytes(b"")
    for prefix in ("trunc", "junk", "empty"):
        with pytest.raises(io.StereoFileError, match=f"{prefix}_{name}"):
            if name.endswith("pgm"):
                io.read_middlebury_scaled(tmp_path / f"{prefix}_{name}", 16)
            else:
                io.read_image(tmp_path / f"{prefix}_{name}")


def test_middlebury_scaled_bundled():
    d, v = io.read_middlebury_scaled(f"{MB}/tsukuba/disp3.pgm", 16)
    assert d.dtype == np.float32 and d.shape == (288, 384)
    assert d[v].min() == 5.0 and d.max() == 14.0 and (d[~v] == 0).all()


def test_middlebury2014_and_calib(tmp_path):
    gt = np.array([[1.5, np.inf], [3.0, 4.0]], np.float32)
    io.write_pfm(tmp_path / "disp0GT.pfm", gt)
    d, v = io.read_middlebury2014(tmp_path / "disp0GT.pfm")
    assert v.tolist() == [[True, False], [True, True]] and d[0, 1] == 0
    (tmp_path / "calib.txt").write_text(
        "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
        "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
        "doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\nisint=0\n"
        "vmin=31\nvmax=257\ndyavg=0.918\ndymax=1.516\n")
    c = io.read_calib(tmp_path / "calib.txt")
    assert c["cam0"].shape == (3, 3) and c["cam1"][0, 2] == pytest.approx(1307.839)
    assert c["ndisp"] == 280 and c["baseline"] == pytest.approx(193.001)
    (tmp_path / "bad.txt").write_text("cam0=[1 2 3]\n")
    with pytest.raises(io.StereoFileError, match=r"bad\.txt"):
        io.read_calib(tmp_path / "bad.txt")


def test_vkitti2_depth_to_disparity(tmp_path):
    depth_cm = np.array([[100, 0], [1000, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / "depth_00000.png"), depth_cm)
    d, v = io.read_vkitti2_depth_as_disparity(tmp_path / "depth_00000.png")
    assert v.tolist() == [[True, False], [True, True]]
    assert d[0, 0] == pytest.approx(725.0087 * 0.532725 / 1.0, rel=1e-6)
    assert d[1, 0] == pytest.approx(725.0087 * 0.532725 / 10.0, rel=1e-6)




@settings(max_examples=25, deadline=None)
@given(h=st.integers(1, 6), w=st.integers(1, 6), c=st.sampled_from([1, 3]),
       little=st.booleans(), seed=st.integers(0, 2**16))
def test_pfm_round_trip_property(tmp_path_factory, h, w, c, little, seed):
    a = np.random.default_rng(seed).normal(size=(h, w) if c == 1 else (h, w, 3)).astype(np.float32)
    p = tmp_path_factory.mktemp("pfm") / "x.pfm"
    io.write_pfm(p, a, little_endian=little)
    np.testing.assert_array_equal(io.read_pfm(p), a)


# --------------------------------------------------------------------------- damaged PFM files
@pytest.mark.parametrize("header, match", [
    (b"Pf\n100000 100000\n-1.0\n\x00\x00\x00\x00", r"huge\.pfm: truncated PFM data, expected 40000000000 bytes"),
    (b"Pf\n0 5\n-1.0\n", r"huge\.pfm: PFM header gives an empty image \(0x5\)"),
    (b"Pf\n-3 5\n-1.0\n", r"huge\.pfm: malformed PFM header, expected 'width height'"),
    (b"Pf\n3 5\nnan\n", r"huge\.pfm: PFM scale must be finite and non-zero"),
    (b"Pf\n3 5\n0\n", r"huge\.pfm: PFM scale must be finite and non-zero"),
    (b"Pf\n3 5\nabc\n", r"huge\.pfm: malformed PFM header, expected a scale"),
    (b"Pf\n3\n-1.0\n", r"huge\.pfm: malformed PFM header"),
    (b"", r"huge\.pfm: not a PFM file"),
    (b"\x89PNG\r\n\x1a\n", r"huge\.pfm: not a PFM file"),
])
def test_pfm_bad_headers_fail_without_allocating(tmp_path, header, match):
    p = tmp_path / "huge.pfm"
    p.write_bytes(header)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    try:  # a corrupt header must not make the reader allocate the size it claims
        resource.setrlimit(resource.RLIMIT_AS, (min(8 << 30, hard) if hard > 0 else 8 << 30, hard))
        with pytest.raises(io.StereoFileError, match=match):
            io.read_pfm(p)
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def test_pfm_flipped_bytes_in_data_are_returned_not_hidden(tmp_path):
    """PFM has no checksum: flipped data bytes give different floats (possibly NaN), and the
    datasets mark non-finite disparities invalid."""
    p = io.write_pfm(tmp_path / "d.pfm", np.ones((4, 5), np.float32))
    data = bytearray(p.read_bytes())
    data[-4:] = b"\xff\xff\xff\xff"  # a NaN pattern
    p.write_bytes(bytes(data))
    d = io.read_pfm(p)
    assert d.shape == (4, 5) and np.isnan(d).sum() == 1


def test_middlebury2014_colour_pfm_rejected(tmp_path):
    p = io.write_pfm(tmp_path / "disp0GT.pfm", np.ones((4, 5, 3), np.float32))
    with pytest.raises(io.StereoFileError, match=r"disp0GT\.pfm: expected a single-channel PFM"):
        io.read_middlebury2014(p)


def test_write_pfm_bad_array(tmp_path):
    with pytest.raises(ValueError, match=r"x\.pfm: PFM needs shape"):
        io.write_pfm(tmp_path / "x.pfm", np.ones((2, 3, 4), np.float32))
    with pytest.raises(FileNotFoundError, match="destination folder does not exist"):
        io.write_pfm(tmp_path / "nope" / "x.pfm", np.ones((2, 3), np.float32))


# --------------------------------------------------------------------------- damaged PNG / PGM / JPEG files, calibration files
def test_png_with_flipped_bytes_names_file(tmp_path):
    src = bytearray((MB / "tsukuba" / "im3.png").read_bytes())
    mid = len(src) // 2
    src[mid : mid + 64] = bytes(64)
    (tmp_path / "flip.png").write_bytes(bytes(src))
    with pytest.raises(io.StereoFileError, match=r"flip\.png: cannot decode image"):
        io.read_image(tmp_path / "flip.png")


def test_wrong_kinds_of_png(tmp_path):
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.full((4, 4, 3), 500, np.uint16))
    with pytest.raises(io.StereoFileError, match=r"rgb16\.png: expected a single-channel KITTI disparity PNG"):
        io.read_kitti_disparity(tmp_path / "rgb16.png")
    cv2.imwrite(str(tmp_path / "d16.pgm"), np.full((4, 4), 500, np.uint16))
    with pytest.raises(io.StereoFileError, match=r"d16\.pgm: expected a 8-bit Middlebury disparity"):
        io.read_middlebury_scaled(tmp_path / "d16.pgm", 4)
    with pytest.raises(io.StereoFileError, match=r"expected a file, found a directory"):
        io.read_image(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"gone\.png: file not found"):
        io.read_image(tmp_path / "gone.png")


def test_truncated_jpeg_and_16bit_vkitti(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    (tmp_path / "t.jpg").write_bytes(buf.tobytes()[:40])
    with pytest.raises(io.StereoFileError, match=r"t\.jpg"):
        io.read_image(tmp_path / "t.jpg")
    cv2.imwrite(str(tmp_path / "depth.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(io.StereoFileError, match=r"depth\.png.*16-bit"):
        io.read_vkitti2_depth(tmp_path / "depth.png")


def test_calib_binary_and_bad_values(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(io.StereoFileError, match=r"calib\.txt: expected a text calib\.txt file"):
        io.read_calib(p)
    p.write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\nwidth=abc\n")
    with pytest.raises(io.StereoFileError, match=r"calib\.txt:2"):
        io.read_calib(p)


def test_kitti_disparity_write_rejects_bad_values(tmp_path):
    with pytest.raises(ValueError, match=r"d\.png: disparity must have shape \(H, W\)"):
        io.write_kitti_disparity(tmp_path / "d.png", np.ones((2, 3, 3), np.float32))
    with pytest.raises(ValueError, match=r"valid shape"):
        io.write_kitti_disparity(tmp_path / "d.png", np.ones((2, 3), np.float32), np.ones((3, 2), bool))


# --------------------------------------------------------------------------- writers refuse values their format cannot hold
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


# --------------------------------------------------------------------------- decode errors and the decoded-size cap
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
