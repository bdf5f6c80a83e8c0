"""NLL and CRPS (Gaussian and PMF), their scorers, and their numeric edge cases."""
import pickle

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm
from sklearn.linear_model import BayesianRidge

from bayesrisk.distribution import BinnedDistribution
from bayesrisk.metrics import ause_score, coverage_score, crps_score, d1_error, nll_score
from bayesrisk.metrics import get_scorer, make_crps_scorer, make_nll_scorer


def _crps_numeric(cdf, y, lo, hi):
    f = lambda t: (cdf(t) - (t >= y)) ** 2  # noqa: E731
    return integrate.quad(f, lo, y, limit=200)[0] + integrate.quad(f, y, hi, limit=200)[0]


@pytest.mark.parametrize("y, mu, sd", [(0.3, 0.0, 1.0), (-2.0, 1.0, 0.5), (5.0, 5.0, 3.0)])
def test_gaussian_crps_matches_the_integral(y, mu, sd):
    ref = _crps_numeric(lambda t: norm.cdf(t, mu, sd), y, mu - 40 * sd, mu + 40 * sd)
    assert crps_score([y], [mu], [sd]) == pytest.approx(ref, rel=1e-6)


def test_gaussian_nll_matches_scipy_and_weights():
    rng = np.random.default_rng(0)
    y, mu, sd = rng.normal(size=50), rng.normal(size=50), rng.uniform(0.5, 2, 50)
    ref = -norm.logpdf(y, mu, sd)
    assert nll_score(y, mu, sd) == pytest.approx(ref.mean())
    w = rng.uniform(0, 1, 50)
    assert nll_score(y, mu, sd, sample_weight=w) == pytest.approx(np.dot(ref, w) / w.sum())
    assert nll_score(y, mu, sd, mask=np.arange(50) < 10) == pytest.approx(ref[:10].mean())


@pytest.mark.parametrize("y", [-1.0, 0.0, 0.7, 1.0, 2.5, 3.9, 6.0])
def test_pmf_crps_matches_the_integral(y):
    d = BinnedDistribution([[0.1, 0.6, 0.0, 0.3]], edges=[0.0, 1.0, 1.5, 3.0, 4.0])
    ref = _crps_numeric(lambda t: d.cdf(np.array([t]))[0], y, -5.0, 10.0)
    assert crps_score([y], d) == pytest.approx(ref, rel=1e-6, abs=1e-9)


def test_pmf_nll_density_and_outside():
    d = BinnedDistribution([[0.25, 0.75], [0.5, 0.5]], edges=[0.0, 1.0, 4.0])
    assert nll_score([0.5, 2.0], d) == pytest.approx(-(np.log(0.25) + np.log(0.5 / 3)) / 2)
    assert nll_score([0.0, 4.0], d) == pytest.approx(-(np.log(0.25) + np.log(0.5 / 3)) / 2)
    assert nll_score([5.0, 2.0], d) == np.inf


def test_proper_score_errors():
    with pytest.raises(ValueError, match="y_std is required"):
        crps_score([0.0], [0.0])
    with pytest.raises(ValueError, match="negative"):
        crps_score([0.0], [0.0], [-1.0])
    with pytest.raises(ValueError, match="y_std > 0"):
        nll_score([0.0], [0.0], [0.0])
    d = BinnedDistribution([[1.0]], edges=[0.0, 1.0])
    with pytest.raises(ValueError, match="batch shape"):
        crps_score([0.0, 1.0], d)
    with pytest.raises(ValueError, match="only with a Gaussian"):
        nll_score([0.0], d, [1.0])


def test_crps_zero_std_is_absolute_error():
    assert crps_score([1.0, -2.0], [0.0, 0.0], [0.0, 0.0]) == pytest.approx(1.5)


def test_proper_scorers():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 2))
    y = X[:, 0] + 0.5 * rng.normal(size=200)
    est = BayesianRidge().fit(X, y)
    mean, std = est.predict(X, return_std=True)
    assert make_nll_scorer()(est, X, y) == pytest.approx(-nll_score(y, mean, std))
    assert get_scorer("crps")(est, X, y) == pytest.approx(-crps_score(y, mean, std))
    s = pickle.loads(pickle.dumps(make_crps_scorer()))
    assert s == make_crps_scorer() and repr(s) == "make_crps_scorer()"


# ------------------------------------------------------------------ numeric edge cases
def test_coverage_with_huge_weights():
    y, lo, hi = [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [1.5, 2.5, 2.5]
    assert coverage_score(y, lo, hi, sample_weight=[1e308] * 3) == pytest.approx(2 / 3)
    assert coverage_score(y, lo, hi, sample_weight=[1e-320] * 3) == pytest.approx(2 / 3)


def test_ause_with_errors_near_float_max():
    rng = np.random.default_rng(0)
    err = rng.uniform(0.1, 1.0, 200)
    unc = err + 0.3 * rng.normal(size=200)
    ref = ause_score(np.zeros(200), err, unc)
    big = ause_score(np.zeros(200), err * 1e308, unc)
    assert np.isfinite(big) and big == pytest.approx(ref, rel=1e-9)
    sq = ause_score(np.zeros(200), err * 1e200, unc, error="squared")
    assert sq == pytest.approx(ause_score(np.zeros(200), err, unc, error="squared"), rel=1e-9)
    raw = ause_score(np.zeros(200), err * 1e300, unc, normalize=False)
    assert raw == pytest.approx(1e300 * ause_score(np.zeros(200), err, unc, normalize=False), rel=1e-9)
    with pytest.raises(ValueError, match="overflows"):
        ause_score(np.full(3, -1e308), np.full(3, 1e308), [1.0, 2.0, 3.0])


@pytest.mark.parametrize("kw", [{"abs_thresh": np.nan}, {"rel_thresh": np.nan}, {"abs_thresh": -1.0}])
def test_d1_refuses_nan_thresholds(kw):
    with pytest.raises(ValueError, match="non-negative"):
        d1_error([1.0], [5.0], **kw)
