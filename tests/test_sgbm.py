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
    u = sgbm_cost_uncertainty(left, right, disp, 64, matched=matched)
    assert ause_score(gt[valid], disp[valid], u[valid]) < 0.3  # random ranking: about 0.88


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
