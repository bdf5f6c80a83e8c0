"""RealScenes: one folder of real scenes from Middlebury 2005/06, ETH3D and KITTI, one sub-folder each."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io
from .base import StereoDataset, _check_root, _layout_error, _listing, _Record
from .middlebury import _ScaledReader

__all__ = ["RealScenes"]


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
