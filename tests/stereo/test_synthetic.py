"""SyntheticStereo: contract, reproducibility, geometric consistency of the GT."""
import cv2
import numpy as np
import pytest
import torch

from bayesrisk.stereo.synthetic import SyntheticStereo


def _warp_errors(s):
    left, right = s["left"].numpy().transpose(1, 2, 0), s["right"].numpy().transpose(1, 2, 0)
    d, occ = s["disparity"].numpy(), s["occluded"].numpy()
    h, w = d.shape
    mx = (np.arange(w, dtype=np.float32)[None] - d).astype(np.float32)
    my = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    warped = cv2.remap(right, mx, my, cv2.INTER_LINEAR)
    err = np.abs(left - warped).mean(2)
    err0 = np.abs(left - right).mean(2)
    return err[~occ].mean(), err0[~occ].mean()


def test_contract_and_reproducible():
    ds = SyntheticStereo(3, height=64, width=96, max_disp=32, seed=7)
    a, b = ds[2], SyntheticStereo(3, height=64, width=96, max_disp=32, seed=7)[2]
    assert a["left"].shape == (3, 64, 96) and a["left"].dtype == torch.float32
    assert a["disparity"].shape == (64, 96) and a["valid"].all()
    assert a["occluded"].dtype == torch.bool and 0 < a["occluded"].float().mean() < 0.6
    assert 0 <= a["left"].min() and a["right"].max() <= 1
    assert (a["disparity"] > 0).all() and (a["disparity"] < 32).all()
    for k in ("left", "right", "disparity", "occluded"):
        assert torch.equal(a[k], b[k])
    assert a["name"] == "synthetic/7/000002" == ds.names[2] and len(ds.names) == 3
    assert not torch.equal(ds[0]["left"], a["left"])
    assert not torch.equal(SyntheticStereo(3, height=64, width=96, seed=8)[2]["left"],
                           SyntheticStereo(3, height=64, width=96, seed=7)[2]["left"])


@pytest.mark.parametrize("textures", ["natural", "noise"])
def test_gt_consistent_with_views(textures):
    clean = SyntheticStereo(4, max_disp=48, seed=3, textures=textures, photometric=False)
    noisy = SyntheticStereo(4, max_disp=48, seed=3, textures=textures)
    noisy_errors = []
    for i in range(4):
        e, e0 = _warp_errors(clean[i])
        assert e < 0.25 * e0 and e < 0.04, (i, e, e0)
        noisy_errors.append(_warp_errors(noisy[i]))
    e, e0 = np.mean(noisy_errors, axis=0)  # photometric differences: GT still explains most
    assert e < 0.6 * e0, (e, e0)
    # sub-pixel disparities
    assert (clean[0]["disparity"] % 1 != 0).float().mean() > 0.3


def test_texture_images_and_errors():
    tex = [np.full((50, 60, 3), 128, np.uint8)]
    s = SyntheticStereo(1, height=32, width=48, max_disp=16, texture_images=tex)[0]
    assert s["left"].shape == (3, 32, 48)
    assert "occluded" not in SyntheticStereo(1, height=32, width=48, with_occluded=False)[0]
    with pytest.raises(ValueError, match="textures"):
        SyntheticStereo(1, textures="dots")
    with pytest.raises(IndexError):
        SyntheticStereo(2)[5]


def test_street_scenes_geometry():
    """Street scenes: the GT explains the views, the road's disparity grows towards the bottom
    (largest near the bottom, sky smallest at the top), and street_prob=0 leaves the old scenes."""
    ds = SyntheticStereo(4, height=96, width=192, max_disp=64, seed=5, street_prob=1.0, photometric=False)
    for i in range(4):
        s = ds[i]
        e, e0 = _warp_errors(s)
        assert e < 0.25 * e0 and e < 0.04, (i, e, e0)
        d = s["disparity"].numpy()
        assert np.median(d[0]) < 0.25 * d[-1].max() and d[-1].max() > 0.3 * 63, (i, np.median(d[0]), d[-1].max())
        assert (d > 0).all() and (d < 64).all()
    old = SyntheticStereo(2, height=64, width=96, max_disp=32, seed=7)[1]
    assert torch.equal(old["left"], SyntheticStereo(2, height=64, width=96, max_disp=32, seed=7, street_prob=0.0)[1]["left"])
    mixed = SyntheticStereo(40, height=32, width=64, max_disp=16, seed=2, street_prob=0.5)
    sky = [float((mixed[i]["disparity"][0] == 0.5).float().mean()) for i in range(40)]
    assert 5 < sum(f > 0.3 for f in sky) < 35  # about half are streets (the sky at 0.5 px)
