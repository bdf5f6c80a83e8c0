"""OpenCV StereoSGBM reference and its cost-based confidence on synthetic and real scenes."""
import numpy as np
import pytest

from bayesrisk.metrics import ause_score, epe
from bayesrisk.stereo.datasets import BundledMiddlebury
from bayesrisk.stereo.sgbm import (
    matching_cost_volume,
    sgbm_cost_uncertainty,
    sgbm_disparity,
)
from bayesrisk.stereo.synthetic import SyntheticStereo


def test_sgbm_matches_ground_truth_on_tsukuba():
    s = BundledMiddlebury(["tsukuba"], max_disp=64)[0]
    left, right = s["left"].permute(1, 2, 0).numpy(), s["right"].permute(1, 2, 0).numpy()
    disp, matched = sgbm_disparity(left, right, max_disp=32)
    assert disp.shape == s["disparity"].shape and np.isfinite(disp).all()
    valid = s["valid"].numpy()
    assert epe(s["disparity"].numpy()[valid], disp[valid]) < 2.0  # zero disparity would give ~6.8 px
    assert matched.mean() > 0.8


def test_sgbm_bad_input():
    with pytest.raises(ValueError, match="differ in shape"):
        sgbm_disparity(np.zeros((20, 30), np.uint8), np.zeros((20, 31), np.uint8))
    with pytest.raises(ValueError, match="NaN"):
        sgbm_disparity(np.full((20, 30), np.nan), np.zeros((20, 30)))


def _pair(s):
    return s["left"].permute(1, 2, 0).numpy(), s["right"].permute(1, 2, 0).numpy()


def test_cost_volume_finds_a_constant_shift():
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, size=(32, 64), dtype=np.uint8)
    right = np.roll(left, -5, axis=1)  # right(x - 5) = left(x)
    for cost in ("census", "zncc"):
        vol = matching_cost_volume(left, right, 16, window=5, cost=cost)
        assert vol.shape == (16, 32, 64) and vol.dtype == np.float32
        assert vol.min() >= 0 and vol.max() <= 1 and np.all(vol[3, :, :3] == 1)  # no match left of x = d
        assert np.all(vol.argmin(0)[4:-4, 24:-8] == 5)


@pytest.mark.parametrize("measure", ["cost", "pkrn"])
def test_cost_uncertainty_ranks_sgbm_errors(measure):
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    rng = np.random.default_rng(0)
    for s in (ds[0], ds[1]):
        left, right = _pair(s)
        gt, valid = s["disparity"].numpy(), s["valid"].numpy()
        disp, matched = sgbm_disparity(left, right, max_disp=16)
        u = sgbm_cost_uncertainty(left, right, disp, 16, measure=measure)
        assert u.shape == disp.shape and u.dtype == np.float32 and np.isfinite(u).all() and u.min() >= 0
        ause = ause_score(gt[valid], disp[valid], u[valid])
        random = np.mean([ause_score(gt[valid], disp[valid], rng.random(valid.sum())) for _ in range(10)])
        assert ause < 0.75 * random
        um = sgbm_cost_uncertainty(left, right, disp, 16, measure=measure, matched=matched)
        assert np.array_equal(um[matched], u[matched])
        assert (~matched).any() and um[~matched].min() > um[matched].max()  # unmatched ranked first


def test_cost_uncertainty_on_tsukuba_beats_random():
    s = BundledMiddlebury(["tsukuba"], max_disp=64)[0]
    left, right = _pair(s)
    gt, valid = s["disparity"].numpy(), s["valid"].numpy()
    disp, matched = sgbm_disparity(left, right, max_disp=64)
    u = sgbm_cost_uncertainty(left, right, disp, 64)
    assert ause_score(gt[valid], disp[valid], u[valid]) < 0.5  # measured 0.42; random ranking: about 0.92
    # with the former fill (0 at the left border) the match mask flags SGBM's own zeros
    disp, matched = sgbm_disparity(left, right, max_disp=64, fill="left")
    u = sgbm_cost_uncertainty(left, right, disp, 64, matched=matched)
    assert ause_score(gt[valid], disp[valid], u[valid]) < 0.3  # random ranking: about 0.88


def test_sgbm_predictor_scores():
    from bayesrisk.stereo.evaluation import evaluate_predictor
    from bayesrisk.stereo.sgbm import sgbm_left_right, sgbm_predictor

    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    s = ds[0]
    left, right = _pair(s)
    p = sgbm_predictor(16)(s["left"], s["right"])  # (3, H, W) tensors as the datasets give them
    d, lr, matched = sgbm_left_right(left, right, 16)
    assert np.array_equal(p.disparity, d) and np.array_equal(p.data_uncertainty, lr)
    assert p.model_uncertainty is None and p.lower is None and np.array_equal(p.matched, matched)
    q = sgbm_predictor(16, score="pkrn", window=5, matched=True)(left, right)
    assert np.array_equal(q.data_uncertainty, sgbm_cost_uncertainty(left, right, d, 16, window=5, matched=matched))
    assert sgbm_predictor(16, score=None)(left, right).data_uncertainty is None
    summary = evaluate_predictor(sgbm_predictor(16), ds, curves=False).summary()
    assert np.isfinite([summary[k] for k in ("epe", "ause_data", "aurc_data", "area_data")]).all()
    assert np.isnan(summary["ause_model"])
    with pytest.raises(ValueError, match="score must be"):
        sgbm_predictor(16, score="entropy")
    with pytest.raises(ValueError, match="only apply"):
        sgbm_predictor(16, window=5)
    with pytest.raises(ValueError, match="fill"):
        sgbm_predictor(16, fill="nearest")


