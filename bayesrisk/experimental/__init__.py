"""Experimental options: kept for the benchmarks that measured them, outside the default API.

An option lives here when the benchmarks did not show it to help; it may change or go
without notice. Each says what was measured.

- :class:`~bayesrisk.experimental.shift_holdout.ShiftHoldoutCalibratedRegressor`:
  ``CalibratedUncertaintyRegressor`` with the risk scales also fitted on out-of-region
  predictions (k-means regions of the training rows, each held out once). In
  ``benchmarks/calibration.py`` (extrapolation problem, docs/calibration.md) it raised the
  coverage outside the training range at the quick sizes (73.2 -> 77.2 % at 90 %) but not at
  full size (78.2 % against 80.6 % for the plain split); with the residual model part it did
  not help either (``benchmarks/residual_variants.py``: 79.0 against 82.2 %).
"""
from .shift_holdout import ShiftHoldoutCalibratedRegressor

__all__ = ["ShiftHoldoutCalibratedRegressor"]
