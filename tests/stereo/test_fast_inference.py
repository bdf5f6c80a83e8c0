"""The fast inference path (``inference_path="fast"``, ``run_network(..., fast=True)``): folded
batch norms and separable x4 upsampling give the reference maps up to float rounding."""
import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bayesrisk.stereo.inference import inference_copy, run_network
from bayesrisk.stereo.models import GwcNet, GwcNetConfig
from bayesrisk.stereo.models.fold import fold_batch_norms
from bayesrisk.stereo.models.heads import upsample_costs, upsample_costs_x4
from bayesrisk.stereo.synthetic import SyntheticStereo


def _randomised_net(seed=0, **overrides):
    """A small GwcNet whose batch norms have non-trivial running statistics and affine terms."""
    torch.manual_seed(seed)
    net = GwcNet(GwcNetConfig.preset("small", max_disp=32, **overrides))
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return net.eval()


def _assert_close(got, ref, rel=1e-5):
    """Equal up to float rounding: max |diff| <= rel * max |ref| (folded sums round differently)."""
    torch.testing.assert_close(got, ref, rtol=0, atol=rel * max(float(ref.abs().max()), 1.0))


@pytest.fixture(scope="module")
def pair():
    s = SyntheticStereo(1, height=101, width=77, max_disp=16, seed=3)[0]  # padded to 112 x 80
    return s["left"][None], s["right"][None]


def test_separable_x4_upsampling_is_the_trilinear_one():
    torch.manual_seed(0)
    for shape in [(2, 8, 6, 10), (1, 1, 1, 3), (1, 4, 5, 1)]:
        costs = torch.randn(shape) * 10
        ref = upsample_costs(costs, tuple(4 * n for n in shape[1:]))
        torch.testing.assert_close(upsample_costs_x4(costs), ref, rtol=0, atol=1e-5)


def test_folded_network_gives_the_reference_outputs_and_leaves_the_model_alone(pair):
    net = _randomised_net()
    state = {k: v.clone() for k, v in net.state_dict().items()}
    folded = fold_batch_norms(net)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in folded.modules())
    assert any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in net.modules())
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())
    left, right = (F.pad(t, (0, 3, 0, 11), mode="replicate") for t in pair)
    with torch.no_grad():
        ref, got = net(left, right), folded(left, right)
    _assert_close(got["logits"][-1], ref["logits"][-1])
    _assert_close(got["embedding"], ref["embedding"])


@pytest.mark.parametrize("limit", [None, 80 * 80], ids=["one pass", "strips of 80 rows"])
def test_run_network_fast_matches_the_reference(pair, limit):
    net = _randomised_net(1)
    left, right = pair
    ref = run_network(net, left, right, max_forward_pixels=limit)
    fast = run_network(net, left, right, max_forward_pixels=limit, fast=True)
    assert fast.logits[-1].shape == ref.logits[-1].shape == (1, 32, 101, 77)
    assert fast.embedding.shape == ref.embedding.shape
    _assert_close(fast.logits[-1], ref.logits[-1])
    _assert_close(fast.embedding, ref.embedding)


def test_inference_copy_is_cached_and_follows_the_weights_and_mc_dropout(pair):
    net = _randomised_net(2, dropout=0.3)
    first = inference_copy(net)
    assert inference_copy(net) is first and first is not net
    assert first.head.separable_upsampling and not net.head.separable_upsampling
    with torch.no_grad():                                   # an in-place update (as an optimiser step)
        net.classifiers[-1].body[-1].weight.mul_(2.0)
    second = inference_copy(net)
    assert second is not first
    left, right = pair
    _assert_close(run_network(net, left, right, fast=True).logits[-1], run_network(net, left, right).logits[-1])
    net.set_mc_dropout(True)
    drops = [m for m in inference_copy(net).modules() if type(m).__name__ == "MCDropout"]
    assert drops and all(m.mc_dropout for m in drops)
    net.set_mc_dropout(False)
    assert not any(m.mc_dropout for m in inference_copy(net).modules() if type(m).__name__ == "MCDropout")


def test_k_bins_head_keeps_its_sampling(pair):
    net = _randomised_net(3, n_bins=8, bin_spacing="log")
    left, right = pair
    _assert_close(run_network(net, left, right, fast=True).logits[-1], run_network(net, left, right).logits[-1])


def test_pipeline_fast_path_gives_the_reference_maps(tiny_pipeline, tiny_stereo):
    fast = copy.copy(tiny_pipeline)         # shares the network; the session fixture stays untouched
    fast.set_params(inference_path="fast")
    s = tiny_stereo[0]
    ref, got = tiny_pipeline.predict(s["left"], s["right"]), fast.predict(s["left"], s["right"])
    np.testing.assert_allclose(got.disparity, ref.disparity, rtol=0, atol=1e-3)
    np.testing.assert_allclose(got.data_uncertainty, ref.data_uncertainty, rtol=0, atol=1e-3)
    np.testing.assert_allclose(got.model_uncertainty, ref.model_uncertainty, rtol=1e-3,
                               atol=1e-3 * float(ref.model_uncertainty.max()))
    np.testing.assert_allclose(fast.predict_disparity(s["left"], s["right"]), ref.disparity, rtol=0, atol=1e-3)
    assert tiny_pipeline.inference_path == "reference"


def test_bad_inference_path_is_named(tiny_pipeline, tiny_stereo):
    bad = copy.copy(tiny_pipeline)
    bad.set_params(inference_path="onnxruntime")
    s = tiny_stereo[0]
    with pytest.raises(ValueError, match="inference_path"):
        bad.predict(s["left"], s["right"])
    with pytest.raises(ValueError, match="inference_path"):
        bad.check_params()


def test_separable_x4_upsampling_has_the_trilinear_gradient():
    torch.manual_seed(1)
    costs = torch.randn(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(1, 12, 16, 20, dtype=torch.float64)
    (g_ref,) = torch.autograd.grad((upsample_costs(costs, (12, 16, 20)) * weights).sum(), costs)
    (g_sep,) = torch.autograd.grad((upsample_costs_x4(costs) * weights).sum(), costs)
    torch.testing.assert_close(g_sep, g_ref)


def test_onednn_conv3d_is_the_conv3d():
    from bayesrisk.stereo.models.fold import OneDNNConv3d, use_onednn_conv3d

    torch.manual_seed(4)
    for kernel, stride in [(3, 1), (1, 1), (3, 2)]:
        conv = torch.nn.Conv3d(6, 5, kernel, stride=stride, padding=kernel // 2, bias=True).eval()
        fast = use_onednn_conv3d(copy.deepcopy(torch.nn.Sequential(conv)))[0]
        assert type(fast) is OneDNNConv3d and fast.state_dict().keys() == conv.state_dict().keys()
        x = torch.randn(1, 6, 4, 6, 10)
        with torch.no_grad():
            _assert_close(fast(x), conv(x))
            xc = x.contiguous(memory_format=torch.channels_last_3d)
            _assert_close(fast.to(memory_format=torch.channels_last_3d)(xc), conv(x))
        y = x.clone().requires_grad_()
        fast(y).sum().backward()                    # autograd: the nn.Conv3d path
        assert y.grad is not None
