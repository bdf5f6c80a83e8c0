"""Risk scales also learned away from the training data (experimental; docs/calibration.md).

An in-distribution calibration split has almost no samples where the model part ``tau^2``
is large, so it cannot tell how much ``tau^2`` is worth off the data (its likelihood-ratio
test drops it). :class:`ShiftHoldoutCalibratedRegressor` adds such samples to the fit of the
scales: the rows the base models are fitted on are grouped into k-means regions, and each
region is predicted by a clone fitted on the others.

Measured (``benchmarks/calibration.py``, Friedman1 trained on ``x0 < 0.7``): at the quick
sizes the coverage outside the training range rose from 73.2 to 77.2 % at 90 % (81.6 to
86.7 % at 95 %), in range unchanged; at full size it fell short of the plain split (78.2 /
84.7 % against 80.6 / 86.2 %), and with the residual model part too
(``benchmarks/residual_variants.py``: 79.0 / 85.6 % against 82.2 / 88.4 %). So it is not
in the default API.
"""
from __future__ import annotations

import numpy as np
from sklearn.cluster import KMeans
from sklearn.preprocessing import StandardScaler
from sklearn.utils import _safe_indexing

from .._crossfit import fit_out_of_fold
from .._validation import Interval
from ..calibration import CalibratedUncertaintyRegressor

__all__ = ["ShiftHoldoutCalibratedRegressor"]


class ShiftHoldoutCalibratedRegressor(CalibratedUncertaintyRegressor):
    """``CalibratedUncertaintyRegressor`` whose risk scales also see out-of-region errors.

    Experimental: in the benchmarks it did not improve on the plain calibration at full size
    (module docstring, docs/calibration.md).

    The samples the base models are fitted on (the training part for ``cv="split"``, all
    samples for cross-fitting) are grouped into ``shift_holdout`` regions (k-means on the
    standardised inputs, seeded by ``random_state`` after the calibration split or folds are
    drawn, so those are the same as without it); each region is held out once, a clone of the
    base is fitted on the other regions and predicts it. These out-of-region errors join the
    calibration samples in the likelihood fit of ``a``, ``b`` and ``c`` only: the conformal
    scores stay those of the calibration samples, so the coverage guarantee on exchangeable
    data is the same as without it. Costs ``shift_holdout`` extra fits of the base (in
    parallel with ``n_jobs``); not available with a ``FrozenEstimator`` (no training data).

    Parameters
    ----------
    shift_holdout : int >= 2, default=5
        Number of k-means regions (5 in the benchmarks).
    estimator, cv, calibration_size, components, fit_offset, test_level, n_jobs, random_state
        As in :class:`~bayesrisk.calibration.CalibratedUncertaintyRegressor`.
    interval : {"cv+", "averaged", "auto"}, default="cv+"
        As there, but CV+ by default: "auto"'s inner clones would each repeat the
        ``shift_holdout`` extra fits.

    Attributes
    ----------
    shift_regions_ : ndarray of int of shape (n_fitted,)
        The region of each sample the base models were fitted on (row order of those
        samples: the training part for "split", all rows for cross-fitting).
    calibration_report_ : dict
        As in the parent, plus ``n_shift``: the out-of-region samples in the scale fit.
    Others as in :class:`~bayesrisk.calibration.CalibratedUncertaintyRegressor`.

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.linear_model import BayesianRidge
    >>> from bayesrisk.experimental import ShiftHoldoutCalibratedRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(200, 2)); y = X @ [1.0, 2.0] + rng.normal(size=200)
    >>> est = ShiftHoldoutCalibratedRegressor(BayesianRidge(), cv="split", shift_holdout=3,
    ...                                       random_state=0).fit(X, y)
    >>> est.calibration_report_["n_shift"], est.shift_regions_.shape
    (150, (150,))
    """

    def __init__(self, estimator=None, *, cv="auto", calibration_size=0.25, interval="cv+", components="auto",
                 fit_offset=True, test_level=0.05, shift_holdout=5, n_jobs=None, random_state=None):
        super().__init__(estimator=estimator, cv=cv, calibration_size=calibration_size, interval=interval,
                         components=components, fit_offset=fit_offset, test_level=test_level,
                         n_jobs=n_jobs, random_state=random_state)
        self.shift_holdout = shift_holdout

    _param_constraints = {
        **CalibratedUncertaintyRegressor._param_constraints,
        "shift_holdout": [Interval("int", 2, None)],
    }

    def _check_sizes(self, n_samples):
        super()._check_sizes(n_samples)
        cv = self._resolve_cv(n_samples)
        if isinstance(cv, str) and cv == "frozen":
            raise ValueError(
                "shift_holdout refits the base on parts of its training data, which "
                "a FrozenEstimator does not have; pass the unfitted estimator")

    def _scale_fit_extra(self, base, X, y, fitted_rows, fit_params, rs):
        """Errors ``(m,)`` and parts ``{name: (m,)}`` of ``fitted_rows``, each predicted by a
        clone fitted on the other k-means regions of those rows."""
        k = self.shift_holdout
        rows = fitted_rows
        if len(rows) < 2 * k:
            raise ValueError(
                f"shift_holdout={k} regions need at least {2 * k} samples to fit the base on, "
                f"got {len(rows)}")
        Z = StandardScaler().fit_transform(_safe_indexing(X, rows))
        seed = int(rs.randint(np.iinfo(np.int32).max))
        regions = KMeans(n_clusters=k, n_init=3, random_state=seed).fit_predict(Z)
        self.shift_regions_ = regions
        splits = [(rows[regions != g], rows[regions == g]) for g in range(k)
                  if (regions == g).any() and not (regions == g).all()]
        if not splits:
            raise ValueError(
                f"shift_holdout={k}: k-means found a single region (too few distinct inputs), "
                "so no region can be held out")
        _, outputs = fit_out_of_fold(base, X, y, splits, predict=self._predict_parts(),
                                     fit_params=fit_params, n_jobs=self.n_jobs)
        errors = np.concatenate([y[test] - m for (_, test), (m, _) in zip(splits, outputs)])
        chunks = [self._select(p) for _, p in outputs]
        self._n_shift = len(errors)
        return errors, {p: np.concatenate([c[p] for c in chunks]) for p in self.components_}

    def _report(self, info):
        report = super()._report(info)
        if self._n_shift:
            report["message"] += (f"; scales fitted on {self.calibration_scores_.size} calibration and "
                                  f"{self._n_shift} out-of-region samples")
        return {"n_calibration": report.pop("n_calibration"), "n_shift": int(self._n_shift), **report}
