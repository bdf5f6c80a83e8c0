"""The dataset base class and the layout errors shared by every stereo dataset.

:class:`StereoDataset` holds the list of files and runs the item pipeline (read ->
``downscale`` -> ``max_disp`` validity -> crop -> augment -> transform); the helpers here
build the messages that name the expected layout of a dataset root.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from .. import io
from ..transforms import PhotometricAugment, downscale_sample, random_crop

__all__ = ["StereoDataset", "DatasetLayoutError"]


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
