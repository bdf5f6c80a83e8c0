import math

import numpy as np
import pytest
from scipy import integrate
from scipy.special import gammaln

from bayesrisk.kernels import (
    CallableKernel,
    EpanechnikovKernel,
    Kernel,
    PolynomialKernel,
    RBFKernel,
    get_kernel,
)


def _radial_integrals(profile, d, upper):
    """int K and int K^2 over R^d for a radial kernel K(u) = profile(|u|^2)."""
    surface = 2 * math.pi ** (d / 2) / math.exp(gammaln(d / 2))
    z = integrate.quad(lambda r: profile(r * r) * r ** (d - 1), 0, upper)[0] * surface
    z2 = integrate.quad(lambda r: profile(r * r) ** 2 * r ** (d - 1), 0, upper)[0] * surface
    return z, z2


@pytest.mark.parametrize("d", [1, 2, 3, 7])
def test_rbf_constants_match_numerical_integrals(d):
    k = RBFKernel()
    z, z2 = _radial_integrals(lambda s: math.exp(-s / 2), d, 40.0)
    assert k.log_normalizer(d) == pytest.approx(math.log(z), rel=1e-8)
    assert k.log_variance_constant(d) == pytest.approx(math.log(z2 / z), rel=1e-8)
    assert math.exp(k.log_variance_constant(d)) == pytest.approx(2.0 ** (-d / 2))


@pytest.mark.parametrize("d", [1, 2, 3, 7])
def test_epanechnikov_constants_match_numerical_integrals(d):
    k = EpanechnikovKernel()
    z, z2 = _radial_integrals(lambda s: max(0.0, 1.0 - s), d, 1.0)
    assert k.log_normalizer(d) == pytest.approx(math.log(z), rel=1e-8)
    assert math.exp(k.log_variance_constant(d)) == pytest.approx(z2 / z, rel=1e-8)


def test_epanechnikov_one_dimension_textbook_values():
    # normalised 1-D Epanechnikov 3/4 (1 - u^2): C = 3/5, Z = 4/3
    k = EpanechnikovKernel()
    assert math.exp(k.log_normalizer(1)) == pytest.approx(4 / 3)
    assert math.exp(k.log_variance_constant(1)) == pytest.approx(3 / 5 * 4 / 3)


def test_constants_finite_in_high_dimension():
    for d in (64, 512, 4096):
        assert RBFKernel().log_variance_constant(d) == pytest.approx(-d / 2 * math.log(2))
        assert np.isfinite(EpanechnikovKernel().log_normalizer(d))
        assert np.isfinite(EpanechnikovKernel().log_variance_constant(d))
    assert PolynomialKernel().log_variance_constant(10) == 0.0
    assert np.isnan(PolynomialKernel().log_normalizer(10))


def test_log_weights():
    sq = np.array([[0.0, 0.5, 1.0, 4.0, 1e12]])
    np.testing.assert_allclose(RBFKernel().log_weight(sq), -sq / 2)
    lw = EpanechnikovKernel().log_weight(sq)
    np.testing.assert_allclose(np.exp(lw), np.maximum(0, 1 - sq))
    assert np.all(np.isneginf(lw[0, 2:]))
    poly = PolynomialKernel(degree=3, gamma=0.5, coef0=1.0)
    inner = np.array([[2.0, 0.0, -4.0]])
    np.testing.assert_allclose(np.exp(poly.log_weight(inner)), [[8.0, 1.0, 0.0]])


def test_callable_kernel_and_registry():
    k = get_kernel(lambda s: np.exp(-s))
    assert isinstance(k, CallableKernel)
    np.testing.assert_allclose(k.log_weight(np.array([0.0, 1.0])), [0.0, -1.0])
    with pytest.raises(ValueError, match="negative"):
        get_kernel(lambda s: -np.ones_like(s)).log_weight(np.zeros(2))
    with pytest.raises(ValueError, match="shape"):
        get_kernel(lambda s: np.zeros(1)).log_weight(np.zeros(3))
    assert isinstance(get_kernel("gaussian"), RBFKernel)
    assert isinstance(get_kernel("Epanechnikov"), EpanechnikovKernel)
    inst = RBFKernel()
    assert get_kernel(inst) is inst
    assert get_kernel("poly", degree=2, gamma=0.5, coef0=0.0).degree == 2
    with pytest.raises(ValueError, match="kernel='cosine'"):
        get_kernel("cosine")
    with pytest.raises(ValueError, match="degree"):
        get_kernel("poly", degree=0)
    with pytest.raises(ValueError, match="gamma"):
        get_kernel("poly", gamma=-1.0)
    with pytest.raises(TypeError, match="kernel must be"):
        get_kernel(3)
    assert issubclass(RBFKernel, Kernel)


def test_polynomial_even_degree_matches_sklearn_on_negative_bases():
    """(docs/reliability.md S12) degree 2, coef0 0 on a negative inner product weighs (-1)^2 = 1 like
    scikit-learn's polynomial_kernel; an odd degree still clips a negative weight to 0."""
    from sklearn.metrics.pairwise import polynomial_kernel

    x, s = np.array([[1.0, -2.0]]), np.array([[2.0, 1.5]])  # <x, s> = -1
    ref = polynomial_kernel(x, s, degree=2, gamma=1.0, coef0=0.0)[0, 0]
    got = np.exp(PolynomialKernel(degree=2, gamma=1.0, coef0=0.0).log_weight(np.array([-1.0])))[0]
    assert ref == pytest.approx(1.0) and got == pytest.approx(ref)
    assert np.exp(PolynomialKernel(degree=3, gamma=1.0, coef0=0.0).log_weight(np.array([-1.0])))[0] == 0.0
