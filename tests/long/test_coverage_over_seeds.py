"""Split-conformal and CV+ coverage of CalibratedUncertaintyRegressor measured over many seeds.

Statistical tests: each fits hundreds of calibrators, so they are marked slow
(``pytest -m "not slow"`` is the quick path); the toy problem and estimator are those of
tests/test_calibration.py.
"""
import numpy as np
import pytest
from test_calibration import _hetero, _ToyUncertainty

from bayesrisk import CalibratedUncertaintyRegressor
from bayesrisk.experimental import ShiftHoldoutCalibratedRegressor
from bayesrisk.metrics import coverage_score

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")]


@pytest.mark.parametrize("components, shift", [("data", None), ("auto", None), ("auto", 3)])
def test_split_coverage_over_many_seeds(components, shift):
    """"data" without offset: one part, the exact split-conformal case; "auto": 3 parts;
    with ``shift_holdout`` the scales see out-of-region samples, the scores do not."""
    levels = [0.8, 0.9, 0.95]
    cov = []
    for seed in range(150 if shift is None else 80):
        X, y = _hetero(1200, seed)
        kind, extra = ((CalibratedUncertaintyRegressor, {}) if shift is None else
                       (ShiftHoldoutCalibratedRegressor, {"shift_holdout": shift}))
        est = kind(_ToyUncertainty(model="signal"), cv="split", components=components,
                   fit_offset=components == "auto", calibration_size=200, random_state=seed, **extra)
        est.fit(X[:400], y[:400])
        lo, hi = est.predict_interval(X[400:], confidence_level=levels)
        cov.append([coverage_score(y[400:], lo[:, j], hi[:, j]) for j in range(3)])
    mean = np.mean(cov, axis=0)
    se = np.std(cov, axis=0) / np.sqrt(len(cov))
    assert np.all(mean >= np.array(levels) - 3 * se - 0.002), mean
    # and not trivially wide: within 2 points of the upper bound (k / (n + 1))
    assert np.all(mean <= np.array(levels) + 0.02), mean


def test_cv_plus_coverage_over_seeds():
    cov = []
    for seed in range(40):
        X, y = _hetero(700, seed)
        est = CalibratedUncertaintyRegressor(_ToyUncertainty(model="signal"), cv=5, random_state=seed)
        est.fit(X[:100], y[:100])
        lo, hi = est.predict_interval(X[100:], confidence_level=0.9)
        cov.append(coverage_score(y[100:], lo, hi))
    assert len(est.estimators_) == 5 and est.calibration_scores_.shape == (100,)
    assert np.mean(cov) >= 0.88, np.mean(cov)
