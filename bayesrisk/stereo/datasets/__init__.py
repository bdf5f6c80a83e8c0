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
when a root does not match it. This package never imports the model.

One module per dataset family: :mod:`.base` (:class:`StereoDataset`, the layout errors),
:mod:`.kitti`, :mod:`.sceneflow`, :mod:`.driving` (Virtual KITTI 2, DrivingStereo),
:mod:`.middlebury` (with the bundled scenes), :mod:`.real` (:class:`RealScenes`) and
:mod:`.holdout` (:class:`BlockHoldout`: training and calibration blocks of one dataset); every
name of ``__all__`` is importable from ``bayesrisk.stereo.datasets``.
"""
from __future__ import annotations

from .base import DatasetLayoutError, StereoDataset
from .driving import DrivingStereo, VirtualKITTI2
from .holdout import BlockHoldout, holdout_block_mask
from .kitti import KITTI2012, KITTI2015
from .middlebury import BUNDLED_CALIBRATION_SCENES, BUNDLED_MIDDLEBURY_DIR, BUNDLED_SCENES, BundledMiddlebury, Middlebury, bundled_left_images
from .real import RealScenes
from .sceneflow import SceneFlow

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
    "BlockHoldout",
    "holdout_block_mask",
    "BUNDLED_MIDDLEBURY_DIR",
    "BUNDLED_SCENES",
    "BUNDLED_CALIBRATION_SCENES",
    "bundled_left_images",
    "make_dataset",
]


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
