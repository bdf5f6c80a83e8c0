"""Stereo matching with data and model uncertainty (GwcNet + ordinal head + NUQ).

Names are imported lazily; ``bayesrisk.stereo.io`` and ``bayesrisk.stereo.datasets`` never
import the model.
"""
from importlib import import_module

_EXPORTS = {
    "StereoUncertaintyPipeline": "bayesrisk.stereo.pipeline",
    "StereoPrediction": "bayesrisk.stereo.pipeline",
    "StereoEvaluation": "bayesrisk.stereo.evaluation",
    "GwcNet": "bayesrisk.stereo.models.gwcnet",
    "GwcNetConfig": "bayesrisk.stereo.models.gwcnet",
    "SyntheticStereo": "bayesrisk.stereo.synthetic",
    "BundledMiddlebury": "bayesrisk.stereo.datasets",
    "KITTI2012": "bayesrisk.stereo.datasets",
    "KITTI2015": "bayesrisk.stereo.datasets",
    "SceneFlow": "bayesrisk.stereo.datasets",
    "VirtualKITTI2": "bayesrisk.stereo.datasets",
    "DrivingStereo": "bayesrisk.stereo.datasets",
    "Middlebury": "bayesrisk.stereo.datasets",
    "make_dataset": "bayesrisk.stereo.datasets",
    "sgbm_disparity": "bayesrisk.stereo.sgbm",
    "TrainConfig": "bayesrisk.stereo.training",
    "run_demo": "bayesrisk.stereo.demo",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'bayesrisk.stereo' has no attribute {name!r}")
    return getattr(import_module(module), name)


def __dir__():
    return sorted(__all__)
