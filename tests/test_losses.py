import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bayesrisk.bins import make_bin_edges
from bayesrisk.losses import laplace_nll_loss, ordinal_regression_loss, smooth_l1_loss, tsud_mask

torch.set_num_threads(1)


def _naive_or_loss(logits, target, edges):
    """Literal docs/algorithms.md formula with probabilities (fine for moderate logits)."""
    p = torch.softmax(logits, -1)
    F = p.cumsum(-1)[..., :-1]
    z = (target[..., None] <= edges[1:-1]).to(logits.dtype)
    return -(z * F.log() + (1 - z) * (1 - F).log()).mean(-1)


def test_matches_naive_formula_float64():
    g = torch.Generator().manual_seed(0)
    K = 12
    edges = torch.from_numpy(make_bin_edges(K, 0.0, 6.0))
    logits = 2 * torch.randn(30, K, generator=g, dtype=torch.float64)
    target = 7 * torch.rand(30, generator=g, dtype=torch.float64) - 0.5
    ours = ordinal_regression_loss(logits, target, edges, reduction="none")
    torch.testing.assert_close(ours, _naive_or_loss(logits, target, edges), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(ordinal_regression_loss(logits, target, edges), ours.mean())
    torch.testing.assert_close(ordinal_regression_loss(logits, target, edges, reduction="sum"), ours.sum())


def test_dim_argument_stereo_layout():
    g = torch.Generator().manual_seed(1)
    B, K, H, W = 2, 8, 3, 4
    edges = make_bin_edges(K, 0.0, 8.0)
    logits = torch.randn(B, K, H, W, generator=g)
    target = 8 * torch.rand(B, H, W, generator=g)
    a = ordinal_regression_loss(logits, target, edges, dim=1, reduction="none")
    b = ordinal_regression_loss(logits.movedim(1, -1), target, edges, dim=-1, reduction="none")
    assert a.shape == (B, H, W)
    torch.testing.assert_close(a, b)


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(2)
    K = 6
    edges = torch.from_numpy(make_bin_edges(K, 0.0, 1.0))
    logits = torch.randn(2, K, 3, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.rand(2, 3, generator=g, dtype=torch.float64) * 1.2 - 0.1
    mask = torch.rand(2, 3, generator=g) > 0.3
    for reduction in ("none", "mean", "sum"):
        assert torch.autograd.gradcheck(
            lambda x: ordinal_regression_loss(x, target, edges, dim=1, mask=mask, reduction=reduction),
            (logits,),
        )


@pytest.mark.parametrize("K", [2, 7, 256])
@pytest.mark.parametrize("scale", [1e4, -1e4])
def test_finite_at_extreme_logits(K, scale):
    g = torch.Generator().manual_seed(K)
    edges = make_bin_edges(K, 0.0, float(K))
    logits = (scale * torch.randn(16, K, generator=g)).requires_grad_()  # float32
    target = (K + 4) * torch.rand(16, generator=g) - 2
    loss = ordinal_regression_loss(logits, target, edges, reduction="none")
    loss.sum().backward()
    assert torch.isfinite(loss).all() and (loss >= 0).all()
    assert torch.isfinite(logits.grad).all()
    # saturated constant logits, all mass on one bin, in both directions
    for fill in (1e4, -1e4):
        sat = torch.full((3, K), -abs(fill))
        sat[:, 0] = fill
        sat.requires_grad_()
        out = ordinal_regression_loss(sat, torch.tensor([0.1, K / 2, K - 0.1]), edges)
        out.backward()
        assert torch.isfinite(out) and torch.isfinite(sat.grad).all()


def test_confident_correct_prediction_has_small_loss():
    edges = torch.tensor([0.0, 1.0, 2.0, 3.0])
    logits = torch.tensor([[20.0, -20.0, -20.0], [-20.0, 20.0, -20.0], [-20.0, -20.0, 20.0]])
    assert float(ordinal_regression_loss(logits, torch.tensor([0.5, 1.5, 2.5]), edges)) < 1e-6
    # wrong bin: large loss
    assert float(ordinal_regression_loss(logits, torch.tensor([2.5, 0.5, 0.5]), edges)) > 10


def test_out_of_range_targets_behave_as_clipped():
    g = torch.Generator().manual_seed(3)
    edges = make_bin_edges(5, 0.0, 5.0)
    logits = torch.randn(4, 5, generator=g)
    out = torch.tensor([-3.0, -0.1, 5.2, 1e6])
    clipped = torch.tensor([0.0, 0.0, 5.0, 5.0])
    torch.testing.assert_close(
        ordinal_regression_loss(logits, out, edges, reduction="none"),
        ordinal_regression_loss(logits, clipped, edges, reduction="none"),
    )


def test_mask_semantics_and_nan_targets():
    g = torch.Generator().manual_seed(4)
    edges = make_bin_edges(6, 0.0, 6.0)
    logits = torch.randn(10, 6, generator=g, requires_grad=True)
    target = 6 * torch.rand(10, generator=g)
    target[::3] = float("nan")
    mask = torch.isfinite(target)
    per = ordinal_regression_loss(logits, target, edges, mask=mask, reduction="none")
    assert (per[~mask] == 0).all()
    mean = ordinal_regression_loss(logits, target, edges, mask=mask)
    torch.testing.assert_close(mean, per[mask].mean())
    mean.backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[~mask] == 0).all()
    empty = ordinal_regression_loss(logits, target, edges, mask=torch.zeros(10, dtype=torch.bool))
    assert float(empty.detach()) == 0.0


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        (dict(logits=torch.zeros(3, 1), target=torch.zeros(3), edges=[0, 1]), ValueError, "K >= 2"),
        (dict(logits=torch.zeros(3, 4), target=torch.zeros(4), edges=np.arange(5.0)), ValueError, "target must have"),
        (dict(logits=torch.zeros(3, 4), target=torch.zeros(3), edges=np.arange(4.0)), ValueError, "edges must have shape"),
        (dict(logits=torch.zeros(3, 4), target=torch.zeros(3), edges=np.arange(5.0), reduction="avg"), ValueError, "reduction"),
        (dict(logits=torch.zeros(3, 4), target=torch.zeros(3), edges=np.arange(5.0), mask=torch.ones(3)), TypeError, "boolean"),
        (dict(logits=torch.zeros(3, 4, dtype=torch.long), target=torch.zeros(3), edges=np.arange(5.0)), TypeError, "floating"),
        (dict(logits=torch.zeros(3, 4), target=torch.zeros(3), edges=np.arange(5.0), dim=3), ValueError, "dim=3"),
    ],
)
def test_or_loss_errors(kwargs, err, match):
    with pytest.raises(err, match=match):
        ordinal_regression_loss(**kwargs)


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    K=st.integers(2, 64),
    scale=st.sampled_from([1e-3, 1.0, 30.0, 1e4]),
)
def test_or_loss_nonnegative_and_finite(seed, K, scale):
    g = torch.Generator().manual_seed(seed)
    logits = scale * torch.randn(5, K, generator=g)
    target = 1.5 * torch.rand(5, generator=g) - 0.25
    loss = ordinal_regression_loss(logits, target, make_bin_edges(K, 0.0, 1.0), reduction="none")
    assert torch.isfinite(loss).all() and (loss >= 0).all()


