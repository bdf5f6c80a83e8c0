"""Round trips and error messages of bayesrisk.stereo.io."""
import cv2
import numpy as np
import pytest

from bayesrisk.stereo import io

MB = io.__file__.rsplit("/", 1)[0] + "/data/middlebury"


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


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None)
@given(h=st.integers(1, 6), w=st.integers(1, 6), c=st.sampled_from([1, 3]),
       little=st.booleans(), seed=st.integers(0, 2**16))
def test_pfm_round_trip_property(tmp_path_factory, h, w, c, little, seed):
    a = np.random.default_rng(seed).normal(size=(h, w) if c == 1 else (h, w, 3)).astype(np.float32)
    p = tmp_path_factory.mktemp("pfm") / "x.pfm"
    io.write_pfm(p, a, little_endian=little)
    np.testing.assert_array_equal(io.read_pfm(p), a)
