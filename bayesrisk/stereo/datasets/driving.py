"""Driving sequences: Virtual KITTI 2 (depth converted to disparity) and DrivingStereo."""
from __future__ import annotations

from .. import io
from .base import StereoDataset, _check_root, _layout_error, _listing, _Record

__all__ = ["VirtualKITTI2", "DrivingStereo"]


class VirtualKITTI2(StereoDataset):
    """Virtual KITTI 2 (rgb + depth archives extracted into the same root).

    Layout::

        <root>/SceneNN/<variation>/frames/rgb/Camera_0/rgb_NNNNN.jpg     (left)
        <root>/SceneNN/<variation>/frames/rgb/Camera_1/rgb_NNNNN.jpg     (right)
        <root>/SceneNN/<variation>/frames/depth/Camera_0/depth_NNNNN.png (uint16, cm)

    Disparity = 725.0087 * 0.532725 / depth_m (:func:`io.read_vkitti2_depth_as_disparity`).

    Parameters
    ----------
    root : str or Path
    scenes : sequence of str, optional
        E.g. ``["Scene01", "Scene20"]``; default all ``Scene*`` folders.
    variations : sequence of str, optional
        E.g. ``["clone", "rain"]``; default all.
    file_list, max_disp, subset, seed, crop_size, downscale, augment, transform
        See :class:`StereoDataset`.
    """

    dataset_name = "VirtualKITTI2"

    def __init__(self, root, *, scenes=None, variations=None, file_list=None, max_disp=192,
                 subset=None, seed=0, crop_size=None, downscale=None, augment=None,
                 transform=None):
        expected = ("<root>/SceneNN/<variation>/frames/rgb/Camera_0|Camera_1/rgb_NNNNN.jpg and "
                    "<root>/SceneNN/<variation>/frames/depth/Camera_0/depth_NNNNN.png")
        example = f"{root}/Scene01/clone/frames/rgb/Camera_0/rgb_00000.jpg"
        root = _check_root(self.dataset_name, root, expected, example)
        scene_dirs = sorted(p for p in root.glob("Scene*") if p.is_dir())
        if scenes is not None:
            scene_dirs = [root / s for s in scenes]
        if not scene_dirs:
            raise _layout_error(self.dataset_name, root, expected, example,
                                f"no Scene* folders; root holds {_listing(root)}")
        records = []
        for sd in scene_dirs:
            if not sd.is_dir():
                raise _layout_error(self.dataset_name, root, expected, example, f"{sd} missing")
            var_dirs = sorted(p for p in sd.iterdir() if p.is_dir())
            if variations is not None:
                var_dirs = [sd / v for v in variations]
            for vd in var_dirs:
                rgb0 = vd / "frames" / "rgb" / "Camera_0"
                if not rgb0.is_dir():
                    raise _layout_error(self.dataset_name, root, expected, example,
                                        f"{rgb0} missing")
                for left in sorted(rgb0.glob("rgb_*.jpg")) + sorted(rgb0.glob("rgb_*.png")):
                    frame = left.stem.split("_", 1)[1]
                    right = vd / "frames" / "rgb" / "Camera_1" / left.name
                    depth = vd / "frames" / "depth" / "Camera_0" / f"depth_{frame}.png"
                    for f in (right, depth):
                        if not f.is_file():
                            raise _layout_error(self.dataset_name, root, expected, example,
                                                f"{f} missing for {left}")
                    records.append(_Record(f"{sd.name}/{vd.name}/{frame}", left, right, depth,
                                           io.read_vkitti2_depth_as_disparity))
        if not records:
            raise _layout_error(self.dataset_name, root, expected, example, "no rgb_*.jpg frames")
        self._init_listed(root, records, file_list, io.read_vkitti2_depth_as_disparity,
                          max_disp=max_disp, subset=subset, seed=seed, crop_size=crop_size,
                          downscale=downscale, augment=augment, transform=transform)


class DrivingStereo(StereoDataset):
    """DrivingStereo (sequence folders, uint16 disparity PNG / 256).

    Layout (``<split>`` = ``train`` or ``test``)::

        <root>/<split>-left-image/<sequence>/<frame>.jpg
        <root>/<split>-right-image/<sequence>/<frame>.jpg
        <root>/<split>-disparity-map/<sequence>/<frame>.png

    Parameters
    ----------
    root : str or Path
    split : {"train", "test"}, default "train"
    file_list, max_disp, subset, seed, crop_size, downscale, augment, transform
        See :class:`StereoDataset`.
    """

    dataset_name = "DrivingStereo"

    def __init__(self, root, split="train", *, file_list=None, max_disp=192, subset=None,
                 seed=0, crop_size=None, downscale=None, augment=None, transform=None):
        if split not in ("train", "test"):
            raise ValueError(f"DrivingStereo: split must be 'train' or 'test', got {split!r}")
        dirs = [f"{split}-left-image", f"{split}-right-image", f"{split}-disparity-map"]
        expected = ", ".join(f"<root>/{d}/<sequence>/<frame>.{'png' if 'disp' in d else 'jpg'}"
                             for d in dirs)
        example = f"{root}/{dirs[0]}/2018-07-09-16-11-56/2018-07-09-16-11-56_2018-07-09-16-11-56-502.jpg"
        root = _check_root(self.dataset_name, root, expected, example)
        for d in dirs:
            if not (root / d).is_dir():
                raise _layout_error(self.dataset_name, root, expected, example,
                                    f"missing folder {root / d}; root holds {_listing(root)}")
        records = []
        lefts = sorted(list((root / dirs[0]).glob("*/*.jpg")) + list((root / dirs[0]).glob("*/*.png")))
        for left in lefts:
            rel = left.relative_to(root / dirs[0])
            right = root / dirs[1] / rel
            disp = (root / dirs[2] / rel).with_suffix(".png")
            for f in (right, disp):
                if not f.is_file():
                    raise _layout_error(self.dataset_name, root, expected, example,
                                        f"{f} missing for {left}")
            records.append(_Record(rel.with_suffix("").as_posix(), left, right, disp,
                                   io.read_drivingstereo_disparity))
        if not records:
            raise _layout_error(self.dataset_name, root, expected, example,
                                f"no <sequence>/*.jpg in {root / dirs[0]}")
        self.split = split
        self._init_listed(root, records, file_list, io.read_drivingstereo_disparity,
                          max_disp=max_disp, subset=subset, seed=seed, crop_size=crop_size,
                          downscale=downscale, augment=augment, transform=transform)
