"""Torch datasets for stereo benchmarks and the bundled Middlebury scenes.

Every dataset yields samples that follow the stereo sample contract of
``docs/architecture.md``::

    {"left": float32 (3, H, W) in [0, 1], "right": float32 (3, H, W) in [0, 1],
     "disparity": float32 (H, W) px, 0 where unknown,
     "valid": bool (H, W), finite & 0 < d < max_disp,
     "name": str}

Splits without ground truth omit ``disparity``/``valid``. Pixels whose disparity is known
but ``>= max_disp`` keep their value and have ``valid = False``.

Per item, in order: read -> ``downscale`` -> ``max_disp`` validity -> random crop
(``crop_size``) -> photometric ``augment`` -> user ``transform``. Randomness is a pure
function of ``(seed, epoch, index)`` (call :meth:`StereoDataset.set_epoch` to draw new crops
each epoch), so items are reproducible and safe with DataLoader workers.

The expected folder layout of each dataset is in ``docs/datasets.md`` and in the error raised
when a root does not match it. This module never imports the model.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from . import io
from .transforms import PhotometricAugment, downscale_sample, random_crop

__all__ = [
    "StereoDataset",
    "DatasetLayoutError",
    "KITTI2012",
    "KITTI2015",
    "SceneFlow",
    "VirtualKITTI2",
    "DrivingStereo",
    "Middlebury",
    "BundledMiddlebury",
    "RealScenes",
    "BUNDLED_MIDDLEBURY_DIR",
    "BUNDLED_SCENES",
    "bundled_left_images",
    "make_dataset",
]

#: Folder of the seven bundled real Middlebury scenes (terms and citations in its README.md).
BUNDLED_MIDDLEBURY_DIR = Path(__file__).resolve().parent / "data" / "middlebury"
#: Names of the bundled scenes.
BUNDLED_SCENES = ("Cloth3", "Reindeer", "Wood2", "cones", "teddy", "tsukuba", "venus")


class DatasetLayoutError(FileNotFoundError):
    """A dataset root is missing or does not have the expected layout."""


@dataclass(frozen=True)
class _Record:
    name: str
    left: Path
    right: Path
    disparity: Path | None
    read_disparity: Callable | None  # path -> (disparity float32 (H, W), valid bool (H, W))


def _layout_error(dataset: str, root, expected: str, example: str, found: str = "") -> DatasetLayoutError:
    msg = (f"{dataset}: root {str(root)!r} does not have the expected layout.\n"
           f"Expected: {expected}\nExample path: {example}")
    if found:
        msg += f"\nFound: {found}"
    return DatasetLayoutError(msg)


def _check_root(dataset: str, root, expected: str, example: str) -> Path:
    if root is None:  # the example was formatted with root=None: show a placeholder instead
        raise _layout_error(dataset, root, expected, example.replace("None/", "<root>/", 1),
                            "no root given: pass the folder of the dataset")
    root = Path(root).expanduser()
    if not root.is_dir():
        raise _layout_error(dataset, root, expected, example, "the root folder does not exist")
    return root


def _listing(path: Path, limit: int = 8) -> str:
    try:
        names = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    except OSError:
        return "(unreadable)"
    more = f", ... ({len(names)} entries)" if len(names) > limit else ""
    return "[" + ", ".join(names[:limit]) + more + "]" if names else "(empty folder)"


class StereoDataset(Dataset):
    """Base class: a list of (left, right, disparity) files plus the shared item pipeline.

    Parameters
    ----------
    records : list of _Record
        Built by the subclasses.
    max_disp : float, default 192
        Disparity range of the model, px (after ``downscale``); ``valid`` requires
        ``0 < d < max_disp``.
    subset : int, optional
        Keep a seeded random subset of this many pairs (the paper trains on 2000 random
        pairs); ``None`` keeps all.
    seed : int, default 0
        Seed of the subset and of the per-item randomness.
    crop_size : tuple of int, optional
        (h, w) random training crop, px; ``None`` (evaluation) returns full images.
    downscale : float, optional
        Shrink images by this factor (area); disparities are divided by it.
    augment : PhotometricAugment or bool, optional
        Photometric augmentation (independent per view); ``True`` uses the defaults.
    transform : callable, optional
        ``transform(sample) -> sample`` applied last.
    """

    dataset_name = "stereo"

    def __init__(self, records, *, max_disp=192, subset=None, seed=0, crop_size=None,
                 downscale=None, augment=None, transform=None):
        records = list(records)
        if not records:
            raise DatasetLayoutError(f"{self.dataset_name}: no stereo pairs found")
        if max_disp is None or not max_disp > 0:
            raise ValueError(f"max_disp must be > 0, got {max_disp}")
        if subset is not None:
            subset = int(subset)
            if not 0 < subset <= len(records):
                raise ValueError(
                    f"{self.dataset_name}: subset must be between 1 and the {len(records)} pairs "
                    f"found, got subset={subset}"
                )
            keep = np.random.default_rng(seed).choice(len(records), size=subset, replace=False)
            records = [records[i] for i in sorted(keep)]
        if crop_size is not None:
            crop_size = (int(crop_size[0]), int(crop_size[1]))
        if augment is True:
            augment = PhotometricAugment()
        self.records = records
        self.max_disp = float(max_disp)
        self.subset = subset
        self.seed = int(seed)
        self.crop_size = crop_size
        self.downscale = downscale
        self.augment = augment or None
        self.transform = transform
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.records)

    @property
    def names(self) -> list[str]:
        """Names of the items, in order."""
        return [r.name for r in self.records]

    @property
    def has_ground_truth(self) -> bool:
        """True when the items carry ``disparity``/``valid``."""
        return all(r.disparity is not None for r in self.records)

    def set_epoch(self, epoch: int) -> None:
        """Change the per-item randomness (crops, augmentation) for a new epoch."""
        self.epoch = int(epoch)

    def _load(self, rec: _Record) -> dict:
        left = io.read_image(rec.left)
        right = io.read_image(rec.right)
        if left.shape != right.shape:
            raise io.StereoFileError(
                f"{rec.right}: right image shape {right.shape} differs from the left image "
                f"{rec.left} shape {left.shape}"
            )
        sample = {
            "left": torch.from_numpy(left).permute(2, 0, 1).float().div_(255.0),
            "right": torch.from_numpy(right).permute(2, 0, 1).float().div_(255.0),
        }
        if rec.disparity is not None:
            disp, valid = rec.read_disparity(rec.disparity)
            if disp.shape != left.shape[:2]:
                raise io.StereoFileError(
                    f"{rec.disparity}: disparity shape {disp.shape} differs from the image "
                    f"{rec.left} shape {left.shape[:2]}"
                )
            valid = valid & np.isfinite(disp) & (disp > 0)
            disp = np.where(valid, disp, 0).astype(np.float32)
            sample["disparity"] = torch.from_numpy(disp)
            sample["valid"] = torch.from_numpy(valid)
        return sample

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        index = index % len(self)
        rec = self.records[index]
        sample = self._load(rec)
        if self.downscale not in (None, 1):
            sample = downscale_sample(sample, self.downscale)
        if "disparity" in sample:
            d = sample["disparity"]
            sample["valid"] = sample["valid"] & (d > 0) & (d < self.max_disp)
        rng = np.random.default_rng([self.seed, self.epoch, index])
        if self.crop_size is not None:
            sample = random_crop(sample, self.crop_size, rng)
        if self.augment is not None:
            sample = self.augment(sample, rng)
        for key in ("left", "right", "disparity"):
            if key in sample:
                sample[key] = sample[key].contiguous()
        sample["name"] = rec.name
        if self.transform is not None:
            sample = self.transform(sample)
        return sample

    def __repr__(self):
        return (f"{type(self).__name__}(n={len(self)}, max_disp={self.max_disp:g}, "
                f"crop_size={self.crop_size}, downscale={self.downscale})")

    # ------------------------------------------------------------------ file lists
    def _init_listed(self, root, records, file_list, read_disparity, **params):
        """The end of a file-backed dataset's ``__init__``: ``file_list`` applied to the
        ``records`` found under ``root`` (:meth:`_apply_file_list`), ``root`` kept as
        :attr:`root`, then the shared item pipeline (``params``: ``max_disp``, ``subset``,
        ``seed``, ``crop_size``, ``downscale``, ``augment``, ``transform``)."""
        records = self._apply_file_list(self.dataset_name, root, records, file_list, read_disparity)
        self.root = root
        StereoDataset.__init__(self, records, **params)

    @staticmethod
    def _apply_file_list(dataset, root, records, file_list, read_disparity):
        """Restrict/define records from ``file_list``.

        ``file_list`` is either a text file (GwcNet style: each line ``left right [disp]``,
        paths relative to ``root``) or a sequence of item names to keep.
        """
        if file_list is None:
            return records
        if isinstance(file_list, (str, Path)):
            path = Path(file_list)
            if not path.is_file():
                raise FileNotFoundError(f"{dataset}: file_list {str(path)!r} is not a file "
                                        "(pass a list of item names to select by name)")
            out = []
            for lineno, line in enumerate(path.read_text().splitlines(), 1):
                parts = line.split()
                if not parts:
                    continue
                if len(parts) not in (2, 3):
                    raise ValueError(f"{path}:{lineno}: expected 'left right [disparity]', got {line!r}")
                if len(parts) == 3 and read_disparity is None:
                    raise ValueError(f"{path}:{lineno}: {dataset} file lists cannot name "
                                     "disparity files; select items by name instead")
                files = [root / p for p in parts]
                for f in files:
                    if not f.is_file():
                        raise FileNotFoundError(f"{path}:{lineno}: listed file {f} not found")
                name = Path(parts[0]).with_suffix("").as_posix()
                out.append(_Record(name, files[0], files[1], files[2] if len(files) == 3 else None,
                                   read_disparity if len(files) == 3 else None))
            if not out:
                raise ValueError(f"{path}: file list is empty")
            return out
        wanted = list(file_list)
        by_name = {r.name: r for r in records}
        missing = [n for n in wanted if n not in by_name]
        if missing:
            raise KeyError(f"{dataset}: file_list names not found: {missing[:5]} "
                           f"(available e.g. {list(by_name)[:3]})")
        return [by_name[n] for n in wanted]


# =========================================================================== KITTI
class _KITTI(StereoDataset):
    _left = _right = _disp = ""
    _disp_noc = ""

    def __init__(self, root, split="train", *, gt="occ", file_list=None, max_disp=192,
                 subset=None, seed=0, crop_size=None, downscale=None, augment=None,
                 transform=None):
        sub = {"train": "training", "training": "training", "test": "testing",
               "testing": "testing"}.get(split)
        if sub is None:
            raise ValueError(f"{self.dataset_name}: split must be 'train' or 'test', got {split!r}")
        if gt not in ("occ", "noc"):
            raise ValueError(f"{self.dataset_name}: gt must be 'occ' or 'noc', got {gt!r}")
        disp_dir = self._disp if gt == "occ" else self._disp_noc
        expected = (f"<root>/{sub}/{self._left}/NNNNNN_10.png, <root>/{sub}/{self._right}/"
                    f"NNNNNN_10.png" + (f" and <root>/{sub}/{disp_dir}/NNNNNN_10.png (uint16)"
                                        if sub == "training" else ""))
        example = f"{root}/{sub}/{self._left}/000000_10.png"
        root = _check_root(self.dataset_name, root, expected, example)
        base = root / sub
        need = [self._left, self._right] + ([disp_dir] if sub == "training" else [])
        for d in need:
            if not (base / d).is_dir():
                found = _listing(base) if base.is_dir() else f"{sub}/ missing; root has {_listing(root)}"
                raise _layout_error(self.dataset_name, root, expected, example,
                                    f"missing folder {base / d}; {sub}/ holds {found}")
        records = []
        for left in sorted((base / self._left).glob("*_10.png")):
            right = base / self._right / left.name
            if not right.is_file():
                raise _layout_error(self.dataset_name, root, expected, example,
                                    f"right image {right} missing for {left}")
            disp = None
            if sub == "training":
                disp = base / disp_dir / left.name
                if not disp.is_file():
                    raise _layout_error(self.dataset_name, root, expected, example,
                                        f"disparity {disp} missing for {left}")
            records.append(_Record(left.stem, left, right, disp,
                                   io.read_kitti_disparity if disp else None))
        if not records:
            raise _layout_error(self.dataset_name, root, expected, example,
                                f"no *_10.png in {base / self._left}")
        self.split = split
        self._init_listed(root, records, file_list, io.read_kitti_disparity,
                          max_disp=max_disp, subset=subset, seed=seed, crop_size=crop_size,
                          downscale=downscale, augment=augment, transform=transform)


class KITTI2012(_KITTI):
    """KITTI stereo 2012: ``training/colored_0``, ``colored_1``, ``disp_occ`` (or ``disp_noc``).

    Parameters
    ----------
    root : str or Path
        Folder holding ``training/`` and/or ``testing/``.
    split : {"train", "test"}, default "train"
        ``test`` has no ground truth.
    gt : {"occ", "noc"}, default "occ"
        All pixels or non-occluded ones only.
    file_list : str, Path or sequence of str, optional
        GwcNet-style list file (``left right disp`` per line, relative to root) or the item
        names (e.g. ``"000000_10"``) to keep.
    max_disp, subset, seed, crop_size, downscale, augment, transform
        See :class:`StereoDataset`.
    """

    dataset_name = "KITTI2012"
    _left, _right, _disp, _disp_noc = "colored_0", "colored_1", "disp_occ", "disp_noc"


class KITTI2015(_KITTI):
    """KITTI stereo 2015: ``training/image_2``, ``image_3``, ``disp_occ_0`` (or ``disp_noc_0``).

    Parameters are those of :class:`KITTI2012`.
    """

    dataset_name = "KITTI2015"
    _left, _right, _disp, _disp_noc = "image_2", "image_3", "disp_occ_0", "disp_noc_0"


# =========================================================================== SceneFlow
_SCENEFLOW_SUBSETS = {
    "flyingthings3d": ("FlyingThings3D", "flyingthings3d", "FlyingThings3D_subset"),
    "driving": ("Driving", "driving"),
    "monkaa": ("Monkaa", "monkaa"),
}


def _read_sceneflow_disparity(path):
    d = io.read_pfm(path)
    if d.ndim == 3:
        d = d[..., 0]
    valid = np.isfinite(d) & (d > 0)
    return np.where(valid, d, 0).astype(np.float32), valid


class SceneFlow(StereoDataset):
    """SceneFlow (FlyingThings3D, Driving, Monkaa) in the official layout.

    Layout per subset folder ``<root>/<FlyingThings3D|Driving|Monkaa>/`` (or ``root`` itself
    when it directly holds ``frames_<pass>pass/``)::

        frames_cleanpass/<seq...>/left/NNNN.png   frames_cleanpass/<seq...>/right/NNNN.png
        frames_finalpass/<seq...>/left/NNNN.png   ...
        disparity/<seq...>/left/NNNN.pfm

    with ``<seq...>`` = ``TRAIN|TEST/A|B|C/NNNN`` for FlyingThings3D,
    ``35mm_focallength/scene_forwards/fast`` for Driving, ``<scene>`` for Monkaa.

    Parameters
    ----------
    root : str or Path
    split : {"train", "test", "all"}, default "train"
        FlyingThings3D ``TRAIN``/``TEST``; Driving and Monkaa have no test split and are
        used for ``train`` only (as in GwcNet).
    pass_ : {"clean", "final"}, default "final"
        Render pass (the paper uses finalpass).
    subsets : sequence of str, default ("flyingthings3d", "driving", "monkaa")
        Which of the three to use; those not present under ``root`` are skipped, but at
        least one must be present.
    file_list, max_disp, subset, seed, crop_size, downscale, augment, transform
        See :class:`KITTI2012` / :class:`StereoDataset`.
    """

    dataset_name = "SceneFlow"

    def __init__(self, root, split="train", *, pass_="final", subsets=("flyingthings3d", "driving", "monkaa"),
                 file_list=None, max_disp=192, subset=None, seed=0, crop_size=None,
                 downscale=None, augment=None, transform=None):
        if pass_ not in ("clean", "final"):
            raise ValueError(f"SceneFlow: pass_ must be 'clean' or 'final', got {pass_!r}")
        if split not in ("train", "test", "all"):
            raise ValueError(f"SceneFlow: split must be 'train', 'test' or 'all', got {split!r}")
        frames = f"frames_{pass_}pass"
        expected = (f"<root>/<FlyingThings3D|Driving|Monkaa>/{frames}/.../left/NNNN.png, "
                    f"matching .../right/NNNN.png and <root>/<subset>/disparity/.../left/NNNN.pfm")
        example = f"{root}/FlyingThings3D/{frames}/TRAIN/A/0000/left/0006.png"
        root = _check_root("SceneFlow", root, expected, example)
        bases = []
        for key in subsets:
            if key not in _SCENEFLOW_SUBSETS:
                raise ValueError(f"SceneFlow: unknown subset {key!r}, expected one of "
                                 f"{list(_SCENEFLOW_SUBSETS)}")
            for folder in _SCENEFLOW_SUBSETS[key]:
                if (root / folder / frames).is_dir():
                    bases.append((key, root / folder))
                    break
        if not bases and (root / frames).is_dir():
            bases.append(("flyingthings3d" if any((root / frames).glob("TRAIN")) or any(
                (root / frames).glob("TEST")) else "single", root))
        if not bases:
            raise _layout_error("SceneFlow", root, expected, example,
                                f"no '{frames}' folder in the subset folders; root holds {_listing(root)}")
        records = []
        for key, base in bases:
            if not (base / "disparity").is_dir():
                raise _layout_error("SceneFlow", root, expected, example,
                                    f"{base / frames} exists but {base / 'disparity'} is missing")
            if key == "flyingthings3d":
                parts = {"train": ["TRAIN"], "test": ["TEST"], "all": ["TRAIN", "TEST"]}[split]
            else:
                if split == "test":
                    continue
                parts = [""]
            for part in parts:
                top = base / frames / part if part else base / frames
                for left in sorted(top.rglob("left/*.png")):
                    rel = left.relative_to(base / frames)
                    right = left.parent.parent / "right" / left.name
                    disp = (base / "disparity" / rel).with_suffix(".pfm")
                    for f in (right, disp):
                        if not f.is_file():
                            raise _layout_error("SceneFlow", root, expected, example,
                                                f"{f} missing for {left}")
                    name = f"{base.name}/{rel.parent.parent.as_posix()}/{left.stem}"
                    records.append(_Record(name, left, right, disp, _read_sceneflow_disparity))
        if not records:
            raise _layout_error("SceneFlow", root, expected, example,
                                f"no left/*.png for split {split!r} under {[str(b) for _, b in bases]}")
        self.split, self.pass_ = split, pass_
        self._init_listed(root, records, file_list, _read_sceneflow_disparity,
                          max_disp=max_disp, subset=subset, seed=seed, crop_size=crop_size,
                          downscale=downscale, augment=augment, transform=transform)


# =========================================================================== Virtual KITTI 2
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


# =========================================================================== DrivingStereo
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


# =========================================================================== Middlebury
# Known 2001-2006 file names: (left, right, left-view GT). Scale must come from scene.json
# or the ``scale`` argument, because the same names are used with different scales.
_SCALED_PATTERNS = (
    ("im2.png", "im6.png", "disp2.png"), ("im2.png", "im6.png", "disp2.pgm"),
    ("im2.ppm", "im6.ppm", "disp2.pgm"), ("view1.png", "view5.png", "disp1.png"),
    ("im3.png", "im4.png", "disp3.pgm"),
    ("scene1.row3.col3.ppm", "scene1.row3.col4.ppm", "truedisp.row3.col3.pgm"),
)


class Middlebury(StereoDataset):
    """Middlebury stereo, in the 2014/2021 layout or the 2001-2006 scaled layout.

    2014/2021 (also MiddEval3 ``trainingQ|H|F``): any folder under ``root`` (depth <= 2)
    holding ``im0.png``, ``im1.png`` and ``disp0GT.pfm`` (or ``disp0.pfm``; ``inf`` =
    unknown); ``calib.txt`` is read when present and kept in :attr:`calib`.

    2001-2006 (scaled): ``<root>/<scene>/`` with a ``scene.json`` (as in the bundled data:
    keys ``left``, ``right``, ``gt.left``, ``encoding.divide_by``) or one of the classic file
    triples (``im2.png im6.png disp2.png``, ``view1.png view5.png disp1.png``, ...) together
    with the ``scale`` argument. GT ``d = value / scale``, 0 = unknown.

    Parameters
    ----------
    root : str or Path
    layout : {"auto", "2014", "scaled"}, default "auto"
    scenes : sequence of str, optional
        Scene folder names (relative to root) to keep; default all found.
    scale : float or dict, optional
        Disparity scale of the scaled layout when a scene has no ``scene.json``
        (one number or ``{scene: scale}``).
    file_list, max_disp, subset, seed, crop_size, downscale, augment, transform
        See :class:`StereoDataset`.
    """

    dataset_name = "Middlebury"

    def __init__(self, root, *, layout="auto", scenes=None, scale=None, file_list=None,
                 max_disp=192, subset=None, seed=0, crop_size=None, downscale=None,
                 augment=None, transform=None):
        if layout not in ("auto", "2014", "scaled"):
            raise ValueError(f"Middlebury: layout must be 'auto', '2014' or 'scaled', got {layout!r}")
        expected = ("2014: <root>/<scene>/im0.png, im1.png, disp0GT.pfm [, calib.txt]; "
                    "2001-2006: <root>/<scene>/scene.json + images, or im2.png, im6.png, "
                    "disp2.png with scale=...")
        example = f"{root}/Adirondack-perfect/im0.png"
        root = _check_root(self.dataset_name, root, expected, example)
        self.calib: dict[str, dict] = {}
        records = []
        if layout in ("auto", "2014"):
            records = self._find_2014(root)
        if not records and layout in ("auto", "scaled"):
            records = self._find_scaled(root, scale, expected, example)
        if not records:
            raise _layout_error(self.dataset_name, root, expected, example,
                                f"no scene folders recognised; root holds {_listing(root)}")
        if scenes is not None:
            by = {r.name: r for r in records}
            missing = [s for s in scenes if s not in by]
            if missing:
                raise _layout_error(self.dataset_name, root, expected, example,
                                    f"scenes {missing} not found (available: {sorted(by)})")
            records = [by[s] for s in scenes]
        self.layout = layout
        self._init_listed(root, records, file_list, None,
                          max_disp=max_disp, subset=subset, seed=seed, crop_size=crop_size,
                          downscale=downscale, augment=augment, transform=transform)

    def _find_2014(self, root: Path):
        candidates = [root] + sorted(p for p in root.glob("*") if p.is_dir()) + sorted(
            p for p in root.glob("*/*") if p.is_dir())
        records = []
        for d in candidates:
            if (d / "im0.png").is_file() and (d / "im1.png").is_file():
                gt = d / "disp0GT.pfm" if (d / "disp0GT.pfm").is_file() else d / "disp0.pfm"
                name = d.relative_to(root).as_posix() if d != root else d.name
                if (d / "calib.txt").is_file():
                    self.calib[name] = io.read_calib(d / "calib.txt")
                has_gt = gt.is_file()
                records.append(_Record(name, d / "im0.png", d / "im1.png", gt if has_gt else None,
                                       io.read_middlebury2014 if has_gt else None))
        return records

    def _find_scaled(self, root: Path, scale, expected, example):
        records = []
        for d in sorted(p for p in root.iterdir() if p.is_dir()):
            meta = d / "scene.json"
            if meta.is_file():
                try:
                    info = json.loads(meta.read_text())
                    left, right = d / info["left"], d / info["right"]
                    gt_name = info["gt"]["left"]
                    s = float(info["encoding"]["divide_by"])
                except (ValueError, KeyError, TypeError) as exc:
                    raise io.StereoFileError(
                        f"{meta}: expected JSON with keys 'left', 'right', 'gt.left', "
                        f"'encoding.divide_by' ({type(exc).__name__}: {exc})") from None
                gt = d / gt_name if gt_name else None
            else:
                for l_name, r_name, g_name in _SCALED_PATTERNS:
                    if (d / l_name).is_file() and (d / r_name).is_file():
                        left, right, gt = d / l_name, d / r_name, d / g_name
                        break
                else:
                    continue
                s = scale.get(d.name) if isinstance(scale, dict) else scale
                if s is None:
                    raise _layout_error(self.dataset_name, root, expected, example,
                                        f"{d} has no scene.json; pass scale= (e.g. 4 for "
                                        "Teddy/Cones, 2 for 2005/2006 HalfSize)")
                s = float(s)
            for f in (left, right) + ((gt,) if gt is not None else ()):
                if not f.is_file():
                    raise _layout_error(self.dataset_name, root, expected, example,
                                        f"{f} missing")
            records.append(_Record(d.name, left, right, gt, _ScaledReader(s) if gt else None))
        return records


class _ScaledReader:
    """Picklable ``path -> (disparity, valid)`` for the scaled Middlebury layout."""

    def __init__(self, scale: float):
        self.scale = scale

    def __call__(self, path):
        return io.read_middlebury_scaled(path, self.scale)


class BundledMiddlebury(Middlebury):
    """The seven real Middlebury 2001-2006 scenes shipped with the package.

    Scenes: Cloth3, Reindeer, Wood2 (2005/2006 HalfSize), cones, teddy (2003 quarter size),
    tsukuba, venus (2001). Free to use with citation; terms and the papers to cite are in
    ``bayesrisk/stereo/data/middlebury/README.md`` and each ``scene.json``.

    Parameters
    ----------
    scenes : sequence of str, optional
        Subset of :data:`BUNDLED_SCENES` (default all, in that order).
    max_disp : float, default 192
        Note the 2005/2006 scenes reach ~110 px.
    **kwargs
        ``subset``, ``seed``, ``crop_size``, ``downscale``, ``augment``, ``transform``
        (see :class:`StereoDataset`).

    Examples
    --------
    >>> ds = BundledMiddlebury(scenes=["tsukuba"])
    >>> ds[0]["left"].shape
    torch.Size([3, 288, 384])
    """

    dataset_name = "BundledMiddlebury"

    def __init__(self, scenes=None, *, max_disp=192, **kwargs):
        if scenes is not None:
            scenes = [scenes] if isinstance(scenes, str) else list(scenes)
            unknown = [s for s in scenes if s not in BUNDLED_SCENES]
            if unknown:
                raise KeyError(f"unknown bundled scene(s) {unknown}; available: {list(BUNDLED_SCENES)}")
        else:
            scenes = list(BUNDLED_SCENES)
        super().__init__(BUNDLED_MIDDLEBURY_DIR, layout="scaled", scenes=scenes,
                         max_disp=max_disp, **kwargs)

    @staticmethod
    def scene_info(scene: str) -> dict:
        """The ``scene.json`` of a bundled scene (provenance, citation, GT statistics)."""
        if scene not in BUNDLED_SCENES:
            raise KeyError(f"unknown bundled scene {scene!r}; available: {list(BUNDLED_SCENES)}")
        return json.loads((BUNDLED_MIDDLEBURY_DIR / scene / "scene.json").read_text())


def bundled_left_images(scenes=None) -> list[np.ndarray]:
    """Left images of the bundled scenes as uint8 (H, W, 3) RGB arrays.

    Useful as natural textures for :class:`bayesrisk.stereo.synthetic.SyntheticStereo`;
    exclude the scenes you evaluate on.
    """
    scenes = list(BUNDLED_SCENES) if scenes is None else list(scenes)
    out = []
    for s in scenes:
        info = BundledMiddlebury.scene_info(s)
        out.append(io.read_image(BUNDLED_MIDDLEBURY_DIR / s / info["left"]))
    return out


# =========================================================================== mixed real scenes
class _OffsetReader:
    """Picklable ``path -> (disparity, valid)``: a reader plus a constant offset (px) on valid GT."""

    def __init__(self, reader, offset: float = 0.0):
        self.reader, self.offset = reader, float(offset)

    def __call__(self, path):
        disp, valid = self.reader(path)
        if self.offset:
            disp = np.where(valid, disp + np.float32(self.offset), 0).astype(np.float32)
        return disp, valid


class RealScenes(StereoDataset):
    """A folder of real scenes from several datasets, one sub-folder per dataset and scene.

    Layout (``<root>/<group>/<scene>/``), recognised per group:

    - ``Middlebury2005``/``Middlebury2006`` HalfSize: left ``view1.png`` or ``<name>1.png``, right
      ``view5.png`` or ``<name>5.png``, GT ``gt.png``, ``disp1.png`` or ``<name>1_true.png``;
      8-bit, ``disparity = value / 2``, 0 = unknown.
    - ``ETH3D``: ``im0.png``, ``im1.png``, ``disp0.pfm`` (PFM, inf or <= 0 = unknown).
    - ``KITTI2012``/``KITTI2015``: ``colored_0|image_2/<id>.png``, ``colored_1|image_3/<id>.png``,
      ``disp_occ|disp_occ_0/<id>.png`` (uint16 / 256, 0 = unknown).

    Scene names are ``<group>/<scene>``. ``offsets`` adds a constant (px) to a scene's valid
    ground truth (e.g. ``{"Middlebury2005/Art_half_v2": 0.5}``: integer-quantised GT that warps
    best half a pixel further).

    Parameters
    ----------
    root : str or Path
    scenes : sequence of str, optional
        ``<group>/<scene>`` names to keep (default all found, sorted).
    offsets : dict, optional
    max_disp, subset, seed, crop_size, downscale, augment, transform
        See :class:`StereoDataset`.
    """

    dataset_name = "RealScenes"
    _EXPECTED = ("<root>/Middlebury2005|Middlebury2006/<scene>/view1.png, view5.png, gt.png|disp1.png; "
                 "<root>/ETH3D/<scene>/im0.png, im1.png, disp0.pfm; "
                 "<root>/KITTI2012/<scene>/colored_0/<id>.png, colored_1/<id>.png, disp_occ/<id>.png")

    def __init__(self, root, *, scenes=None, offsets=None, max_disp=192, subset=None, seed=0,
                 crop_size=None, downscale=None, augment=None, transform=None):
        root = _check_root(self.dataset_name, root, self._EXPECTED, f"{root}/ETH3D/terrace_2s/im0.png")
        found = {}
        for group in sorted(p for p in root.iterdir() if p.is_dir()):
            for scene in sorted(p for p in group.iterdir() if p.is_dir()):
                rec = self._record(group.name, scene)
                if rec is not None:
                    found[rec.name] = rec
        if not found:
            raise _layout_error(self.dataset_name, root, self._EXPECTED, f"{root}/ETH3D/terrace_2s/im0.png",
                                f"no scene folders recognised; root holds {_listing(root)}")
        names = sorted(found) if scenes is None else list(scenes)
        missing = [n for n in names if n not in found]
        if missing:
            raise _layout_error(self.dataset_name, root, self._EXPECTED, f"{root}/{missing[0]}",
                                f"scenes {missing} not found (available: {sorted(found)})")
        offsets = dict(offsets or {})
        unknown = sorted(set(offsets) - set(found))
        if unknown:
            raise ValueError(f"{self.dataset_name}: offsets name unknown scenes {unknown}")
        records = []
        for n in names:
            rec = found[n]
            if offsets.get(n):
                rec = _Record(rec.name, rec.left, rec.right, rec.disparity, _OffsetReader(rec.read_disparity, offsets[n]))
            records.append(rec)
        self._init_listed(root, records, None, None,
                          max_disp=max_disp, subset=subset, seed=seed, crop_size=crop_size,
                          downscale=downscale, augment=augment, transform=transform)

    @staticmethod
    def _first(folder: Path, names) -> Path | None:
        for n in names:
            if (folder / n).is_file():
                return folder / n
        return None

    @classmethod
    def _record(cls, group: str, d: Path):
        name = f"{group}/{d.name}"
        if group.startswith("Middlebury"):
            stem = d.name.split("_")[0].lower()
            left = cls._first(d, ("view1.png", f"{stem}1.png"))
            right = cls._first(d, ("view5.png", f"{stem}5.png"))
            gt = cls._first(d, ("gt.png", "disp1.png", f"{stem}1_true.png"))
            reader = _ScaledReader(2.0)
        elif group.startswith("ETH3D"):
            left, right, gt = cls._first(d, ("im0.png",)), cls._first(d, ("im1.png",)), cls._first(d, ("disp0.pfm", "disp0GT.pfm"))
            reader = io.read_middlebury2014
        elif group.startswith("KITTI"):
            left_dir = next((d / n for n in ("colored_0", "image_2") if (d / n).is_dir()), None)
            if left_dir is None or not any(left_dir.glob("*.png")):
                return None
            file = sorted(left_dir.glob("*.png"))[0].name
            left = left_dir / file
            right = cls._first(d, (f"colored_1/{file}", f"image_3/{file}"))
            gt = cls._first(d, (f"disp_occ/{file}", f"disp_occ_0/{file}"))
            reader = io.read_kitti_disparity
        else:
            return None
        if left is None or right is None:
            return None
        return _Record(name, left, right, gt, reader if gt is not None else None)


# =========================================================================== factory
_FACTORY = {
    "kitti2012": KITTI2012,
    "kitti2015": KITTI2015,
    "sceneflow": SceneFlow,
    "vkitti2": VirtualKITTI2,
    "drivingstereo": DrivingStereo,
    "middlebury": Middlebury,
    "bundled": BundledMiddlebury,
    "real": RealScenes,
}


def make_dataset(name: str, root=None, **kwargs) -> StereoDataset:
    """Build a dataset by name.

    Parameters
    ----------
    name : {"kitti2012", "kitti2015", "sceneflow", "vkitti2", "drivingstereo", "middlebury", "bundled"}
        Case-insensitive.
    root : str or Path, optional
        Dataset root; ignored (must be None) for ``"bundled"``.
    **kwargs
        Passed to the class.

    Returns
    -------
    StereoDataset
    """
    key = str(name).lower().replace("-", "").replace("_", "")
    cls = _FACTORY.get(key)
    if cls is None:
        raise ValueError(f"unknown dataset {name!r}; expected one of {sorted(_FACTORY)}")
    if cls is BundledMiddlebury:
        if root is not None:
            raise ValueError("the bundled dataset takes no root (it ships with the package)")
        return cls(**kwargs)
    return cls(root, **kwargs)
