"""Datasets on tiny fake trees in the official layouts, errors, and the bundled scenes."""
import json
import os

import cv2
import numpy as np
import pytest
import torch

from bayesrisk.stereo import datasets as sd
from bayesrisk.stereo import io
from bayesrisk.stereo.transforms import (
    PhotometricAugment,
    downscale_sample,
    pad_sample,
    pad_to_multiple,
    random_crop,
    unpad,
)

H, W = 12, 20


def _img(path, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)


def _u16(path, value):
    path.parent.mkdir(parents=True, exist_ok=True)
    a = np.full((H, W), value, np.uint16)
    a[0, 0] = 0
    assert cv2.imwrite(str(path), a)


def _pfm(path, value):
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_pfm(path, np.full((H, W), value, np.float32))


def check_sample(s, max_disp, gt=True):
    assert s["left"].dtype == torch.float32 and s["left"].shape[0] == 3
    assert s["right"].shape == s["left"].shape
    assert 0 <= s["left"].min() and s["left"].max() <= 1
    assert isinstance(s["name"], str)
    if gt:
        d, v = s["disparity"], s["valid"]
        assert d.dtype == torch.float32 and v.dtype == torch.bool
        assert d.shape == v.shape == s["left"].shape[1:]
        assert ((d[v] > 0) & (d[v] < max_disp)).all()
    else:
        assert "disparity" not in s and "valid" not in s


@pytest.mark.parametrize("cls,dirs", [
    (sd.KITTI2012, ("colored_0", "colored_1", "disp_occ")),
    (sd.KITTI2015, ("image_2", "image_3", "disp_occ_0")),
])
def test_kitti(tmp_path, cls, dirs):
    for i in range(3):
        for j, d in enumerate(dirs[:2]):
            _img(tmp_path / "training" / d / f"{i:06d}_10.png", 10 * i + j)
            _img(tmp_path / "training" / d / f"{i:06d}_11.png", 10 * i + j)  # no GT: ignored
            _img(tmp_path / "testing" / d / f"{i:06d}_10.png", 10 * i + j)
        _u16(tmp_path / "training" / dirs[2] / f"{i:06d}_10.png", 256 * (5 + 10 * i))
    ds = cls(tmp_path, max_disp=20)
    assert len(ds) == 3 and ds.names == ["000000_10", "000001_10", "000002_10"]
    s = ds[1]
    check_sample(s, 20)
    assert s["disparity"][1, 1] == 15 and not s["valid"][0, 0] and s["disparity"][0, 0] == 0
    assert not ds[2]["valid"].any() and ds[2]["disparity"][1, 1] == 25  # >= max_disp: invalid
    check_sample(cls(tmp_path, split="test")[0], 192, gt=False)
    # file lists: names, or GwcNet-style text file
    assert cls(tmp_path, file_list=["000002_10"]).names == ["000002_10"]
    lst = tmp_path / "list.txt"
    lst.write_text(f"training/{dirs[0]}/000001_10.png training/{dirs[1]}/000001_10.png "
                   f"training/{dirs[2]}/000001_10.png\n")
    ds2 = cls(tmp_path, file_list=lst)
    assert len(ds2) == 1 and ds2[0]["disparity"][1, 1] == 15
    # subset + crop
    ds3 = cls(tmp_path, subset=2, seed=3, crop_size=(8, 8))
    assert len(ds3) == 2 and ds3[0]["left"].shape == (3, 8, 8)
    assert torch.equal(ds3[0]["left"], ds3[0]["left"])


def test_kitti_malformed_root(tmp_path):
    with pytest.raises(sd.DatasetLayoutError, match=r"does not exist.*|Expected.*colored_0"):
        sd.KITTI2012(tmp_path / "nope")
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(sd.DatasetLayoutError) as err:
        sd.KITTI2015(tmp_path)
    msg = str(err.value)
    assert "image_3" in msg and "Example path" in msg and "000000_10.png" in msg


def test_sceneflow(tmp_path):
    ft = tmp_path / "FlyingThings3D"
    for split, n in (("TRAIN", 2), ("TEST", 1)):
        for i in range(n):
            for side in ("left", "right"):
                _img(ft / "frames_finalpass" / split / "A" / "0000" / side / f"{i:04d}.png", i)
            _pfm(ft / "disparity" / split / "A" / "0000" / "left" / f"{i:04d}.pfm", 3.5)
    mk = tmp_path / "Monkaa"
    for side in ("left", "right"):
        _img(mk / "frames_finalpass" / "treeflight_x2" / side / "0000.png", 7)
    _pfm(mk / "disparity" / "treeflight_x2" / "left" / "0000.pfm", 2.0)
    ds = sd.SceneFlow(tmp_path, max_disp=48)
    assert len(ds) == 3
    assert "FlyingThings3D/TRAIN/A/0000/0000" in ds.names and "Monkaa/treeflight_x2/0000" in ds.names
    check_sample(ds[0], 48)
    assert float(ds[0]["disparity"][3, 3]) == 3.5
    assert len(sd.SceneFlow(tmp_path, split="test")) == 1
    with pytest.raises(sd.DatasetLayoutError, match="frames_cleanpass"):
        sd.SceneFlow(tmp_path, pass_="clean")


