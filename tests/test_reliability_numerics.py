"""Numerics at the edges: extreme logits, many bins, high-dimensional NUQ, tiny and huge
bandwidths, far queries, and mixed-precision (bfloat16 / float16 autocast) GwcNet inference.

The existing property tests (tests/test_metrics.py, tests/test_distribution.py,
tests/test_losses.py) cover: AUSE invariance to permutations and strictly monotone transforms on
tied integer data, curve above oracle, coverage in [0, 1], CDF monotone and in [0, 1], ppf/cdf
consistency, mean inside the support, variance >= 0, entropy bounds, intervals nested by level,
and OR-loss finiteness for logits of +-1e4 and K up to 256. Added here: the same properties on
continuous data, with a nonzero truth and image normalisation, AUSE bounds, weighted coverage,
and the torch PMF statistics under hypothesis.
"""
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bayesrisk.bins import make_bin_edges
from bayesrisk.distribution import BinnedDistribution
from bayesrisk.pmf import pmf_confidence, pmf_entropy, pmf_interval, pmf_moments
from bayesrisk.losses import ordinal_regression_loss
from bayesrisk.metrics import ause_score, coverage_score, sparsification_curve
from bayesrisk.nuq import NUQKernelRegressor

# --------------------------------------------------------------------------- metrics properties
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def continuous_problems(draw):
    n = draw(st.integers(2, 60))
    y = draw(arrays(np.float64, n, elements=finite))
    p = draw(arrays(np.float64, n, elements=finite))
    # uncertainties on a grid: transforms that are strictly monotone in exact arithmetic stay
    # strictly monotone in floating point (no two values collapse to one)
    u = draw(arrays(np.float64, n, elements=st.integers(-400, 400).map(lambda k: k / 8)))
    perm = np.array(draw(st.permutations(range(n))))
    return y, p, u, perm


@settings(max_examples=60, deadline=None)
@given(continuous_problems())
def test_ause_invariant_to_monotone_transforms_and_permutations(prob):
    y, p, u, perm = prob
    base = ause_score(y, p, u)
    assert np.isfinite(base)
    assert ause_score(y[perm], p[perm], u[perm]) == pytest.approx(base, rel=1e-9, abs=1e-12)
    for f in (lambda v: np.exp(v / 10), lambda v: 3 * v + 7, lambda v: np.arctan(v / 10), lambda v: v ** 3):
        assert ause_score(y, p, f(u)) == pytest.approx(base, rel=1e-9, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(continuous_problems(), st.booleans())
def test_ause_bounds(prob, normalize):
    """0 <= AUSE <= the area under the curve itself, which is <= max|e| / mean|e| when normalised."""
    y, p, u, _ = prob
    err = np.abs(p - y)
    res = sparsification_curve(y, p, u, normalize=normalize)
    ause = ause_score(y, p, u, normalize=normalize)
    assert ause >= -1e-12
    assert np.all(res.curve >= res.oracle - 1e-9)
    if err.max() > 0:
        bound = err.max() / err.mean() if normalize else err.max()
        assert ause <= bound + 1e-9
        assert np.all(res.curve <= bound * (1 + 1e-9))
        if normalize:
            assert res.curve[0] == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 30), elements=finite), st.floats(0, 100), st.floats(0, 100),
       st.integers(0, 2**31 - 1))
def test_weighted_coverage_in_unit_interval(y, shift, width, seed):
    w = np.random.default_rng(seed).random(len(y)) + 1e-3
    cov = coverage_score(y, y - shift, y - shift + width, sample_weight=w)
    assert 0.0 <= cov <= 1.0


# --------------------------------------------------------------------------- torch PMF statistics
@settings(max_examples=40, deadline=None)
@given(st.integers(2, 256), st.sampled_from([1.0, 30.0, 1e4]), st.integers(0, 2**31 - 1),
       st.sampled_from(["uniform", "log"]))
def test_torch_pmf_statistics_properties(K, scale, seed, spacing):
    g = torch.Generator().manual_seed(seed)
    edges = torch.from_numpy(make_bin_edges(K, 0.0, float(K), spacing=spacing)).float()
    centers = 0.5 * (edges[1:] + edges[:-1])
    logits = scale * torch.randn(5, K, generator=g)
    mean, var = pmf_moments(logits, centers)
    for t in (mean, var, pmf_entropy(logits), pmf_confidence(logits)):
        assert torch.isfinite(t).all()
    assert (mean >= centers[0] - 1e-3).all() and (mean <= centers[-1] + 1e-3).all()
    assert (var >= 0).all()
    assert (var <= (edges[-1] - edges[0]) ** 2 / 4 + 1e-2).all()  # Popoviciu bound
    prev = None
    for level in (0.5, 0.8, 0.95, 0.99):
        lo, hi = pmf_interval(logits, edges, level)
        assert (lo < hi).all() and (lo >= edges[0]).all() and (hi <= edges[-1]).all()
        if prev is not None:
            assert (lo <= prev[0]).all() and (hi >= prev[1]).all()
        prev = (lo, hi)


