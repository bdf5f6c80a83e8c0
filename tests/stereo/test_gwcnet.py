"""Fast tests of the GwcNet stereo model (bayesrisk.stereo.models)."""
import json
import math

import numpy as np
import pytest
import torch

from bayesrisk.stereo.models import GwcNet, GwcNetConfig, disparity_centers, soft_argmin
from bayesrisk.stereo.models.cost_volume import (build_cost_volume, concat_volume,
                                                 groupwise_correlation)

H, W = 64, 128


@pytest.fixture(autouse=True)
def _threads():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(old)


def _pair(b=1, h=H, w=W):
    return torch.rand(b, 3, h, w), torch.rand(b, 3, h, w)


def _model(preset="small", **kw):
    kw.setdefault("max_disp", 32)
    return GwcNet(GwcNetConfig.preset(preset, **kw))


# -- cost volumes ------------------------------------------------------------------------------
def test_groupwise_correlation_matches_definition_and_methods_agree():
    left, right = torch.randn(2, 12, 5, 9), torch.randn(2, 12, 5, 9)
    vol = groupwise_correlation(left, right, 4, 3)
    assert vol.shape == (2, 3, 4, 5, 9)
    for i in range(4):
        ref = (left[..., i:] * right[..., : 9 - i]).view(2, 3, 4, 5, 9 - i).mean(2)
        torch.testing.assert_close(vol[:, :, i, :, i:], ref)
        assert torch.all(vol[:, :, i, :, :i] == 0)
    torch.testing.assert_close(groupwise_correlation(left, right, 4, 3, method="unfold"), vol)
    with pytest.raises(ValueError):
        groupwise_correlation(left, right, 4, 5)


def test_concat_volume_and_combination():
    left, right = torch.randn(1, 2, 3, 6), torch.randn(1, 2, 3, 6)
    vol = concat_volume(left, right, 3)
    assert vol.shape == (1, 4, 3, 3, 6)
    torch.testing.assert_close(vol[:, 2:, 2, :, 2:], right[..., :4])
    torch.testing.assert_close(vol[:, :2, 2, :, 2:], left[..., 2:])
    both = build_cost_volume(left, right, 3, 2, left, right)
    assert both.shape == (1, 2 + 4, 3, 3, 6)


