"""SceneFlow (FlyingThings3D, Driving, Monkaa) in the official layout, PFM disparities."""
from __future__ import annotations

import numpy as np

from .. import io
from .base import StereoDataset, _check_root, _layout_error, _listing, _Record

__all__ = ["SceneFlow"]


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
