"""NUQ's training set (bayesrisk.stereo.embeddings): cell targets and the seeded cell picks."""
import numpy as np
import torch

from bayesrisk.stereo.embeddings import cell_targets, extract_embeddings


def _coordinate_forward(left, right):
    """A stand-in network whose embedding of cell (r, c) is (r, c) (one spare row and column)."""
    h, w = -(-left.shape[-2] // 4) + 1, -(-left.shape[-1] // 4) + 1
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return None, torch.stack([rows, cols]).float()[None]


def _dataset(n=6, seed=0):
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(n):
        h, w = (int(v) for v in rng.integers(9, 60, 2))
        disp = torch.from_numpy(rng.uniform(1, 30, (h, w))).float()
        valid = torch.from_numpy(rng.random((h, w)) < rng.uniform(0.2, 1.0))
        items.append({"left": torch.zeros(3, h, w), "right": torch.zeros(3, h, w), "disparity": disp, "valid": valid})
    return items


def _former_picks(dataset, budget, seed):
    """The rule before sample_pixels: default_rng([seed, i]) picks among the row-major valid cells."""
    out = []
    for i, s in enumerate(dataset):
        cells = torch.nonzero(cell_targets(s["disparity"], s["valid"])[1] >= 0.5).numpy()
        if len(cells):
            pick = np.random.default_rng([seed, i]).choice(len(cells), size=min(budget, len(cells)), replace=False)
            out.append(cells[np.sort(pick)])
    return np.concatenate(out)


def test_cell_targets_pad_with_zeros_and_ignore_invalid_nan():
    disp = torch.full((5, 6), 8.0)
    disp[0, 0] = float("nan")
    valid = torch.ones(5, 6, dtype=torch.bool)
    valid[0, 0] = False
    mean, frac = cell_targets(disp, valid)
    assert mean.shape == frac.shape == (2, 2)
    np.testing.assert_allclose(frac.numpy(), [[15 / 16, 8 / 16], [4 / 16, 2 / 16]])
    np.testing.assert_allclose(mean.numpy(), 8.0, rtol=1e-6)


def test_picks_are_the_former_rule_and_pinned():
    """Image i keeps sample_pixels(valid cells, budget, seed=[seed, i]): the picks NUQ training sets had."""
    data = _dataset()  # images 1 and 4 have no cell with half of its pixels valid
    for budget, seed in [(1, 0), (5, 3), (40, 7), (10**6, 1)]:
        X, y = extract_embeddings(_coordinate_forward, data, pixels_per_image=budget, max_pixels=10**9, seed=seed)
        np.testing.assert_array_equal(X.astype(np.int64), _former_picks(data, budget, seed))
        assert X.dtype == y.dtype == np.float32
    X, _ = extract_embeddings(_coordinate_forward, data[2:4], pixels_per_image=3, max_pixels=10**9, seed=0)
    assert X.astype(int).tolist() == [[3, 7], [4, 4], [5, 10], [2, 4], [4, 3], [4, 8]]


def test_residual_targets_are_point_minus_ground_truth_per_cell():
    """With ``point``, a cell's target is the mean over its valid pixels of point - ground truth."""
    data = _dataset(3, seed=4)

    def point(logits):  # a constant disparity of 10 px on the whole (1, h, w) grid
        return torch.full((1,) + tuple(logits.shape[-2:]), 10.0)

    def forward(left, right):
        return torch.zeros(1, 2, *left.shape[-2:]), _coordinate_forward(left, right)[1]

    X, y = extract_embeddings(forward, data, pixels_per_image=10**6, max_pixels=10**9, seed=0, point=point)
    X0, y0 = extract_embeddings(_coordinate_forward, data, pixels_per_image=10**6, max_pixels=10**9, seed=0)
    np.testing.assert_array_equal(X, X0)  # the same cells
    np.testing.assert_allclose(y, 10.0 - y0, rtol=1e-5, atol=1e-4)


def test_prepare_resizes_the_ground_truth_with_the_pair():
    """A pair enlarged 2x by ``prepare``: cells of the enlarged grid, disparities doubled."""
    from bayesrisk.stereo.embeddings import resize_ground_truth

    disp = torch.full((8, 12), 3.0)
    valid = torch.ones(8, 12, dtype=torch.bool)
    valid[:, :4] = False
    d2, v2 = resize_ground_truth(disp, valid, (16, 24))
    assert d2.shape == v2.shape == (16, 24)
    assert torch.all(d2[v2] == 6.0) and not v2[:, :8].any() and v2[:, 8:].all()
    sample = {"left": torch.zeros(3, 8, 12), "right": torch.zeros(3, 8, 12), "disparity": disp, "valid": valid}

    def double(left, right):
        return (torch.nn.functional.interpolate(left, scale_factor=2.0),
                torch.nn.functional.interpolate(right, scale_factor=2.0))

    X, y = extract_embeddings(_coordinate_forward, [sample], pixels_per_image=100, max_pixels=100, seed=0,
                              prepare=double)
    assert len(X) == 4 * 4  # 4 x 6 cells on the enlarged grid, the first two columns invalid
    assert X[:, 1].min() == 2 and np.all(y == 6.0)


def test_query_features_are_what_the_shift_values_score(tiny_pipeline, tiny_stereo):
    import copy

    import pytest

    from bayesrisk.stereo.tools import query_features, shift_values

    s = tiny_stereo[0]
    Z = query_features(tiny_pipeline, s["left"], s["right"])
    tau2 = shift_values(tiny_pipeline, s["left"], s["right"], quantity="tau2")
    assert Z.shape == (len(tau2), tiny_pipeline.nuq_.n_features_in_)
    np.testing.assert_allclose(tiny_pipeline.nuq_.predict_uncertainty(Z).model, tau2)
    bare = copy.copy(tiny_pipeline)
    bare.nuq_ = None
    with pytest.raises(ValueError, match="no fitted NUQ"):
        query_features(bare, s["left"], s["right"])