@pytest.mark.parametrize("K", [2, 64, 256])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_or_loss_and_pmf_finite_at_extreme_logits(K, dtype):
    g = torch.Generator().manual_seed(K)
    edges = make_bin_edges(K, 0.0, float(K))
    centers = torch.from_numpy(0.5 * (edges[1:] + edges[:-1])).to(dtype)
    for logits in (1e4 * torch.randn(8, K, generator=g, dtype=dtype),
                   torch.full((8, K), 1e4, dtype=dtype), torch.full((8, K), -1e4, dtype=dtype),
                   torch.where(torch.arange(K) % 2 == 0, 1e4, -1e4).to(dtype).expand(8, K).clone()):
        logits.requires_grad_()
        target = torch.linspace(-1.0, K + 1.0, 8, dtype=dtype)
        loss = ordinal_regression_loss(logits, target, edges)
        mean, var = pmf_moments(logits, centers)
        (loss + mean.sum() + var.sum() + pmf_entropy(logits).sum()).backward()
        assert torch.isfinite(loss) and loss >= 0
        assert torch.isfinite(mean).all() and torch.isfinite(var).all() and (var >= 0).all()
        assert torch.isfinite(logits.grad).all()


def test_numpy_distribution_finite_at_extreme_logits():
    for K in (2, 256):
        edges = make_bin_edges(K, 0.0, float(K))
        logits = 1e4 * np.random.default_rng(K).normal(size=(6, K))
        d = BinnedDistribution.from_logits(logits, edges)
        for v in (d.mean(), d.var(), d.var(within_bin=True), d.entropy(), *d.interval(0.95), d.ppf(0.3)):
            assert np.isfinite(v).all()
        assert np.allclose(d.pmf.sum(-1), 1)


def test_bfloat16_and_float16_logits_statistics():
    """Statistics of low-precision logits are computed in float32 or stay finite."""
    K = 192
    edges = torch.from_numpy(make_bin_edges(K, 0.0, float(K))).float()
    centers = 0.5 * (edges[1:] + edges[:-1])
    ref = 20 * torch.randn(4, K, generator=torch.Generator().manual_seed(0))
    m32, v32 = pmf_moments(ref, centers)
    for dt in (torch.bfloat16, torch.float16):
        m, v = pmf_moments(ref.to(dt), centers)
        assert torch.isfinite(m).all() and torch.isfinite(v).all() and (v >= 0).all()
        assert (m.float() - m32).abs().max() < 2.0


# --------------------------------------------------------------------------- NUQ
@pytest.fixture(scope="module")
def embeddings512():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 512)).astype(np.float32)
    y = X[:, 0] * 2 + rng.normal(size=300) * 0.1
    return X, y


