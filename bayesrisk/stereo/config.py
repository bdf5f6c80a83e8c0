"""Where each flat parameter of :class:`~bayesrisk.stereo.pipeline.StereoUncertaintyPipeline` goes.

The pipeline keeps scikit-learn's flat parameters (stored untouched by ``__init__``, so
``get_params`` / ``set_params`` / ``clone`` and searches work). This module is the one place
that routes them, and each destination is the only validator of what it receives:

- network: ``preset``, ``max_disp``, ``n_bins``, ``bin_spacing``, ``head`` and ``model_params``
  (any other field) -> :class:`~bayesrisk.stereo.models.gwcnet.GwcNetConfig`;
- optimisation: ``epochs``, ``batch_size``, ``lr``, ``lr_decay_epochs``, ``optimizer``,
  ``weight_decay``, ``tsud_quantile``, ``tsud_start``, ``random_state`` (as ``seed``), ``device``
  -> :class:`~bayesrisk.stereo.training.TrainConfig`;
- sampling: ``crop_size``, ``nuq_pixels_per_image``, ``nuq_max_pixels`` -> :func:`check_sampling_params`;
- uncertainty: ``data_uncertainty``, ``model_uncertainty``, ``mc_samples``, ``nuq``,
  ``nuq_components``, ``nuq_query_stride``, ``nuq_target``, ``left_right``, ``left_right_window``
  -> the strategies of :mod:`bayesrisk.stereo.uncertainty`;
- inference: ``max_forward_pixels``, ``inference_scale``, ``verbose``: checked where they are used.

The four network fields that are pipeline parameters (``NETWORK_PARAMS``) are the ones a user
tunes or the pipeline reads itself (``max_disp`` bounds the training targets and the "auto"
inference scale, ``head`` picks the loss): they are set once, as parameters, and
``model_params`` refuses them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models.gwcnet import GwcNetConfig
from .training import TrainConfig

__all__ = ["PipelineConfig", "NETWORK_PARAMS", "TRAIN_PARAMS", "network_config", "train_config",
           "check_sampling_params", "route_params"]

#: Pipeline parameters that are :class:`GwcNetConfig` fields (besides ``preset`` and ``model_params``).
NETWORK_PARAMS = ("max_disp", "n_bins", "bin_spacing", "head")
#: Pipeline parameter -> (:class:`TrainConfig` field, type it is converted to; None: as given).
TRAIN_PARAMS = {
    "epochs": ("epochs", int), "batch_size": ("batch_size", int), "lr": ("lr", float),
    "weight_decay": ("weight_decay", float), "optimizer": ("optimizer", None),
    "lr_decay_epochs": ("lr_decay_epochs", lambda v: tuple(v or ())),
    "tsud_quantile": ("tsud_quantile", None), "tsud_start": ("tsud_start", float),
    "random_state": ("seed", int), "device": ("device", None),
}


@dataclass(frozen=True)
class PipelineConfig:
    """The validated configurations of a pipeline's parameters (:func:`route_params`)."""

    network: GwcNetConfig
    training: TrainConfig


def network_config(params: dict) -> GwcNetConfig:
    """``GwcNetConfig.preset(preset, max_disp, n_bins, bin_spacing, head, **model_params)``."""
    overrides = dict(params["model_params"] or {})
    for key in NETWORK_PARAMS:
        if key in overrides:
            raise ValueError(f"set {key!r} as a pipeline parameter, not in model_params")
    fields = {key: params[key] for key in NETWORK_PARAMS}
    fields["max_disp"] = int(fields["max_disp"])  # a plain int: numpy integers do not serialise
    return GwcNetConfig.preset(params["preset"], **fields, **overrides)


def train_config(params: dict) -> TrainConfig:
    """The :class:`TrainConfig` of the training parameters (``TRAIN_PARAMS``)."""
    return TrainConfig(**{field: params[name] if convert is None else convert(params[name])
                          for name, (field, convert) in TRAIN_PARAMS.items()})


def check_sampling_params(params: dict) -> None:
    """The training crop (two multiples of 16, or None) and the NUQ pixel budgets (positive ints)."""
    for name in ("nuq_pixels_per_image", "nuq_max_pixels"):
        value = params[name]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if params["crop_size"] is not None:
        crop = tuple(params["crop_size"])
        if len(crop) != 2 or any(int(c) < 16 or int(c) % 16 for c in crop):
            raise ValueError(f"crop_size must be two positive multiples of 16 (H, W), got {params['crop_size']!r}")


def route_params(params: dict) -> PipelineConfig:
    """Validate the network, training and sampling parameters of ``params`` (``get_params()``)."""
    check_sampling_params(params)
    return PipelineConfig(network=network_config(params), training=train_config(params))
