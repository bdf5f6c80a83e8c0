"""Middlebury stereo (2014/2021 and 2001-2006 scaled layouts) and the bundled scenes."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import io
from .base import StereoDataset, _check_root, _layout_error, _listing, _Record

__all__ = ["Middlebury", "BundledMiddlebury", "BUNDLED_MIDDLEBURY_DIR", "BUNDLED_SCENES", "BUNDLED_CALIBRATION_SCENES",
           "bundled_left_images"]

#: Folder of the bundled real Middlebury scenes (terms and citations in its README.md).
BUNDLED_MIDDLEBURY_DIR = Path(__file__).resolve().parents[1] / "data" / "middlebury"
#: Names of the seven general bundled scenes (what ``BundledMiddlebury()`` reads by default).
BUNDLED_SCENES = ("Cloth3", "Reindeer", "Wood2", "cones", "teddy", "tsukuba", "venus")
#: Five more Middlebury 2005/2006 HalfSize scenes bundled as calibration scenes (the demo's;
#: read them by name, ``BundledMiddlebury(BUNDLED_CALIBRATION_SCENES)``).
BUNDLED_CALIBRATION_SCENES = ("Books", "Dolls", "Moebius", "Cloth1", "Flowerpots")
_ALL_BUNDLED = BUNDLED_SCENES + BUNDLED_CALIBRATION_SCENES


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
    """The real Middlebury 2001-2006 scenes shipped with the package.

    Scenes (:data:`BUNDLED_SCENES`): Cloth3, Reindeer, Wood2 (2005/2006 HalfSize), cones, teddy
    (2003 quarter size), tsukuba, venus (2001); and, read only by name, the calibration scenes
    (:data:`BUNDLED_CALIBRATION_SCENES`): Books, Dolls, Moebius (2005), Cloth1, Flowerpots (2006),
    HalfSize. Free to use with citation; terms and the papers to cite are in
    ``bayesrisk/stereo/data/middlebury/README.md`` and each ``scene.json``.

    Parameters
    ----------
    scenes : sequence of str, optional
        Names from :data:`BUNDLED_SCENES` or :data:`BUNDLED_CALIBRATION_SCENES` (default: the
        seven of :data:`BUNDLED_SCENES`, in that order).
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
            unknown = [s for s in scenes if s not in _ALL_BUNDLED]
            if unknown:
                raise KeyError(f"unknown bundled scene(s) {unknown}; available: {list(_ALL_BUNDLED)}")
        else:
            scenes = list(BUNDLED_SCENES)
        super().__init__(BUNDLED_MIDDLEBURY_DIR, layout="scaled", scenes=scenes,
                         max_disp=max_disp, **kwargs)

    @staticmethod
    def scene_info(scene: str) -> dict:
        """The ``scene.json`` of a bundled scene (provenance, citation, GT statistics)."""
        if scene not in _ALL_BUNDLED:
            raise KeyError(f"unknown bundled scene {scene!r}; available: {list(_ALL_BUNDLED)}")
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
