"""Stereo baselines of the paper's tables, built around :class:`StereoUncertaintyPipeline`.

- :mod:`.recipes`: :data:`RECIPES` / :func:`make_recipe`, named pipeline configurations, e.g.
  GwcNet trained with smooth-L1 whose softmax gives the data uncertainty as variance
  ("gwcnet_var"), entropy ("gwcnet_entropy") or 1 - max probability ("gwcnet_conf"), and the
  paper's method ("ours", "ours_tsud");
- :mod:`.bootstrap`: :class:`StereoBootstrapEnsemble`, wild / multiplier bootstrap members
  fine-tuned from a base network, or an ensemble of independent trainings; data = mean of the
  members' data maps, model = variance of their means (:func:`bayesrisk.baselines.combine_members`);
- :mod:`.sednet`: :class:`SEDNetHead`, SEDNet's per-pixel uncertainty MLP on the pairwise
  differences of the network's intermediate disparity estimates, on a *frozen* backbone, with
  the KG or UC loss and an optional TSUD fine-tune (:class:`TSUDWeights`).

Re-exported for the tables: :func:`~bayesrisk.stereo.sgbm.sgbm_left_right` (OpenCV StereoSGBM
with a left-right consistency map) and :func:`~bayesrisk.stereo.evaluation.evaluate_predictor`.
"""
from ..evaluation import evaluate_predictor
from ..sgbm import sgbm_left_right
from .bootstrap import MultiplierWeights, StereoBootstrapEnsemble, WildBootstrapTargets
from .recipes import RECIPES, make_recipe
from .sednet import SEDNetHead, TSUDWeights

__all__ = [
    "RECIPES", "make_recipe", "WildBootstrapTargets", "MultiplierWeights",
    "StereoBootstrapEnsemble", "TSUDWeights", "SEDNetHead", "sgbm_left_right", "evaluate_predictor",
]