def test_vkitti2(tmp_path):
    base = tmp_path / "Scene01" / "clone" / "frames"
    for i in range(2):
        _img(base / "rgb" / "Camera_0" / f"rgb_{i:05d}.jpg", i)
        _img(base / "rgb" / "Camera_1" / f"rgb_{i:05d}.jpg", i + 1)
        _u16(base / "depth" / "Camera_0" / f"depth_{i:05d}.png", 1000)  # 10 m
    ds = sd.make_dataset("vkitti2", tmp_path, max_disp=64)
    assert ds.names == ["Scene01/clone/00000", "Scene01/clone/00001"]
    s = ds[0]
    check_sample(s, 64)
    assert float(s["disparity"][2, 2]) == pytest.approx(725.0087 * 0.532725 / 10, rel=1e-5)


def test_drivingstereo(tmp_path):
    seq = "2018-07-09-16-11-56"
    for i in range(2):
        f = f"{seq}_{seq}-{i:03d}"
        _img(tmp_path / "train-left-image" / seq / f"{f}.jpg", i)
        _img(tmp_path / "train-right-image" / seq / f"{f}.jpg", i)
        _u16(tmp_path / "train-disparity-map" / seq / f"{f}.png", 256 * 9)
    ds = sd.make_dataset("drivingstereo", tmp_path, max_disp=48, downscale=2)
    s = ds[0]
    check_sample(s, 48)
    assert s["left"].shape == (3, H // 2, W // 2) and float(s["disparity"][3, 3]) == 4.5
    with pytest.raises(sd.DatasetLayoutError, match="test-left-image"):
        sd.DrivingStereo(tmp_path, split="test")


def test_middlebury_2014(tmp_path):
    for scene in ("Adirondack", "Piano"):
        d = tmp_path / "trainingQ" / scene
        _img(d / "im0.png", 1)
        _img(d / "im1.png", 2)
        gt = np.full((H, W), 7.25, np.float32)
        gt[0, :] = np.inf
        io.write_pfm(d / "disp0GT.pfm", gt)
        (d / "calib.txt").write_text("cam0=[10 0 5; 0 10 6; 0 0 1]\ncam1=[10 0 5; 0 10 6; 0 0 1]\n"
                                     "doffs=0\nbaseline=100\nwidth=20\nheight=12\nndisp=32\n")
    ds = sd.make_dataset("middlebury", tmp_path, max_disp=32)
    assert ds.names == ["trainingQ/Adirondack", "trainingQ/Piano"]
    s = ds[0]
    check_sample(s, 32)
    assert not s["valid"][0].any() and s["valid"][1:].all()
    assert ds.calib["trainingQ/Piano"]["ndisp"] == 32


def test_middlebury_scaled_needs_scale(tmp_path):
    d = tmp_path / "teddy"
    _img(d / "im2.png", 1)
    _img(d / "im6.png", 2)
    cv2.imwrite(str(d / "disp2.png"), np.full((H, W), 40, np.uint8))
    with pytest.raises(sd.DatasetLayoutError, match="scale="):
        sd.Middlebury(tmp_path)
    s = sd.Middlebury(tmp_path, scale=4)[0]
    assert float(s["disparity"][0, 0]) == 10.0


def test_factory_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset"):
        sd.make_dataset("kitti2042", tmp_path)
    with pytest.raises(sd.DatasetLayoutError, match="Example path"):
        sd.make_dataset("sceneflow", tmp_path / "missing")


def test_corrupt_file_in_dataset_names_it(tmp_path):
    for d in ("image_2", "image_3"):
        _img(tmp_path / "training" / d / "000000_10.png", 0)
    (tmp_path / "training" / "disp_occ_0").mkdir()
    (tmp_path / "training" / "disp_occ_0" / "000000_10.png").write_bytes(b"\x89PNG\r\n\x1a\nxx")
    ds = sd.KITTI2015(tmp_path)
    with pytest.raises(io.StereoFileError, match="disp_occ_0/000000_10.png"):
        ds[0]


# ------------------------------------------------------------------ bundled scenes
def _warp_error(s):
    """Mean |L - R(x - d)| over valid pixels, and the same at zero disparity (gray levels)."""
    left = s["left"].mean(0).numpy() * 255
    right = s["right"].mean(0).numpy() * 255
    d, v = s["disparity"].numpy(), s["valid"].numpy()
    h, w = d.shape
    mx = (np.arange(w, dtype=np.float32)[None] - d).astype(np.float32)
    my = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    warped = cv2.remap(right, mx, my, cv2.INTER_LINEAR)
    inside = v & (mx >= 0)
    return np.abs(left - warped)[inside].mean(), np.abs(left - right)[v].mean()


@pytest.mark.parametrize("which", ["default", "calibration"])
def test_bundled_middlebury_all_scenes(which):
    if which == "default":
        ds = sd.make_dataset("bundled", max_disp=256)
        assert ds.names == list(sd.BUNDLED_SCENES)
    else:
        ds = sd.BundledMiddlebury(sd.BUNDLED_CALIBRATION_SCENES, max_disp=256)
        assert ds.names == list(sd.BUNDLED_CALIBRATION_SCENES)
        assert not set(sd.BUNDLED_CALIBRATION_SCENES) & set(sd.BUNDLED_SCENES)
    for i, name in enumerate(ds.names):
        s = ds[i]
        info = sd.BundledMiddlebury.scene_info(name)
        stats = info["gt_stats"][info["gt"]["left"]]
        check_sample(s, 256)
        assert list(s["disparity"].shape) == stats["shape_hw"]
        assert abs(s["valid"].float().mean().item() - stats["valid_fraction"]) <= 0.005, name
        assert float(s["disparity"].max()) == stats["max_px"]
        err, err0 = _warp_error(s)
        assert err < 0.5 * err0 and err < 15, (name, err, err0)


def test_bundled_files_are_package_data():
    root = sd.BUNDLED_MIDDLEBURY_DIR
    assert (root / "README.md").is_file()
    files = sorted(p.relative_to(root.parent.parent).as_posix() for p in root.glob("*/*"))
    assert len(files) == 53 and all(p.startswith("data/middlebury/") for p in files)
    for scene in sd.BUNDLED_SCENES + sd.BUNDLED_CALIBRATION_SCENES:
        json.loads((root / scene / "scene.json").read_text())


def test_bundled_scene_selection_and_max_disp():
    ds = sd.BundledMiddlebury(scenes=["tsukuba"], max_disp=10)
    s = ds[0]
    assert (s["disparity"][s["valid"]] < 10).all() and (s["disparity"] >= 10).any()
    with pytest.raises(KeyError, match="available"):
        sd.BundledMiddlebury(scenes=["nope"])


# ------------------------------------------------------------------ transforms
def test_transforms_contract():
    ds = sd.BundledMiddlebury(scenes=["venus"], crop_size=(64, 96), augment=True, seed=1)
    a, b = ds[0], ds[0]
    assert a["left"].shape == (3, 64, 96) and torch.equal(a["left"], b["left"])
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["left"], a["left"])
    full = sd.BundledMiddlebury(scenes=["venus"])[0]
    padded, pad = pad_sample(full, 32)
    assert padded["left"].shape[1] % 32 == 0 and padded["left"].shape[2] % 32 == 0
    h = full["left"].shape[1]
    assert pad[0] > 0 and not padded["valid"][h:].any() and (padded["disparity"][h:] == 0).all()  # bottom
    assert torch.equal(unpad(padded["left"], pad), full["left"])
    z, _ = pad_to_multiple(full["left"], 32, mode="zero")
    assert z[:, h:].abs().sum() == 0 and torch.equal(z[:, :h, : full["left"].shape[2]], full["left"])
    small = downscale_sample(full, 2)
    v = small["valid"]
    assert small["left"].shape == (3, 192, 217) or small["left"].shape == (3, 192, 218)
    assert abs(small["disparity"][v].mean() - full["disparity"][full["valid"]].mean() / 2) < 0.2
    aug = PhotometricAugment()(full, np.random.default_rng(0))
    assert not torch.equal(aug["left"], full["left"]) and torch.equal(aug["disparity"], full["disparity"])
    c = random_crop(full, (400, 500), np.random.default_rng(0))  # larger than the image: padded
    assert c["left"].shape == (3, 400, 500) and not c["valid"][-17:].any()


# --------------------------------------------------------------------------- dataset roots with missing, deleted or mismatched files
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