@pytest.mark.parametrize("kernel", ["rbf", "epanechnikov"])
@pytest.mark.parametrize("bandwidth", [1e-3, 1e-1, 1.0, 10.0, 1e3])
def test_nuq_finite_high_dim_all_bandwidths(embeddings512, kernel, bandwidth):
    X, y = embeddings512
    rng = np.random.default_rng(1)
    queries = np.concatenate([X[:5] + 1e-4, rng.normal(size=(5, 512)), 1e6 * rng.normal(size=(3, 512)),
                              np.full((1, 512), 1e9)]).astype(np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nuq = NUQKernelRegressor(kernel=kernel, bandwidth=bandwidth, n_neighbors=20).fit(X, y)
        u = nuq.predict_uncertainty(queries)
    for part in (u.mean, u.data, u.model):
        assert np.isfinite(part).all(), (kernel, bandwidth)
    assert (u.data >= 0).all() and (u.model >= 0).all()
    # far from every training point: shrunk to the training mean, large but bounded model variance
    far = slice(10, 14)
    assert np.allclose(u.mean[far], y.mean(), atol=1e-6 + 1e-6 * abs(y.mean()))
    near_model = u.model[:5].max()
    assert (u.model[far] >= near_model - 1e-9).all()


def test_nuq_per_dimension_bandwidth_and_polynomial_finite(embeddings512):
    X, y = embeddings512
    q = np.concatenate([X[:3], 1e6 * np.ones((2, 512))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bw = np.geomspace(1e-3, 1e3, 512)
        u = NUQKernelRegressor(bandwidth=bw, n_neighbors=10).fit(X, y).predict_uncertainty(q)
        assert np.isfinite(u.mean).all() and np.isfinite(u.model).all()
        u = NUQKernelRegressor(kernel="polynomial", degree=3, n_neighbors=10).fit(X, y).predict_uncertainty(q)
        assert np.isfinite(u.mean).all() and np.isfinite(u.model).all() and (u.model >= 0).all()


def test_nuq_duplicate_points_and_constant_target():
    X = np.zeros((50, 64))
    y = np.full(50, 4.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        u = NUQKernelRegressor(bandwidth=1e-3).fit(X, y).predict_uncertainty(np.vstack([X[:2], X[:2] + 1]))
    assert np.allclose(u.mean, 4.0) and np.isfinite(u.model).all() and (u.model >= 0).all()


# --------------------------------------------------------------------------- mixed precision
@pytest.fixture(scope="module")
def trained_model():
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(3, height=64, width=128, max_disp=32, seed=0)
    pipe = StereoUncertaintyPipeline(max_disp=32, epochs=2, crop_size=None, nuq_pixels_per_image=50,
                                     verbose=0).fit(ds)
    return pipe, ds


# Measured on this CPU (torch 2.13, 3 synthetic 64x128 pairs, GwcNet "small", 2 epochs):
#   bfloat16: mean |d_bf16 - d_fp32| ~ 0.1 px, 99th percentile ~ 0.9 px, max ~ 3 px;
#             mean relative variance difference ~ 5-6 %
#   float16:  mean ~ 0.013 px, 99th percentile ~ 0.1 px, max ~ 0.45 px; relative variance ~ 0.5-0.8 %
# The bounds below leave about a factor 2 of margin (docs/reliability.md).
TOLERANCES = {
    torch.bfloat16: {"mean": 0.25, "p99": 1.5, "var_rel": 0.15},
    torch.float16: {"mean": 0.05, "p99": 0.3, "var_rel": 0.03},
}


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bfloat16", "float16"])
def test_autocast_inference_matches_float32(trained_model, dtype):
    pipe, ds = trained_model
    model = pipe.model_.eval()
    edges = torch.as_tensor(pipe.bin_edges_, dtype=torch.float32)
    centers = 0.5 * (edges[1:] + edges[:-1])
    s = ds[0]
    left, right = s["left"][None], s["right"][None]
    with torch.no_grad():
        ref = model(left, right)
        try:
            with torch.autocast("cpu", dtype=dtype):
                low = model(left, right)
        except RuntimeError as exc:  # pragma: no cover - depends on the CPU build
            pytest.skip(f"CPU autocast with {dtype} unsupported here: {exc}")
    m32, v32 = pmf_moments(ref["logits"][-1], centers, dim=1)
    logits = low["logits"][-1].float()
    assert torch.isfinite(logits).all() and torch.isfinite(low["embedding"].float()).all()
    m, v = pmf_moments(logits, centers, dim=1)
    diff = (m - m32).abs().flatten()
    tol = TOLERANCES[dtype]
    assert diff.mean() < tol["mean"], float(diff.mean())
    assert diff.quantile(0.99) < tol["p99"], float(diff.quantile(0.99))
    assert ((v - v32).abs() / (v32 + 1e-3)).mean() < tol["var_rel"]


# --------------------------------------------------------------------------- issue 13: float32 limits of ODR
def test_odr_refuses_targets_float32_cannot_hold():
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 2))
    y = X[:, 0] + 3
    with pytest.raises(ValueError, match=r"y \(or target_range\) reaches magnitude .*e\+39.*float32"):
        OrdinalDistributionRegressor(n_bins=8, max_epochs=1).fit(X, y * 1e39)
    with pytest.raises(ValueError, match=r"reaches magnitude 1e\+20"):
        OrdinalDistributionRegressor(n_bins=8, max_epochs=1, target_range=(0, 1e20)).fit(X, y)
    odr = OrdinalDistributionRegressor(n_bins=8, max_epochs=1).fit(X, y * 1e15)  # within the limit: finite
    assert np.isfinite(odr.predict(X)).all()


def test_odr_predict_far_outside_float32_names_the_input():
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 2))
    odr = OrdinalDistributionRegressor(n_bins=8, max_epochs=1).fit(X, X[:, 0])
    with pytest.raises(ValueError, match=r"X has values too far from the training data .* 1 row\(s\) .*1e\+300"):
        odr.predict(np.array([[1e300, 0.0], [0.0, 0.0]]))


@pytest.mark.parametrize("wd", [float("inf"), float("nan")])
def test_odr_weight_decay_must_be_finite(wd):
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    with pytest.raises(ValueError, match="weight_decay must be a finite number >= 0"):
        OrdinalDistributionRegressor(weight_decay=wd).fit(np.ones((4, 1)), np.arange(4.0))
