"""What the uncertainty is for: selective prediction, label curation, acquisition, shift detection.

- :mod:`~bayesrisk.tools.selection`: answer only where the uncertainty is low (accept masks,
  thresholds for a coverage or a risk; the curves that score them are in
  :mod:`bayesrisk.metrics.selective`);
- :mod:`~bayesrisk.tools.curation`: rank training labels by how surprising they are to an
  out-of-fold model (``|y - y_hat| / sqrt(U_d)``);
- :mod:`~bayesrisk.tools.acquisition`: what to label next (ranking by the model part or the
  total, an active-learning loop);
- :mod:`~bayesrisk.tools.shift`: is this batch from the training distribution (per-batch
  statistics of the uncertainty against a reference).

Each works with any estimator that follows the library's uncertainty protocol
(``predict_uncertainty``); the stereo versions are in :mod:`bayesrisk.stereo.tools`.
"""
from .acquisition import ACQUISITION_KINDS, ActiveLearningHistory, active_learning_curve, rank_for_labeling
from .curation import (
    LabelNoiseReport,
    filter_label_noise,
    label_noise_report,
    noise_scores,
    out_of_fold_uncertainty,
    rank_label_noise,
)
from .selection import (
    SelectiveThreshold,
    accept_mask,
    accepted_pixels,
    reject_fraction,
    threshold_for_coverage,
    threshold_for_risk,
)
from .shift import CombinedShiftReference, ShiftReference, ShiftReport, batch_statistics

__all__ = [
    "accept_mask",
    "reject_fraction",
    "SelectiveThreshold",
    "threshold_for_coverage",
    "threshold_for_risk",
    "accepted_pixels",
    "out_of_fold_uncertainty",
    "noise_scores",
    "LabelNoiseReport",
    "rank_label_noise",
    "label_noise_report",
    "filter_label_noise",
    "ACQUISITION_KINDS",
    "rank_for_labeling",
    "ActiveLearningHistory",
    "active_learning_curve",
    "batch_statistics",
    "ShiftReference",
    "ShiftReport",
    "CombinedShiftReference",
]
