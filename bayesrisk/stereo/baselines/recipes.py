"""Named :class:`~bayesrisk.stereo.pipeline.StereoUncertaintyPipeline` configurations of the tables.

GwcNet trained with smooth-L1 whose softmax gives the data uncertainty as variance
("gwcnet_var"), entropy ("gwcnet_entropy") or 1 - max probability ("gwcnet_conf"), with MC
dropout ("gwcnet_mc_dropout"), and the paper's method ("ours", "ours_tsud").
"""
from __future__ import annotations

from ..pipeline import StereoUncertaintyPipeline

__all__ = ["RECIPES", "make_recipe"]

#: Named :class:`StereoUncertaintyPipeline` parameter sets (docs/algorithms.md section 5).
RECIPES = {
    "gwcnet_var": dict(head="regression", data_uncertainty="variance", model_uncertainty=None, tsud_quantile=None),
    "gwcnet_entropy": dict(head="regression", data_uncertainty="entropy", model_uncertainty=None, tsud_quantile=None),
    "gwcnet_conf": dict(head="regression", data_uncertainty="confidence", model_uncertainty=None, tsud_quantile=None),
    "gwcnet_mc_dropout": dict(head="regression", data_uncertainty="variance", model_uncertainty="mc_dropout",
                              tsud_quantile=None, model_params={"dropout": 0.2}),
    "ours": dict(head="ordinal", data_uncertainty="variance", model_uncertainty="nuq", tsud_quantile=None),
    "ours_tsud": dict(head="ordinal", data_uncertainty="variance", model_uncertainty="nuq", tsud_quantile=0.95),
}


def make_recipe(name, **params) -> StereoUncertaintyPipeline:
    """A pipeline configured as the named baseline; ``params`` override/extend the recipe.

    ``model_params`` are merged (recipe first, then yours).
    """
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose from {sorted(RECIPES)}")
    cfg = dict(RECIPES[name])
    if "model_params" in params and "model_params" in cfg:
        params = dict(params, model_params={**cfg["model_params"], **(params["model_params"] or {})})
    cfg.update(params)
    return StereoUncertaintyPipeline(**cfg)
