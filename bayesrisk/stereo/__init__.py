"""Stereo matching with data and model uncertainty (GwcNet + ordinal head + NUQ).

Names are imported lazily; ``bayesrisk.stereo.io`` and ``bayesrisk.stereo.datasets`` never
import the model.
"""
from bayesrisk._lazy import lazy_exports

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
    "run_demo": "bayesrisk.experiments.demo",
    "rank_noisy_pixels": "bayesrisk.stereo.tools",
    "rank_pairs_for_labeling": "bayesrisk.stereo.tools",
    "shift_reference_from_dataset": "bayesrisk.stereo.tools",
    "shift_reference_from_embeddings": "bayesrisk.stereo.tools",
    "shift_report": "bayesrisk.stereo.tools",
    "shift_values": "bayesrisk.stereo.tools",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports('bayesrisk.stereo', _EXPORTS)
