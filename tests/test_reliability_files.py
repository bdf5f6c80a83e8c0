"""Damaged and unexpected files: every reader names the file and says what it expected.

Extends tests/test_stereo_io.py and tests/test_stereo_datasets.py (which already cover
round trips, truncated/junk/empty PNG and PGM, 8- vs 16-bit PNG and a corrupt KITTI GT).
"""
import os
import resource
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bayesrisk.stereo import datasets as sd
from bayesrisk.stereo import io

MB = Path(io.__file__).parent / "data" / "middlebury"


# --------------------------------------------------------------------------- PFM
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


# --------------------------------------------------------------------------- PNG / PGM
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


# --------------------------------------------------------------------------- dataset roots
H, W = 12, 20


def _kitti_tree(root, n=2, value=256 * 5):
    for i in range(n):
        for d in ("image_2", "image_3"):
            p = root / "training" / d / f"{i:06d}_10.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), np.random.default_rng(i).integers(0, 256, (H, W, 3), dtype=np.uint8))
        p = root / "training" / "disp_occ_0" / f"{i:06d}_10.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.full((H, W), value, np.uint16))


def test_kitti_missing_right_image_named(tmp_path):
    _kitti_tree(tmp_path)
    os.remove(tmp_path / "training" / "image_3" / "000001_10.png")
    with pytest.raises(sd.DatasetLayoutError, match=r"right image .*image_3/000001_10\.png missing"):
        sd.KITTI2015(tmp_path)


def test_kitti_missing_ground_truth_named(tmp_path):
    _kitti_tree(tmp_path)
    os.remove(tmp_path / "training" / "disp_occ_0" / "000001_10.png")
    try:
        ds = sd.KITTI2015(tmp_path)
    except sd.DatasetLayoutError as err:
        assert "disp_occ_0" in str(err) and "000001_10" in str(err)
    else:  # documented alternative: pairs without GT are skipped; the other one stays usable
        assert len(ds) == 1 and ds.names == ["000000_10"]


def test_kitti_file_deleted_after_listing_named(tmp_path):
    _kitti_tree(tmp_path)
    ds = sd.KITTI2015(tmp_path)
    os.remove(tmp_path / "training" / "image_3" / "000001_10.png")
    with pytest.raises(FileNotFoundError, match=r"image_3/000001_10\.png"):
        ds[1]


def test_kitti_left_right_size_mismatch_named(tmp_path):
    _kitti_tree(tmp_path)
    cv2.imwrite(str(tmp_path / "training" / "image_3" / "000000_10.png"), np.zeros((H - 2, W, 3), np.uint8))
    with pytest.raises((ValueError, io.StereoFileError), match=r"000000_10.*(size|shape)"):
        sd.KITTI2015(tmp_path)[0]


def test_kitti_gt_size_mismatch_named(tmp_path):
    _kitti_tree(tmp_path)
    cv2.imwrite(str(tmp_path / "training" / "disp_occ_0" / "000000_10.png"), np.zeros((H, W - 4), np.uint16))
    with pytest.raises((ValueError, io.StereoFileError), match=r"000000_10.*(size|shape)"):
        sd.KITTI2015(tmp_path)[0]


def test_kitti_gray_right_is_expanded(tmp_path):
    """Documented: gray images are read as three equal channels, so a gray view still loads."""
    _kitti_tree(tmp_path)
    cv2.imwrite(str(tmp_path / "training" / "image_3" / "000000_10.png"), np.zeros((H, W), np.uint8))
    s = sd.KITTI2015(tmp_path)[0]
    assert s["right"].shape == s["left"].shape == (3, H, W)


