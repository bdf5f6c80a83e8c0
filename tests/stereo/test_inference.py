"""One way to run the network: the pipeline's forward, the SEDNet/bootstrap head means and the
users' padding helpers agree bitwise, on image sizes that need padding and in strips."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from sklearn.base import clone

from bayesrisk.pmf import pmf_moments
from bayesrisk.stereo import transforms
from bayesrisk.stereo.baselines.sednet import _all_head_means
from bayesrisk.stereo.inference import (
    EMBEDDING_STRIDE,
    head_means,
    pad_to_multiple,
    run_network,
    unpad,
)
from bayesrisk.stereo.synthetic import SyntheticStereo


@pytest.fixture(scope="module")
def odd_pair():
    s = SyntheticStereo(1, height=45, width=77, max_disp=16, seed=3)[0]  # neither side a multiple of 16
    return s["left"][None], s["right"][None]


def test_padding_is_bottom_right_and_unpad_inverts_it():
    x = torch.arange(2 * 5 * 7, dtype=torch.float32).reshape(2, 5, 7)
    padded, pad = pad_to_multiple(x, 4)
    assert padded.shape == (2, 8, 8) and pad == (3, 1)
    assert torch.equal(padded[:, :5, :7], x) and torch.equal(unpad(padded, pad), x)
    assert torch.equal(padded[:, 5:, :7], x[:, -1:].expand(2, 3, 7))  # replicated bottom row
    mask, _ = pad_to_multiple(torch.ones(5, 7, dtype=torch.bool), 4)
    assert mask[:5, :7].all() and not mask[5:].any() and not mask[:, 7:].any()
    assert transforms.pad_to_multiple is pad_to_multiple and transforms.unpad is unpad


def test_pipeline_forward_is_the_padded_network(tiny_pipeline, odd_pair):
    """The reference: pad bottom/right by hand, run the GwcNet, crop the top-left corner."""
    left, right = odd_pair
    h, w = left.shape[-2:]
    logits, emb = tiny_pipeline._forward(left, right)
    model = tiny_pipeline.model_.eval()
    m = model.size_multiple
    pad = (0, (-w) % m, 0, (-h) % m)
    with torch.no_grad():
        ref = model(F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate"))
    gh, gw = -(-h // EMBEDDING_STRIDE), -(-w // EMBEDDING_STRIDE)
    assert logits.shape[-2:] == (h, w) and emb.shape[-2:] == (gh, gw)
    assert torch.equal(logits, ref["logits"][-1][..., :h, :w])
    assert torch.equal(emb, ref["embedding"][..., :gh, :gw])
    # the users' route of docs/datasets.md gives the same maps
    sample = {"left": left[0], "right": right[0]}
    padded, spad = transforms.pad_sample(sample, m)
    with torch.no_grad():
        user = model(padded["left"][None], padded["right"][None])["logits"][-1]
    assert torch.equal(unpad(user, spad), logits)


def test_head_means_agree_with_the_pipeline(tiny_pipeline, odd_pair):
    """SEDNet's features (every head's mean) end with the pipeline's own disparity."""
    left, right = odd_pair
    means, last = _all_head_means(tiny_pipeline, left, right)
    logits, _ = tiny_pipeline._forward(left, right)
    n_heads = tiny_pipeline.model_.config.num_hourglasses + 1
    assert means.shape == (1, n_heads, *left.shape[-2:])
    assert torch.equal(last, logits)
    edges = torch.as_tensor(tiny_pipeline.bin_edges_, dtype=torch.float32)
    mean, _ = pmf_moments(logits, 0.5 * (edges[1:] + edges[:-1]), dim=1)
    assert torch.equal(means[:, -1], mean)
    pred = tiny_pipeline.predict(left[0], right[0], calibrated=False)
    np.testing.assert_array_equal(means[0, -1].numpy(), pred.disparity)
    out = run_network(tiny_pipeline.model_, left, right, all_heads=True)
    assert torch.equal(head_means(out.logits, tiny_pipeline.bin_edges_), means)


def test_strips_are_shared_by_every_path(tiny_pipeline):
    tall = SyntheticStereo(1, height=150, width=70, max_disp=16, seed=4)[0]
    left, right = tall["left"][None], tall["right"][None]
    model = tiny_pipeline.model_
    whole = run_network(model, left, right, all_heads=True)
    big = run_network(model, left, right, all_heads=True, max_forward_pixels=160 * 80)  # fits: one pass
    assert all(torch.equal(a, b) for a, b in zip(whole.logits, big.logits))
    limit = 80 * 80  # padded to 160 x 80: strips of 80 rows overlapping by 32
    strips = run_network(model, left, right, all_heads=True, max_forward_pixels=limit)
    assert [lg.shape for lg in strips.logits] == [lg.shape for lg in whole.logits]
    assert strips.embedding.shape == whole.embedding.shape == (1, model.embedding_dim, 38, 18)
    assert not torch.equal(strips.logits[-1], whole.logits[-1])  # strips did run
    pipe = clone(tiny_pipeline).set_params(max_forward_pixels=limit)
    for attr in ("model_", "model_config_", "bin_edges_"):
        setattr(pipe, attr, getattr(tiny_pipeline, attr))
    logits, emb = pipe._forward(left, right)
    assert torch.equal(logits, strips.logits[-1]) and torch.equal(emb, strips.embedding)
    means, last = _all_head_means(pipe, left, right)
    assert torch.equal(last, logits) and torch.equal(means, head_means(strips.logits, pipe.bin_edges_))
    with pytest.raises(ValueError, match="max_forward_pixels"):
        run_network(model, left, right, max_forward_pixels=80 * 8)


def test_strips_refuse_a_limit_that_would_not_advance():
    """rows == 4 size multiples advanced by 0 rows per strip (an endless loop): refused now."""
    import torch

    from bayesrisk.stereo.inference import _strips

    class _Net:
        size_multiple = 16

    left = torch.zeros(1, 3, 160, 64)
    with pytest.raises(ValueError, match="too small"):
        _strips(_Net(), left, left, 64 * 64, "cpu", False)


# --------------------------------------------------------------------------- mixed precision: bfloat16 / float16 autocast matches float32
@pytest.fixture(scope="module")
def trained_model():
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(3, height=64, width=128, max_disp=32, seed=0)
    pipe = StereoUncertaintyPipeline(max_disp=32, epochs=2, crop_size=None, nuq_pixels_per_image=50,
                                     random_state=0, verbose=0).fit(ds)  # seeded: the tolerances below were measured on it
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


def test_channels_last_3d_inference_matches_the_default_layout(tiny_pipeline, odd_pair):
    """run_network runs the CPU network's 3-D part in channels_last_3d; the default layout is
    the reference (same values up to float rounding)."""
    import copy

    left, right = odd_pair
    model = copy.deepcopy(tiny_pipeline.model_).eval()
    out = run_network(model, left, right)
    assert model.channels_last_3d
    assert model.aggregation.pre.reduce[0][0].weight.is_contiguous(memory_format=torch.channels_last_3d)
    model.set_channels_last_3d(False)
    assert model.aggregation.pre.reduce[0][0].weight.is_contiguous()
    m = model.size_multiple
    h, w = left.shape[-2:]
    pad = (0, (-w) % m, 0, (-h) % m)
    with torch.no_grad():
        ref = model(F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate"))
    gh, gw = -(-h // EMBEDDING_STRIDE), -(-w // EMBEDDING_STRIDE)
    torch.testing.assert_close(out.logits[-1], ref["logits"][-1][..., :h, :w], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(out.embedding, ref["embedding"][..., :gh, :gw], rtol=1e-5, atol=1e-4)
