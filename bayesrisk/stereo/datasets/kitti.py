"""KITTI stereo 2012 and 2015 (``training``/``testing`` folders, uint16 disparity PNG)."""
from __future__ import annotations

from .. import io
from .base import StereoDataset, _check_root, _layout_error, _listing, _Record

__all__ = ["KITTI2012", "KITTI2015"]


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
