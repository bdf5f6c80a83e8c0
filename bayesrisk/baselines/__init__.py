"""Uncertainty baselines with the same Bayes-risk decomposition as bayesrisk's own method.

- :class:`BootstrapRegressor`: wild, multiplier or pairs bootstrap of any regressor;
- :class:`DeepEnsembleRegressor`: independent seeds;
- :class:`MCDropoutRegressor`: MC dropout of an :class:`~bayesrisk.ordinal.OrdinalDistributionRegressor`.

Each returns ``UncertaintyDecomposition(mean, data, model)`` from ``predict_uncertainty``
with data = mean of the members' variances and model = variance of their means
(target units squared), and a Gaussian ``predict_interval``. :func:`combine_members` (that
decomposition of any member outputs) and :func:`member_seeds` (independent member seeds) are
shared with the stereo baselines in :mod:`bayesrisk.stereo.baselines`.
"""
from ._ensemble import combine_members, member_seeds
from .bootstrap import BootstrapRegressor, DeepEnsembleRegressor
from .mc_dropout import MCDropoutRegressor

__all__ = ["BootstrapRegressor", "DeepEnsembleRegressor", "MCDropoutRegressor", "combine_members", "member_seeds"]
