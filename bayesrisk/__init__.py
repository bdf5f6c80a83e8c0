"""bayesrisk: data and model uncertainty for regression through the Bayes-risk decomposition.

Public names are imported lazily so that ``import bayesrisk`` stays fast (torch is only
imported when a torch-backed estimator is first used).
"""
from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "UncertaintyDecomposition": "bayesrisk.decomposition",
    "BinnedDistribution": "bayesrisk.distribution",
    "make_bin_edges": "bayesrisk.bins",
    "ordinal_regression_loss": "bayesrisk.losses",
    "OrdinalDistributionRegressor": "bayesrisk.ordinal",
    "NUQKernelRegressor": "bayesrisk.nuq",
    "BayesRiskRegressor": "bayesrisk.meta",
    "epe": "bayesrisk.metrics",
    "d1_error": "bayesrisk.metrics",
    "sparsification_curve": "bayesrisk.metrics",
    "ause_score": "bayesrisk.metrics",
    "coverage_score": "bayesrisk.metrics",
    "ci95_score": "bayesrisk.metrics",
    "mean_interval_width": "bayesrisk.metrics",
    "make_ause_scorer": "bayesrisk.scorers",
    "make_coverage_scorer": "bayesrisk.scorers",
    "make_calibration_scorer": "bayesrisk.scorers",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'bayesrisk' has no attribute {name!r}")
    return getattr(import_module(module), name)


def __dir__():
    return sorted(__all__)
