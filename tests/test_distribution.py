import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.special import softmax as scipy_softmax

from bayesrisk.bins import bin_centers, bin_widths, make_bin_edges
from bayesrisk.distribution import BinnedDistribution
from bayesrisk.losses import ordinal_regression_loss
from bayesrisk.pmf import pmf_confidence, pmf_entropy, pmf_interval, pmf_moments

torch.set_num_threads(1)
LEVELS = (0.5, 0.8, 0.9, 0.95, 0.99)


def _random_dist(seed, shape=(7,), n_bins=9, scale=3.0, spacing="uniform"):
    rng = np.random.RandomState(seed)
    logits = scale * rng.randn(*shape, n_bins)
    logits[..., rng.rand(n_bins) < 0.2] -= 50.0  # some (nearly) empty bins
    return BinnedDistribution.from_logits(logits, make_bin_edges(n_bins, -2.0, 5.0, spacing=spacing))


def test_docstring_example_values():
    d = BinnedDistribution([[0.25, 0.5, 0.25]], edges=[0.0, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(d.mean(), [1.5])
    np.testing.assert_allclose(d.var(), [0.5])
    np.testing.assert_allclose(d.var(within_bin=True), [0.5 + 1 / 12])
    np.testing.assert_allclose(d.std(), [np.sqrt(0.5)])
    np.testing.assert_allclose(d.entropy(), [-(0.5 * np.log(0.25) + 0.5 * np.log(0.5))])
    np.testing.assert_allclose(d.confidence(), [0.5])
    assert d.shape == (1,) and d.n_bins == 3
    np.testing.assert_allclose(d.centers, [0.5, 1.5, 2.5])
    np.testing.assert_allclose(d.widths, [1, 1, 1])


def test_edge_interval_matches_definition_by_loop():
    d = _random_dist(0, shape=(50,))
    F = np.cumsum(d.pmf, axis=-1)
    for c in LEVELS:
        lo, hi = d.interval(c)
        for i in range(50):
            k_lo = min(k for k in range(1, d.n_bins + 1) if k == d.n_bins or F[i, k - 1] >= (1 - c) / 2)
            k_hi = min(k for k in range(1, d.n_bins + 1) if k == d.n_bins or F[i, k - 1] >= (1 + c) / 2)
            assert lo[i] == d.edges[k_lo - 1]
            assert hi[i] == d.edges[k_hi]


def test_within_bin_variance_of_single_bin():
    d = BinnedDistribution([0.0, 1.0, 0.0], [0.0, 1.0, 3.0, 4.0])
    assert d.var() == 0.0
    np.testing.assert_allclose(d.var(within_bin=True), 4.0 / 12.0)
    # the piecewise-uniform density is uniform on (1, 3]
    np.testing.assert_allclose(d.cdf([1.0, 2.0, 2.5, 3.0]), [0.0, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(d.interval(0.5, interpolate=True), (1.5, 2.5))
    np.testing.assert_allclose(d.interval(0.5), (1.0, 3.0))


def test_from_logits_is_stable():
    d = BinnedDistribution.from_logits([[1e4, -1e4, 0.0], [-1e4, -1e4, -1e4]], [0, 1, 2, 3])
    np.testing.assert_allclose(d.pmf, [[1, 0, 0], [1 / 3, 1 / 3, 1 / 3]])
    assert np.all(np.isfinite(d.entropy())) and np.all(np.isfinite(d.var()))


@pytest.mark.parametrize(
    "pmf, edges, match",
    [
        ([0.5, 0.5], [0, 1, 2, 3], "K = len\\(edges\\) - 1 = 3"),
        ([0.5, 0.6], [0, 1, 2], "sum to 1"),
        ([1.5, -0.5], [0, 1, 2], "non-negative"),
        ([np.nan, 1.0], [0, 1, 2], "finite"),
        ([0.5, 0.5], [0, 2, 1], "strictly increasing"),
    ],
)
def test_bad_input(pmf, edges, match):
    with pytest.raises(ValueError, match=match):
        BinnedDistribution(pmf, edges)


def test_bad_levels_and_quantiles():
    d = _random_dist(1)
    for c in (0.0, 1.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="confidence_level must be in"):
            d.interval(c)
    with pytest.raises(ValueError, match="probabilities in"):
        d.ppf(1.2)
    with pytest.raises(ValueError, match="finite"):
        BinnedDistribution.from_logits([np.inf, 0.0], [0, 1, 2])


def test_batch_shapes():
    d = _random_dist(2, shape=(3, 4, 5))
    assert d.mean().shape == (3, 4, 5)
    assert d.cdf(0.5).shape == (3, 4, 5)
    assert d.ppf(np.full((3, 4, 5), 0.3)).shape == (3, 4, 5)
    lo, hi = d.interval(0.9, interpolate=True)
    assert lo.shape == hi.shape == (3, 4, 5)


# --------------------------------------------------------------- hypothesis properties
dist_strategy = st.builds(
    lambda logits, n_bins, spacing: BinnedDistribution.from_logits(
        logits[:, :n_bins], make_bin_edges(n_bins, 0.0, 10.0, spacing=spacing)
    ),
    arrays(np.float64, (4, 12), elements=st.floats(-30, 30)),
    st.integers(1, 12),
    st.sampled_from(["uniform", "log"]),
)


@settings(max_examples=80, deadline=None)
@given(d=dist_strategy)
def test_moment_properties(d):
    mean, var = d.mean(), d.var()
    assert np.all(mean >= d.edges[0]) and np.all(mean <= d.edges[-1])
    assert np.all(mean >= d.centers[0] - 1e-9) and np.all(mean <= d.centers[-1] + 1e-9)
    assert np.all(var >= 0) and np.all(d.var(within_bin=True) >= var)
    assert np.all(d.entropy() >= -1e-12) and np.all(d.entropy() <= np.log(d.n_bins) + 1e-9)
    assert np.all(d.confidence() >= 1 / d.n_bins - 1e-12)


@settings(max_examples=80, deadline=None)
@given(d=dist_strategy, y=arrays(np.float64, 20, elements=st.floats(-1, 11)))
def test_cdf_properties(d, y):
    ys = np.sort(y)
    F = d.cdf(ys[:, None])  # (20, 4)
    assert np.all(np.diff(F, axis=0) >= -1e-12)
    assert np.all((F >= 0) & (F <= 1))
    np.testing.assert_allclose(d.cdf(d.edges[:, None]).T[:, 1:], np.cumsum(d.pmf, -1), atol=1e-12)
    assert np.all(d.cdf(-1.0) == 0) and np.all(d.cdf(11.0) == 1)


@settings(max_examples=80, deadline=None)
@given(d=dist_strategy, q=arrays(np.float64, 15, elements=st.floats(0, 1)))
def test_ppf_cdf_consistency(d, q):
    qs = np.sort(q)[:, None]
    y = d.ppf(qs)  # (15, 4)
    assert np.all(np.diff(y, axis=0) >= 0)
    assert np.all((y >= d.edges[0]) & (y <= d.edges[-1]))
    np.testing.assert_allclose(d.cdf(y), np.broadcast_to(qs, y.shape), atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(d=dist_strategy)
def test_intervals_nested_and_edge_contains_interpolated(d):
    prev = None
    for c in LEVELS:
        lo, hi = d.interval(c)
        ilo, ihi = d.interval(c, interpolate=True)
        assert np.all(lo <= ilo + 1e-12) and np.all(ihi <= hi + 1e-12)
        assert np.all(lo < hi) and np.all(ilo <= ihi)
        assert np.all(np.isin(lo, d.edges)) and np.all(np.isin(hi, d.edges))
        if prev is not None:
            assert np.all(lo <= prev[0]) and np.all(hi >= prev[1])
            assert np.all(ilo <= prev[2] + 1e-12) and np.all(ihi >= prev[3] - 1e-12)
        prev = (lo, hi, ilo, ihi)


# --------------------------------------------------------------- torch functions
@pytest.mark.parametrize("spacing", ["uniform", "log"])
def test_torch_matches_numpy_on_stereo_layout(spacing):
    rng = np.random.RandomState(3)
    B, K, H, W = 2, 16, 3, 5
    edges = make_bin_edges(K, 0.0, 15.0, spacing=spacing)
    logits = torch.from_numpy(4 * rng.randn(B, K, H, W))  # float64
    d = BinnedDistribution.from_logits(logits.movedim(1, -1).numpy(), edges)
    mean, var = pmf_moments(logits, bin_centers(edges), dim=1)
    np.testing.assert_allclose(mean.numpy(), d.mean(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var.numpy(), d.var(), rtol=1e-10, atol=1e-12)
    _, var_w = pmf_moments(logits, torch.from_numpy(bin_centers(edges)), dim=1, widths=bin_widths(edges))
    np.testing.assert_allclose(var_w.numpy(), d.var(within_bin=True), rtol=1e-10)
    for c in LEVELS:
        lo, hi = pmf_interval(logits, edges, confidence_level=c, dim=1)
        nlo, nhi = d.interval(c)
        np.testing.assert_array_equal(lo.numpy(), nlo)
        np.testing.assert_array_equal(hi.numpy(), nhi)
    np.testing.assert_allclose(pmf_entropy(logits, dim=1).numpy(), d.entropy(), atol=1e-12)
    np.testing.assert_allclose(pmf_confidence(logits, dim=1).numpy(), d.confidence(), rtol=1e-12)


def test_torch_functions_stable_at_extreme_logits():
    K = 64
    edges = torch.from_numpy(make_bin_edges(K, 0.0, 63.0)).float()
    centers = 0.5 * (edges[1:] + edges[:-1])
    logits = (1e4 * torch.randn(2, K, 4, 4, generator=torch.Generator().manual_seed(0))).requires_grad_()
    mean, var = pmf_moments(logits, centers, dim=1)
    ent = pmf_entropy(logits, dim=1)
    conf = pmf_confidence(logits, dim=1)
    (mean.sum() + var.sum() + ent.sum() + conf.sum()).backward()
    for t in (mean, var, ent, conf, logits.grad):
        assert torch.isfinite(t).all()
    assert (var >= 0).all()
    lo, hi = pmf_interval(logits, edges, dim=1)
    assert (lo < hi).all()
    # -inf logits (masked bins): entropy and its gradient stay finite
    masked = torch.tensor([0.0, -float("inf"), 1.0], requires_grad=True)
    e = pmf_entropy(masked)
    e.backward()
    assert torch.isfinite(e) and torch.isfinite(masked.grad).all()


def test_torch_argument_errors():
    logits = torch.zeros(2, 4)
    with pytest.raises(ValueError, match="centers has 3 entries"):
        pmf_moments(logits, torch.zeros(3))
    with pytest.raises(ValueError, match="edges must have shape \\(5,\\)"):
        pmf_interval(logits, torch.arange(4.0))
    with pytest.raises(ValueError, match="dim=2 is out of range"):
        pmf_entropy(logits, dim=2)
    with pytest.raises(TypeError, match="floating-point"):
        pmf_confidence(torch.zeros(2, 4, dtype=torch.long))


def _softmax_moments64(logits, centers, dim, widths=None):
    p = torch.softmax(logits.double(), dim=dim)
    shape = [1] * logits.ndim
    shape[dim] = -1
    c = torch.as_tensor(centers, dtype=torch.float64).reshape(shape)
    mean = (p * c).sum(dim)
    var = (p * (c - mean.unsqueeze(dim)) ** 2).sum(dim)
    if widths is not None:
        var = var + (p * torch.as_tensor(widths, dtype=torch.float64).reshape(shape) ** 2 / 12).sum(dim)
    return mean, var


@pytest.mark.parametrize("case", ["bkhw_sliced", "rows_last", "bins_first_tiled", "vector", "float64"])
def test_pmf_moments_tiled_path_matches_softmax(case, monkeypatch):
    """Without autograd pmf_moments runs tile by tile; it must equal the softmax formulas."""
    import bayesrisk.pmf as dist

    g = torch.Generator().manual_seed(0)
    K = 24
    centers = torch.linspace(0.5, 40.0, K)
    widths = None
    if case == "bkhw_sliced":  # non-contiguous view, as the stereo pipeline's cropped logits
        logits, dim = (6 * torch.randn(2, K, 13, 37, generator=g))[:, :, :11, :30], 1
        widths = torch.rand(K, generator=g) + 0.5
    elif case == "rows_last":
        logits, dim = 8 * torch.randn(300, K, generator=g), -1
    elif case == "bins_first_tiled":  # tiles smaller than a row: chunks along the last axis
        monkeypatch.setattr(dist, "_MOMENT_TILE", 5 * K)
        logits, dim = 3 * torch.randn(K, 4, 23, generator=g), 0
        logits[:, 0, 0] = -float("inf")
        logits[0, 0, 0] = 1.0  # a one-bin PMF among -inf logits: variance 0
    elif case == "vector":
        logits, dim = 1e4 * torch.randn(K, generator=g), 0  # large logits: stable
    else:
        logits, dim = 5 * torch.randn(3, K, 7, dtype=torch.float64, generator=g), 1
    with torch.no_grad():
        mean, var = pmf_moments(logits, centers, dim=dim, widths=widths)
    ref_mean, ref_var = _softmax_moments64(logits, centers, dim % logits.ndim, widths)
    assert mean.shape == ref_mean.shape and mean.dtype == logits.dtype
    tol = 1e-12 if logits.dtype == torch.float64 else 1e-5
    torch.testing.assert_close(mean.double(), ref_mean, rtol=tol, atol=tol * 40)
    torch.testing.assert_close(var.double(), ref_var, rtol=10 * tol, atol=tol * 40)
    if case == "bins_first_tiled":
        assert float(var[0, 0]) == 0.0 and float(mean[0, 0]) == pytest.approx(0.5)


def test_pmf_moments_keeps_the_autograd_path():
    logits = torch.randn(4, 6, requires_grad=True)
    mean, var = pmf_moments(logits, torch.arange(6.0))
    (mean.sum() + var.sum()).backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()


# ------------------------------------------------------------------ point estimates
def test_median_and_mode_stay_on_a_mode_where_the_mean_falls_between():
    import torch

    from bayesrisk.pmf import pmf_median, pmf_point_estimate

    centers = torch.arange(10, dtype=torch.float64)
    p = torch.full((10,), 1e-9, dtype=torch.float64)
    p[1], p[8], p[7] = 0.35, 0.45, 0.2                          # two surfaces: around 1 and around 8
    logits = torch.log(p).reshape(1, 10, 1, 1)
    mean, var = pmf_point_estimate(logits, centers, dim=1)
    mode, risk = pmf_point_estimate(logits, centers, dim=1, estimate="mode", radius=1)
    assert 4 < float(mean) < 6                                   # between the modes
    assert float(mode) == pytest.approx((7 * 0.2 + 8 * 0.45) / 0.65, abs=1e-6)
    # the risk of a point is its expected squared error under the PMF, never below the variance
    expected = float((p / p.sum() * (centers - mode.reshape(())) ** 2).sum())
    assert float(risk) == pytest.approx(expected, rel=1e-6) and float(risk) > float(var)
    # median of the piecewise-uniform density: F crosses 1/2 inside bin 7 ([6.5, 7.5], mass 0.2)
    below = float(p[:7].sum() / p.sum())
    assert float(pmf_median(logits, centers, dim=1)) == pytest.approx(6.5 + (0.5 - below) / float(p[7] / p.sum()),
                                                                         abs=1e-6)


def test_point_estimates_agree_on_a_symmetric_unimodal_pmf_and_keep_shapes():
    import torch

    from bayesrisk.pmf import pmf_point_estimate

    centers = torch.arange(16, dtype=torch.float32) + 0.5
    logits = -0.5 * ((centers.reshape(1, 16, 1, 1) - 7.5) / 1.5) ** 2 + torch.zeros(2, 16, 3, 4)
    mean, var = pmf_point_estimate(logits, centers, dim=1)
    for estimate in ("median", "mode"):
        point, risk = pmf_point_estimate(logits, centers, dim=1, estimate=estimate, radius=3)
        assert point.shape == (2, 3, 4) and risk.shape == (2, 3, 4)
        assert torch.allclose(point, mean, atol=1e-4) and torch.allclose(risk, var, rtol=1e-4)


def test_mode_window_at_the_edge_of_the_bins_and_bad_settings():
    import torch

    from bayesrisk.pmf import pmf_mode_mean, pmf_point_estimate

    logits = torch.log(torch.tensor([0.6, 0.3, 0.1, 1e-9]))
    assert float(pmf_mode_mean(logits, [0.0, 1.0, 2.0, 3.0], radius=2)) == pytest.approx(0.5, abs=1e-6)
    assert float(pmf_mode_mean(logits, [0.0, 1.0, 2.0, 3.0], radius=0)) == 0.0
    with pytest.raises(ValueError, match="radius"):
        pmf_mode_mean(logits, [0.0, 1.0, 2.0, 3.0], radius=-1)
    with pytest.raises(ValueError, match="estimate must be one of"):
        pmf_point_estimate(logits, [0.0, 1.0, 2.0, 3.0], estimate="argmax")
    with pytest.raises(ValueError, match="centers must have shape"):
        pmf_mode_mean(logits, [0.0, 1.0])


def _reference_mode_mean(x, centers, dim, radius):
    """Mode window mean from the softmax, by a mask over the bins (numpy, float64)."""
    p = np.moveaxis(scipy_softmax(x.detach().double().numpy(), axis=dim), dim, -1)
    c = np.asarray(centers, dtype=np.float64)
    top = p.argmax(-1)[..., None]
    inside = np.abs(np.arange(p.shape[-1]) - top) <= radius
    return (p * inside * c).sum(-1) / (p * inside).sum(-1)


@pytest.mark.parametrize("uniform", [True, False])
def test_tiled_mode_paths_match_a_softmax_reference_on_large_and_odd_layouts(uniform):
    import torch

    from bayesrisk.pmf import pmf_mode_mean, pmf_point_estimate

    torch.manual_seed(0)
    for shape, dim in [((2, 40, 30, 50), 1), ((5, 3000, 2), 0), ((3, 7), 1)]:
        x = torch.randn(*shape, dtype=torch.float64) * 4
        K = shape[dim]
        centers = torch.linspace(0.0, 10.0, K, dtype=torch.float64)
        if not uniform:  # uneven centres: the window gathers them instead of using the spacing
            centers = centers + 0.3 * torch.rand(K, dtype=torch.float64) * (10.0 / K)
            centers, _ = centers.sort()
        for radius in (0, 2, 50):
            ref = _reference_mode_mean(x, centers.numpy(), dim, radius)
            with torch.no_grad():  # the tiled CPU paths: fused with the moments, and the window alone
                fused, _ = pmf_point_estimate(x, centers, dim=dim, estimate="mode", radius=radius)
                alone = pmf_point_estimate(x, centers, dim=dim, estimate="mode", radius=radius, return_risk=False)
            assert torch.equal(fused, alone)
            np.testing.assert_allclose(fused.numpy(), ref, rtol=1e-9, atol=1e-9)
            # logits that require grad take the untiled path: same values
            untiled = pmf_mode_mean(x.clone().requires_grad_(True), centers, dim=dim, radius=radius)
            np.testing.assert_allclose(untiled.numpy(), ref, rtol=1e-9, atol=1e-9)
    x32 = torch.randn(2, 64, 9, 11) * 3  # float32 logits, as the stereo network's
    c32 = torch.arange(64.0) * 0.5 + 0.25
    ref = _reference_mode_mean(x32, c32.numpy(), 1, 8)
    np.testing.assert_allclose(pmf_mode_mean(x32, c32, dim=1, radius=8).numpy(), ref, atol=2e-5)


def test_point_estimate_without_risk_is_the_point_of_each_estimate():
    import torch

    from bayesrisk.pmf import pmf_point_estimate

    torch.manual_seed(1)
    x = torch.randn(3, 12, 5, dtype=torch.float64)
    centers = torch.arange(12.0, dtype=torch.float64)
    for estimate in ("mean", "median", "mode"):
        point, _ = pmf_point_estimate(x, centers, dim=1, estimate=estimate, radius=2)
        alone = pmf_point_estimate(x, centers, dim=1, estimate=estimate, radius=2, return_risk=False)
        assert torch.is_tensor(alone) and alone.shape == (3, 5)
        torch.testing.assert_close(alone, point, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ numpy point estimates
@pytest.mark.parametrize("radius", [0, 1, 4, 100])
def test_numpy_point_estimates_match_the_torch_functions(radius):
    from bayesrisk.pmf import pmf_median, pmf_mode_mean, pmf_point_estimate

    rng = np.random.RandomState(5)
    K = 12
    edges = make_bin_edges(K, -3.0, 9.0)  # uniform: the torch median's midpoint bins are the real ones
    logits = 3 * rng.randn(4, 5, K)
    logits[..., rng.rand(K) < 0.2] -= 50.0
    d = BinnedDistribution.from_logits(logits, edges)
    t = torch.from_numpy(logits)
    centers = bin_centers(edges)
    np.testing.assert_allclose(d.median(), pmf_median(t, centers).numpy(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(d.mode_mean(radius), pmf_mode_mean(t, centers, radius=radius).numpy(),
                               rtol=1e-10, atol=1e-10)
    for estimate in ("mean", "median", "mode"):
        point, risk = pmf_point_estimate(t, centers, estimate=estimate, radius=radius,
                                         widths=bin_widths(edges))
        mine = d.point(estimate, radius=radius)
        assert mine.shape == (4, 5)
        np.testing.assert_allclose(mine, point.numpy(), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(d.risk(mine, within_bin=True), risk.numpy(), rtol=1e-9, atol=1e-10)


def test_numpy_median_uses_the_real_edges_of_uneven_bins():
    d = BinnedDistribution([0.2, 0.2, 0.6], edges=[0.0, 1.0, 2.0, 12.0])  # batch shape ()
    assert d.median().shape == ()
    # F(2) = 0.4; the remaining 0.1 of mass is 1/6 of bin [2, 12]
    assert float(d.median()) == pytest.approx(2.0 + 10.0 / 6.0)
    np.testing.assert_array_equal(d.median(), d.ppf(0.5))
    assert float(d.cdf(d.median())) == pytest.approx(0.5)


def test_risk_of_the_mean_is_the_variance_and_mode_edges_and_ties():
    d = _random_dist(2, shape=(3, 4))
    np.testing.assert_array_equal(d.risk(d.mean()), d.var())
    np.testing.assert_array_equal(d.risk(d.mean(), within_bin=True), d.var(within_bin=True))
    np.testing.assert_array_equal(d.point(), d.mean())
    for estimate in ("median", "mode"):
        point = d.point(estimate, radius=1)
        risk = d.risk(point)
        np.testing.assert_allclose(risk, d.var() + (d.mean() - point) ** 2, rtol=1e-10)
        assert np.all(risk >= d.var() - 1e-12)
    # the window is cut at the first bin; the first maximum wins a tie; a radius over K is all bins
    e = BinnedDistribution([[0.6, 0.3, 0.1, 0.0], [0.4, 0.1, 0.1, 0.4]], edges=np.arange(5.0) - 0.5)
    np.testing.assert_allclose(e.mode_mean(radius=2), [0.5, (0.1 + 0.2) / 0.6])
    np.testing.assert_array_equal(e.mode_mean(radius=0), [0.0, 0.0])
    np.testing.assert_allclose(e.mode_mean(radius=10**9), e.mean())
    # risk broadcasts a point against the batch
    np.testing.assert_allclose(e.risk(0.0), e.pmf @ e.centers**2)


@pytest.mark.parametrize("radius", [-1, 1.5, True, "2", None])
def test_numpy_point_estimate_bad_settings(radius):
    d = _random_dist(0)
    with pytest.raises(ValueError, match="radius must be an int >= 0"):
        d.point("mode", radius=radius)
    with pytest.raises(ValueError, match="estimate must be one of"):
        d.point("argmax")


@settings(max_examples=60, deadline=None)
@given(d=dist_strategy, radius=st.integers(0, 12))
def test_point_estimate_properties(d, radius):
    var = d.var(within_bin=True)
    for estimate in ("mean", "median", "mode"):
        point = d.point(estimate, radius=radius)
        assert point.shape == d.shape
        assert np.all(point >= d.edges[0]) and np.all(point <= d.edges[-1])
        assert np.all(d.risk(point, within_bin=True) >= var * (1 - 1e-9) - 1e-12)
    np.testing.assert_allclose(d.cdf(d.median()), 0.5, atol=1e-9)


# --------------------------------------------------------------------------- torch PMF statistics: properties and extreme logits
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
