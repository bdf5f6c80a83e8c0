"""OpenCV StereoSGBM reference on a real bundled scene."""
import numpy as np
import pytest

from bayesrisk.metrics import epe
from bayesrisk.stereo.datasets import BundledMiddlebury
from bayesrisk.stereo.sgbm import sgbm_disparity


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
