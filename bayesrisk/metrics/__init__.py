"""Accuracy and uncertainty-quality metrics: EPE, D1, sparsification, AUSE, coverage, NLL, CRPS,
risk--coverage curves, and the scikit-learn scorers built on them.

All functions take numpy array-likes of any shape (a 1-D vector of samples, an
``(H, W)`` disparity map, a ``(N, H, W)`` stack of maps, ...) and an optional boolean
``mask`` of the same shape (``True`` = valid pixel / sample). Values outside the mask
are ignored, NaN included; a NaN *inside* the mask is an error. Sums are accumulated in
float64.

Conventions follow ``docs/algorithms.md`` section 4 (which wins over the paper's text):

* EPE = mean ``|y_pred - y_true|`` over valid pixels (target units, px for disparity).
* D1 = fraction of valid pixels with ``|e| > abs_thresh`` **and** ``|e| > rel_thresh * |y|``.
* Sparsification: for ``f = 0, 0.01, ..., 0.99`` remove the ``floor(f * n)`` pixels with
  the highest uncertainty and record the mean error of the rest; the oracle removes the
  pixels with the highest error. Both curves are divided by the image's mean error
  (its EPE) so that they start at 1.
* AUSE = trapezoid integral over ``f`` of ``curve - oracle``, computed per image
  (``groups``) and then averaged with weights equal to the images' valid-pixel counts.

Ties in the uncertainty are resolved *in expectation*: when the cut between kept and
removed pixels falls inside a group of pixels with equal uncertainty, each pixel of that
group counts as kept with the same fraction. The result therefore does not depend on
the order of the input, nor on any strictly increasing transform of the uncertainty
(only the ranking and the tie structure enter). The oracle is treated the same way.

One module per family: :mod:`~bayesrisk.metrics.point` (EPE, D1),
:mod:`~bayesrisk.metrics.sparsification` (curves, AUSE), :mod:`~bayesrisk.metrics.intervals`
(coverage, width), :mod:`~bayesrisk.metrics.proper` (NLL, CRPS),
:mod:`~bayesrisk.metrics.selective` (risk--coverage, AURC) and
:mod:`~bayesrisk.metrics.scorers` (``scoring=`` objects for ``GridSearchCV``); every public
name is importable from :mod:`bayesrisk.metrics` itself.

See ``docs/metrics.md`` for the protocol and how other implementations differ.
"""

from .intervals import coverage_score, mean_interval_width, mean_uncertainty
from .point import ERRORS, d1_error, epe, pointwise_errors
from .proper import crps_score, nll_score
from .scorers import (
    AURCScorer,
    AUSEScorer,
    CalibrationScorer,
    CoverageScorer,
    IntervalWidthScorer,
    ProperScorer,
    SelectiveRiskScorer,
    UncertaintyScorer,
    get_scorer,
    get_scorer_dict,
    make_aurc_scorer,
    make_ause_scorer,
    make_calibration_scorer,
    make_coverage_scorer,
    make_crps_scorer,
    make_interval_width_scorer,
    make_nll_scorer,
    make_selective_risk_scorer,
)
from .selective import RiskCoverageCurve, aurc_score, excess_aurc_score, risk_coverage_curve, selective_risk
from .sparsification import SparsificationCurve, ause_score, sparsification_curve

__all__ = [
    "ERRORS",
    "epe",
    "d1_error",
    "pointwise_errors",
    "SparsificationCurve",
    "sparsification_curve",
    "ause_score",
    "coverage_score",
    "mean_interval_width",
    "mean_uncertainty",
    "nll_score",
    "crps_score",
    "RiskCoverageCurve",
    "risk_coverage_curve",
    "aurc_score",
    "excess_aurc_score",
    "selective_risk",
    "UncertaintyScorer",
    "AUSEScorer",
    "CoverageScorer",
    "CalibrationScorer",
    "IntervalWidthScorer",
    "ProperScorer",
    "AURCScorer",
    "SelectiveRiskScorer",
    "make_ause_scorer",
    "make_coverage_scorer",
    "make_calibration_scorer",
    "make_interval_width_scorer",
    "make_nll_scorer",
    "make_crps_scorer",
    "make_aurc_scorer",
    "make_selective_risk_scorer",
    "get_scorer",
    "get_scorer_dict",
]
