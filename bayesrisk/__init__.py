"""bayesrisk: data and model uncertainty for regression through the Bayes-risk decomposition.

Public names are imported lazily so that ``import bayesrisk`` stays fast (torch is only
imported when a torch-backed estimator is first used).
"""
from bayesrisk._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "UncertaintyDecomposition": "bayesrisk.decomposition",
    "BinnedDistribution": "bayesrisk.distribution",
    "make_bin_edges": "bayesrisk.bins",
    "ordinal_regression_loss": "bayesrisk.losses",
    "OrdinalDistributionRegressor": "bayesrisk.ordinal",
    "NUQKernelRegressor": "bayesrisk.nuq",
    "BayesRiskRegressor": "bayesrisk.meta",
    "CalibratedUncertaintyRegressor": "bayesrisk.calibration",
    "epe": "bayesrisk.metrics",
    "d1_error": "bayesrisk.metrics",
    "sparsification_curve": "bayesrisk.metrics",
    "ause_score": "bayesrisk.metrics",
    "coverage_score": "bayesrisk.metrics",
    "mean_interval_width": "bayesrisk.metrics",
    "make_ause_scorer": "bayesrisk.metrics",
    "make_coverage_scorer": "bayesrisk.metrics",
    "make_calibration_scorer": "bayesrisk.metrics",
    "risk_coverage_curve": "bayesrisk.metrics",
    "aurc_score": "bayesrisk.metrics",
    "excess_aurc_score": "bayesrisk.metrics",
    "selective_risk": "bayesrisk.metrics",
    "accept_mask": "bayesrisk.tools",
    "reject_fraction": "bayesrisk.tools",
    "threshold_for_coverage": "bayesrisk.tools",
    "threshold_for_risk": "bayesrisk.tools",
    "accepted_pixels": "bayesrisk.tools",
    "make_aurc_scorer": "bayesrisk.metrics",
    "make_selective_risk_scorer": "bayesrisk.metrics",
    "out_of_fold_uncertainty": "bayesrisk.tools",
    "noise_scores": "bayesrisk.tools",
    "rank_label_noise": "bayesrisk.tools",
    "filter_label_noise": "bayesrisk.tools",
    "LabelNoiseReport": "bayesrisk.tools",
    "rank_for_labeling": "bayesrisk.tools",
    "active_learning_curve": "bayesrisk.tools",
    "ShiftReference": "bayesrisk.tools",
    "CombinedShiftReference": "bayesrisk.tools",
    "batch_statistics": "bayesrisk.tools",
}

__all__ = ["__version__", *_EXPORTS]


__getattr__, __dir__ = lazy_exports('bayesrisk', _EXPORTS)