def test_sceneflow_nonfinite_and_negative_gt_are_invalid(tmp_path):
    """Non-finite or negative disparities in a dataset never reach training as valid pixels."""
    ft = tmp_path / "FlyingThings3D"
    for side in ("left", "right"):
        p = ft / "frames_finalpass" / "TRAIN" / "A" / "0000" / side / "0000.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.zeros((H, W, 3), np.uint8))
    d = np.full((H, W), 5.0, np.float32)
    d[0, 0], d[0, 1], d[0, 2], d[0, 3] = np.nan, np.inf, -3.0, 40.0
    p = ft / "disparity" / "TRAIN" / "A" / "0000" / "left" / "0000.pfm"
    p.parent.mkdir(parents=True)
    io.write_pfm(p, d)
    s = sd.SceneFlow(tmp_path, max_disp=32)[0]
    v, disp = s["valid"], s["disparity"]
    assert not v[0, :4].any() and v[1:].all() and v[0, 4:].all()
    assert torch.isfinite(disp).all() and (disp[0, :3] == 0).all()
    assert disp[0, 3] == 40  # known but >= max_disp: kept, marked invalid


def test_middlebury_missing_files_named(tmp_path):
    scene = tmp_path / "trainingQ" / "Adirondack"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "im0.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises((sd.DatasetLayoutError, FileNotFoundError), match=r"im1\.png"):
        sd.make_dataset("middlebury", tmp_path)[0]


def test_unknown_dataset_and_missing_root(tmp_path):
    with pytest.raises(ValueError, match=r"unknown dataset 'kitty'"):
        sd.make_dataset("kitty", tmp_path)
    with pytest.raises(sd.DatasetLayoutError, match=r"does not exist"):
        sd.make_dataset("sceneflow", tmp_path / "nowhere")


# --------------------------------------------------------------------------- CLI predict over a folder
@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=20,
                                     verbose=0).fit(ds)
    return pipe.save(tmp_path_factory.mktemp("model") / "model.bayesrisk")


def test_cli_predict_folder_goes_on_after_a_corrupt_pair(tmp_path, saved_model, capsys):
    from bayesrisk.stereo.cli import main

    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir()
    right.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png", "c.png"):
        for d in (left, right):
            cv2.imwrite(str(d / name), rng.integers(0, 256, (32, 48, 3), dtype=np.uint8))
    (right / "b.png").write_bytes((right / "b.png").read_bytes()[:60])  # corrupt right view of b
    cv2.imwrite(str(left / "d.png"), rng.integers(0, 256, (32, 48, 3), dtype=np.uint8))  # no right view
    out = tmp_path / "out"
    rc = main(["predict", str(saved_model), str(left), str(right), "--out", str(out), "--formats", "npy"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "FAIL b.png" in err and "b.png" in err.split("FAIL b.png", 1)[1].splitlines()[0]
    assert "FAIL d.png" in err and "not found" in err
    for stem in ("a", "c"):
        d = np.load(out / f"{stem}_disparity.npy")
        assert d.shape == (32, 48) and np.isfinite(d).all()
    assert not list(out.glob("b_*")) and not list(out.glob("d_*"))
    # rerun without --overwrite: existing outputs are not replaced silently
    rc2 = main(["predict", str(saved_model), str(left / "a.png"), str(right / "a.png"), "--out", str(out),
                "--formats", "npy"])
    assert rc2 == 1 and "exists" in capsys.readouterr().err


def test_cli_errors_exit_2(tmp_path, saved_model, capsys):
    from bayesrisk.stereo.cli import main

    assert main(["predict", str(tmp_path / "none.bayesrisk"), "a", "b", "--out", str(tmp_path)]) == 2
    assert "none.bayesrisk" in capsys.readouterr().err
    assert main(["evaluate", str(saved_model), "--dataset", "kitti2015", "--root", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["predict", str(saved_model), "a", "b", "--formats", "tiff"])


def test_dataset_without_root_shows_no_none_path():
    with pytest.raises(sd.DatasetLayoutError) as err:
        sd.make_dataset("kitti2015", None)
    assert "None/" not in str(err.value) and "<root>/" in str(err.value) and "no root given" in str(err.value)