def test_cost_uncertainty_bad_input():
    img = np.zeros((20, 30), np.uint8)
    with pytest.raises(ValueError, match="disparity must be an"):
        sgbm_cost_uncertainty(img, img, np.zeros((20, 31)), 8)
    with pytest.raises(ValueError, match="differ in shape"):
        sgbm_cost_uncertainty(img, np.zeros((20, 31), np.uint8), np.zeros((20, 30)), 8)
    with pytest.raises(ValueError, match="matched must be"):
        sgbm_cost_uncertainty(img, img, np.zeros((20, 30)), 8, matched=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="NaN"):
        sgbm_cost_uncertainty(img, img, np.full((20, 30), np.nan), 8)
    with pytest.raises(ValueError, match="measure"):
        sgbm_cost_uncertainty(img, img, np.zeros((20, 30)), 8, measure="variance")
    with pytest.raises(ValueError, match="window"):
        matching_cost_volume(img, img, 8, window=4)
    with pytest.raises(ValueError, match="max_disp"):
        matching_cost_volume(img, img, 31)
    with pytest.raises(ValueError, match="cost must be"):
        matching_cost_volume(img, img, 8, cost="sad")
    with pytest.raises(ValueError, match="census_size"):
        matching_cost_volume(img, img, 8, census_size=9)


# ---------------------------------------------------------------- hole filling (KITTI devkit rule)
from bayesrisk.stereo.sgbm import fill_disparity_holes  # noqa: E402


def _fill(row_values, method="devkit"):
    d = np.array(row_values, dtype=np.float64)
    valid = np.isfinite(d)
    return fill_disparity_holes(np.where(valid, d, -1.0), valid, method=method)


def test_devkit_fill_interior_run_takes_the_smaller_neighbour():
    out = _fill([[5, np.nan, np.nan, 9, 3, np.nan, 7]])
    assert out.tolist() == [[5, 5, 5, 9, 3, 3, 7]]
    assert _fill([[9, np.nan, 2]]).tolist() == [[9, 2, 2]]


def test_devkit_fill_border_runs_take_their_one_neighbour():
    out = _fill([[np.nan, np.nan, 4, 8, np.nan], [np.nan, 6, np.nan, np.nan, np.nan]])
    assert out.tolist() == [[4, 4, 4, 8, 8], [6, 6, 6, 6, 6]]


def test_devkit_fill_rows_without_a_valid_pixel():
    nan = np.nan
    out = _fill([[nan, nan, nan], [1, 8, nan], [nan, nan, nan], [4, 2, 9], [nan, nan, nan]])
    # top/bottom rows: the nearest filled row (the devkit's column extrapolation); a row between
    # two filled rows: per column the smaller of the two (the same background rule, vertically)
    assert out.tolist() == [[1, 8, 8], [1, 8, 8], [1, 2, 8], [4, 2, 9], [4, 2, 9]]
    assert _fill([[nan, nan], [nan, nan]]).tolist() == [[0, 0], [0, 0]]  # nothing valid: zeros


def test_left_fill_is_the_old_rule_and_valid_pixels_stay():
    nan = np.nan
    assert _fill([[nan, 3, nan, nan, 1, nan]], method="left").tolist() == [[0, 3, 3, 3, 1, 1]]
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 50, (7, 11))
    valid = rng.random((7, 11)) > 0.4
    for method in ("devkit", "left"):
        out = fill_disparity_holes(d, valid, method=method)
        assert out.shape == d.shape and np.isfinite(out).all() and np.array_equal(out[valid], d[valid])
    assert np.array_equal(fill_disparity_holes(d, valid, method="zero"), np.where(valid, d, 0))


def test_devkit_fill_matches_a_plain_loop():
    rng = np.random.default_rng(1)
    d = rng.uniform(0, 50, (9, 23))
    valid = rng.random((9, 23)) > 0.7
    valid[3] = False
    expected = d.copy()
    for y in range(9):  # the devkit's row pass, written as a loop
        xs = np.flatnonzero(valid[y])
        for x in range(23):
            if valid[y, x] or xs.size == 0:
                continue
            lo, hi = xs[xs < x], xs[xs > x]
            cand = ([d[y, lo[-1]]] if lo.size else []) + ([d[y, hi[0]]] if hi.size else [])
            expected[y, x] = min(cand)
    expected[3] = np.minimum(expected[2], expected[4])
    assert np.allclose(fill_disparity_holes(d, valid), expected)


def test_fill_bad_input():
    with pytest.raises(ValueError, match="method"):
        fill_disparity_holes(np.zeros((2, 2)), np.ones((2, 2), bool), method="nearest")
    with pytest.raises(ValueError, match="shape"):
        fill_disparity_holes(np.zeros((2, 2)), np.ones((2, 3), bool))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        fill_disparity_holes(np.zeros(4), np.ones(4, bool))


def test_sgbm_fill_option_and_devkit_default():
    s = BundledMiddlebury(["tsukuba"], max_disp=64)[0]
    left, right = _pair(s)
    gt, valid = s["disparity"].numpy(), s["valid"].numpy()
    d_dev, matched = sgbm_disparity(left, right, max_disp=32)
    d_left, m2 = sgbm_disparity(left, right, max_disp=32, fill="left")
    assert np.array_equal(matched, m2) and np.array_equal(d_dev[matched], d_left[matched])
    assert np.array_equal(d_dev, fill_disparity_holes(np.where(matched, d_dev, 0), matched))
    # the left border (no match possible) now takes the first match of its row instead of 0
    assert (d_left[:, :8] == 0).mean() > 0.9 and (d_dev[:, :8] > 0).mean() > 0.9
    assert epe(gt[valid], d_dev[valid]) < epe(gt[valid], d_left[valid])
    with pytest.raises(ValueError, match="fill"):
        sgbm_disparity(left, right, max_disp=32, fill="mean")
