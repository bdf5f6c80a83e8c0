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
    "ci95_score": "bayesrisk.metrics",
    "mean_interval_width": "bayesrisk.metrics",
    "make_ause_scorer": "bayesrisk.scorers",
    "make_coverage_scorer": "bayesrisk.scorers",
    "make_calibration_scorer": "bayesrisk.scorers",
    "risk_coverage_curve": "bayesrisk.selection",
    "aurc_score": "bayesrisk.selection",
    "excess_aurc_score": "bayesrisk.selection",
    "selective_risk": "bayesrisk.selection",
    "accept_mask": "bayesrisk.selection",
    "reject_fraction": "bayesrisk.selection",
    "threshold_for_coverage": "bayesrisk.selection",
    "threshold_for_risk": "bayesrisk.selection",
    "accepted_pixels": "bayesrisk.selection",
    "make_aurc_scorer": "bayesrisk.selection",
    "make_selective_risk_scorer": "bayesrisk.selection",
    "out_of_fold_uncertainty": "bayesrisk.curation",
    "noise_scores": "bayesrisk.curation",
    "rank_label_noise": "bayesrisk.curation",
    "filter_label_noise": "bayesrisk.curation",
    "LabelNoiseReport": "bayesrisk.curation",
    "rank_for_labeling": "bayesrisk.acquisition",
    "active_learning_curve": "bayesrisk.acquisition",
    "ShiftReference": "bayesrisk.shift",
    "CombinedShiftReference": "bayesrisk.shift",
    "batch_statistics": "bayesrisk.shift",
}

__all__ = ["__version__", *_EXPORTS]


__getattr__, __dir__ = lazy_exports('bayesrisk', _EXPORTS)