# -- shapes, heads, embeddings -----------------------------------------------------------------
@pytest.mark.parametrize("preset,n_heads,emb", [("small", 2, 16 * 8), ("paper", 4, 32 * 8)])
def test_forward_shapes_train_and_eval(preset, n_heads, emb):
    model = _model(preset)
    assert model.size_multiple == 16 and model.embedding_dim == emb
    assert len(model.heads_weights) == n_heads
    left, right = _pair()
    out = model.train()(left, right)
    assert len(out["logits"]) == n_heads
    assert all(t.shape == (1, 32, H, W) for t in out["logits"])
    assert out["embedding"].shape == (1, emb, H // 4, W // 4)
    assert "disparity" not in out
    model.eval()
    with torch.no_grad():
        out = model(left, right)
        assert len(out["logits"]) == 1 and out["logits"][0].shape == (1, 32, H, W)
        assert out["embedding"].shape == (1, emb, H // 4, W // 4)
        assert len(model(left, right, all_heads=True)["logits"]) == n_heads


def test_embedding_dims_of_presets():
    assert GwcNetConfig.preset("paper").embedding_dim == 32 * 48
    assert GwcNetConfig.preset("paper", max_disp=64).embedding_dim == 32 * 16
    assert GwcNetConfig.preset("paper", embedding_channels=512).embedding_dim == 512
    assert GwcNetConfig.preset("small").embedding_dim == 16 * 16
    assert GwcNetConfig.preset("paper", embedding="logits").embedding_dim == 48
    with pytest.raises(ValueError):
        GwcNetConfig.preset("paper", embedding_channels=100)


@pytest.mark.parametrize("kw,emb", [(dict(embedding="logits"), 8),
                                    (dict(embedding_channels=32), 32)])
def test_embedding_options(kw, emb):
    model = _model(**kw).eval()
    with torch.no_grad():
        out = model(*_pair())
    assert model.embedding_dim == emb and out["embedding"].shape == (1, emb, H // 4, W // 4)


def test_ordinal_pmf_and_regression_disparity():
    left, right = _pair()
    torch.manual_seed(1)
    ordinal = _model().eval()
    torch.manual_seed(1)
    regression = _model(head="regression").eval()
    with torch.no_grad():
        lo = ordinal(left, right)["logits"][-1]
        out = regression(left, right)
    pmf = torch.softmax(lo, dim=1)
    torch.testing.assert_close(pmf.sum(1), torch.ones(1, H, W))
    disp = out["disparity"][-1]
    assert disp.shape == (1, H, W) and len(out["disparity"]) == len(out["logits"]) == 1
    assert disp.min() >= 0 and disp.max() <= 32
    # same weights -> same logits; soft-argmin is the PMF mean over centres k + 0.5
    torch.testing.assert_close(out["logits"][-1], lo)
    mean = (pmf * disparity_centers(32).view(1, -1, 1, 1)).sum(1)
    torch.testing.assert_close(disp, mean)
    torch.testing.assert_close(soft_argmin(lo), mean)


def test_gradients_flow_to_every_parameter():
    model = _model(head="regression").train()
    out = model(*_pair())
    loss = sum(w * d.mean() for w, d in zip(model.heads_weights, out["disparity"]))
    loss = loss + out["embedding"].mean()
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing
    assert model.feature.stem[0][0].weight.grad.abs().sum() > 0


# -- config and validation ---------------------------------------------------------------------
def test_config_round_trip_and_validation():
    cfg = GwcNetConfig.preset("small", max_disp=48, head="regression", dropout=0.1)
    back = GwcNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and GwcNet(back).config == cfg
    assert GwcNetConfig.preset("paper").head_weights == (0.5, 0.5, 0.7, 1.0)
    with pytest.raises(ValueError):
        GwcNetConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    for bad in (dict(max_disp=40), dict(num_groups=7), dict(head="x"), dict(embedding="x"),
                dict(head_weights=(1.0,))):
        with pytest.raises(ValueError):
            GwcNetConfig.preset("small", **bad)
    with pytest.raises(ValueError):
        GwcNetConfig.preset("nope")


def test_bad_inputs_raise():
    model = _model().eval()
    left, right = _pair()
    bad = [(left[:, :2], right[:, :2]), (left[0], right[0]), (left, right[..., :112]),
           (left[..., :60, :], right[..., :60, :]), (left, (right * 255).to(torch.uint8))]
    for a, b in bad:
        with pytest.raises(ValueError):
            model(a, b)


def test_mc_dropout_stochastic_only_when_enabled():
    left, right = _pair()
    model = _model(dropout=0.3, mc_dropout=True).eval()
    with torch.no_grad():
        a, b = model(left, right)["logits"][-1], model(left, right)["logits"][-1]
        assert not torch.allclose(a, b)
        model.set_mc_dropout(False)
        a, b = model(left, right)["logits"][-1], model(left, right)["logits"][-1]
        torch.testing.assert_close(a, b, rtol=0, atol=0)


# -- learning ----------------------------------------------------------------------------------
def _shifted_pair(shift=6, h=64, w=96):
    """Random-dot pair with constant disparity: left[x] = right[x - shift]."""
    g = torch.Generator().manual_seed(0)
    dots = torch.rand(1, 1, h // 2, (w + shift) // 2 + 1, generator=g)
    texture = torch.nn.functional.interpolate(dots, scale_factor=2, mode="nearest")
    texture = texture[..., : w + shift].repeat(1, 3, 1, 1)
    return texture[..., :w].contiguous(), texture[..., shift: shift + w].contiguous()


@pytest.mark.parametrize("head", ["ordinal", "regression"])
def test_small_preset_overfits_one_pair(head):
    shift = 6
    left, right = _shifted_pair(shift)
    target = torch.full((1, 64, 96), float(shift))
    valid = torch.zeros_like(target, dtype=torch.bool)
    valid[..., shift:] = True
    model = _model(head=head).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    try:
        from bayesrisk.bins import make_bin_edges
        from bayesrisk.losses import ordinal_regression_loss
        edges = torch.as_tensor(make_bin_edges(32, 0, 32), dtype=torch.float32)
    except ImportError:
        ordinal_regression_loss = None
    label = torch.full_like(target, shift - 1, dtype=torch.long)   # bin (5, 6] holds d = 6

    def loss_fn(out):
        total = 0.0
        for i, (w, lg) in enumerate(zip(model.heads_weights, out["logits"])):
            if head == "regression":
                d = out["disparity"][i]
                term = torch.nn.functional.smooth_l1_loss(d[valid], target[valid])
            elif ordinal_regression_loss is not None:
                term = ordinal_regression_loss(lg, target, edges, dim=1, mask=valid)
            else:
                ce = torch.nn.functional.cross_entropy(lg, label, reduction="none")
                term = ce[valid].mean()
            total = total + w * term
        return total

    losses = []
    for _ in range(20):
        loss = loss_fn(model(left, right))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-3:]) / 3 < 0.5 * sum(losses[:3]) / 3, losses


# -- bins: default path, K uniform / log bins --------------------------------------------------
def _final_costs_and_logits(model, left, right):
    """The final classifier's 1/4-grid costs (by a forward hook) and the model's final logits."""
    seen = {}
    hook = model.classifiers[-1].register_forward_hook(lambda m, i, o: seen.setdefault("costs", o))
    try:
        with torch.no_grad():
            logits = model(left, right)["logits"][-1]
    finally:
        hook.remove()
    return seen["costs"], logits


@pytest.mark.parametrize("n_bins", [None, 32])
def test_default_bins_keep_the_trilinear_upsampling_bit_for_bit(n_bins):
    torch.manual_seed(3)
    model = _model(n_bins=n_bins).eval()
    assert model.config.uses_default_bins and model.head.edges is None and model.num_bins == 32
    left, right = _pair(h=32, w=64)
    costs, logits = _final_costs_and_logits(model, left, right)
    # the head before n_bins existed: trilinear upsampling of the costs to max_disp planes
    old = torch.nn.functional.interpolate(costs.unsqueeze(1), size=(32, 32, 64), mode="trilinear",
                                          align_corners=False).squeeze(1)
    assert torch.equal(logits, old)
    torch.manual_seed(3)
    other = _model(n_bins=None if n_bins else 32).eval()   # the other spelling of the default
    assert torch.equal(other(left, right)["logits"][-1], logits)


def test_bin_centre_sampling_is_the_trilinear_interpolant():
    from bayesrisk.bins import make_bin_edges
    from bayesrisk.stereo.models.heads import OrdinalHead, cost_sample_positions, upsample_costs

    costs = torch.randn(2, 8, 8, 16)
    # generic path at the default bins: same values as trilinear upsampling (rounding only)
    generic = OrdinalHead(32, make_bin_edges(32, 0, 32))
    torch.testing.assert_close(generic(costs, (32, 64))["logits"], upsample_costs(costs, (32, 32, 64)),
                               rtol=0, atol=1e-5)
    # disparity d reads plane (d - 2) / 4, clamped to [0, D4 - 1]
    lower, upper, frac = cost_sample_positions(torch.tensor([0.5, 2.0, 7.0, 29.0, 31.5]), 8)
    assert lower.tolist() == [0, 0, 1, 6, 7] and upper.tolist() == [1, 1, 2, 7, 7]
    torch.testing.assert_close(frac, torch.tensor([0.0, 0.0, 0.25, 0.75, 0.0]))
    # uniform 2-px bins: the interpolant at the centres 2k + 1, plus log 2 (a constant). The
    # interpolant is linear between its knots at 4j + 2 px, so C(2k + 1) is the mean of the
    # default channels 2k and 2k + 1 (centres 2k + 0.5 and 2k + 1.5, never on either side of a knot)
    coarse = OrdinalHead(32, make_bin_edges(16, 0, 32))(costs, (32, 64))["logits"]
    one_px = upsample_costs(costs, (32, 32, 64))
    torch.testing.assert_close(coarse - math.log(2.0), 0.5 * (one_px[:, 0::2] + one_px[:, 1::2]),
                               rtol=0, atol=1e-5)


@pytest.mark.parametrize("spacing", ["uniform", "log"])
def test_k_bins_shapes_state_dict_and_gradients(spacing):
    from bayesrisk.bins import make_bin_edges

    model = _model(n_bins=8, bin_spacing=spacing).train()
    assert model.num_bins == 8 and not model.config.uses_default_bins
    np.testing.assert_array_equal(model.config.bin_edges(), make_bin_edges(8, 0, 32, spacing))
    np.testing.assert_array_equal(model.head.edges, model.config.bin_edges())
    # the bins are derived from the config, so the weights are interchangeable with the default model
    assert model.state_dict().keys() == _model().state_dict().keys()
    left, right = _pair(h=32, w=64)
    out = model(left, right)
    assert [tuple(t.shape) for t in out["logits"]] == [(1, 8, 32, 64)] * len(model.heads_weights)
    loss = sum(w * lg.logsumexp(1).mean() for w, lg in zip(model.heads_weights, out["logits"]))
    (loss + out["embedding"].mean()).backward()
    assert not [n for n, p in model.named_parameters() if p.grad is None]


def test_bin_config_round_trip_and_validation():
    cfg = GwcNetConfig.preset("small", max_disp=64, n_bins=32, bin_spacing="log")
    assert GwcNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    old = GwcNetConfig.preset("small").to_dict()
    del old["n_bins"], old["bin_spacing"]          # a config saved before the bins options
    back = GwcNetConfig.from_dict(old)
    assert back.n_bins is None and back.bin_spacing == "uniform" and back.uses_default_bins
    assert GwcNetConfig.preset("small", n_bins=64).uses_default_bins
    assert not GwcNetConfig.preset("small", n_bins=64, bin_spacing="log").uses_default_bins
    for bad, match in ((dict(n_bins=1), "n_bins"), (dict(n_bins=8.0), "n_bins"), (dict(n_bins=True), "n_bins"),
                       (dict(bin_spacing="linear"), "bin_spacing"),
                       (dict(head="regression", n_bins=32), "regression"),
                       (dict(head="regression", bin_spacing="log"), "regression")):
        with pytest.raises(ValueError, match=match):
            GwcNetConfig.preset("small", **bad)