# --------------------------------------------------------------- smooth-L1 and Laplace
def test_smooth_l1_matches_torch_and_masks_nan():
    g = torch.Generator().manual_seed(5)
    pred = torch.randn(20, generator=g, requires_grad=True)
    target = 3 * torch.randn(20, generator=g)
    ref = torch.nn.functional.smooth_l1_loss(pred, target)
    torch.testing.assert_close(smooth_l1_loss(pred, target), ref)
    target[:5] = float("nan")
    mask = torch.isfinite(target)
    loss = smooth_l1_loss(pred, target, mask=mask)
    loss.backward()
    torch.testing.assert_close(loss, torch.nn.functional.smooth_l1_loss(pred[5:], target[5:]))
    assert torch.isfinite(pred.grad).all() and (pred.grad[:5] == 0).all()
    assert float(smooth_l1_loss(torch.tensor([0.0, 3.0]), torch.tensor([0.5, 0.0]))) == 1.3125


def test_laplace_nll_value_and_mask():
    pred = torch.tensor([1.0, 0.0, 2.0], requires_grad=True)
    log_sigma = torch.tensor([0.0, np.log(2.0), 0.0], requires_grad=True)
    target = torch.tensor([3.0, 1.0, float("nan")])
    mask = torch.tensor([True, True, False])
    per = laplace_nll_loss(pred, log_sigma, target, mask=mask, reduction="none")
    torch.testing.assert_close(per, torch.tensor([2.0, 0.5 + np.log(2.0), 0.0]))
    loss = laplace_nll_loss(pred, log_sigma, target, mask=mask)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and torch.isfinite(log_sigma.grad).all()
    with pytest.raises(ValueError, match="same shape"):
        laplace_nll_loss(pred, log_sigma[:2], target)


# --------------------------------------------------------------- TSUD
def test_tsud_mask_matches_numpy_quantile():
    g = torch.Generator().manual_seed(6)
    u = torch.rand(4, 9, 11, generator=g)
    valid = torch.rand(4, 9, 11, generator=g) > 0.3
    for q in (0.1, 0.5, 0.9, 0.95):
        keep = tsud_mask(u, valid, q)
        thr = np.quantile(u[valid].numpy(), q)
        expected = valid & (u <= torch.tensor(thr, dtype=u.dtype))
        assert torch.equal(keep, expected)
        assert not keep[~valid].any()
        assert abs(keep.sum().item() / valid.sum().item() - q) < 0.02


def test_tsud_mask_edge_cases():
    u = torch.tensor([1.0, float("nan"), 3.0, 2.0], requires_grad=True)
    keep = tsud_mask(u, None, 1.0)
    assert keep.tolist() == [True, False, True, True]
    assert not keep.requires_grad
    none_valid = tsud_mask(u, torch.zeros(4, dtype=torch.bool), 0.5)
    assert not none_valid.any()
    assert tsud_mask(torch.tensor([5.0]), None, 0.5).tolist() == [True]
    for q in (0.0, 1.5, -1):
        with pytest.raises(ValueError, match="quantile must be in"):
            tsud_mask(u, None, q)
    with pytest.raises(ValueError, match="valid must have"):
        tsud_mask(u, torch.ones(3, dtype=torch.bool), 0.5)
