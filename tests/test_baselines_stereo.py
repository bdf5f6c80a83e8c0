"""Stereo baselines on tiny synthetic scenes (32x64, max_disp 16, 1 epoch)."""
import numpy as np
import pytest
import torch

from bayesrisk.stereo.baselines import (MultiplierWeights, SEDNetHead, StereoBootstrapEnsemble,
                                        WildBootstrapTargets, make_recipe, sgbm_left_right)
from bayesrisk.stereo.synthetic import SyntheticStereo


@pytest.fixture(scope="module")
def tiny():
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    base = make_recipe("gwcnet_var", max_disp=16, epochs=1, crop_size=None, batch_size=2, verbose=0)
    return ds, base.fit(ds)


def test_recipes():
    pipe = make_recipe("gwcnet_entropy", max_disp=16)
    assert pipe.head == "regression" and pipe.data_uncertainty == "entropy" and pipe.model_uncertainty is None
    assert make_recipe("gwcnet_mc_dropout", model_params={"num_groups": 8}).model_params == {
        "dropout": 0.2, "num_groups": 8}
    with pytest.raises(ValueError, match="unknown recipe"):
        make_recipe("nope")


def test_dataset_wrappers(tiny):
    ds, base = tiny
    wild = WildBootstrapTargets(ds, base, seed=1)
    a, b = wild[0], wild[0]
    torch.testing.assert_close(a["disparity"], b["disparity"])
    assert torch.equal(a["valid"], ds[0]["valid"])
    assert not torch.equal(a["disparity"][a["valid"]], ds[0]["disparity"][a["valid"]])
    w = MultiplierWeights(ds, seed=2)[1]["weight"]
    assert w.shape == (32, 64) and float(w.min()) >= 0
    assert float(MultiplierWeights(ds, seed=2, per="image")[0]["weight"].std()) == 0.0


@pytest.mark.parametrize("kind", ["wild", "multiplier"])
def test_bootstrap_ensemble(tiny, kind):
    ds, base = tiny
    ens = StereoBootstrapEnsemble(base, n_members=2, kind=kind).fit(ds, base=base)
    pred = ens.predict(ds[0]["left"], ds[0]["right"])
    assert pred.disparity.shape == pred.model_uncertainty.shape == (32, 64)
    assert np.all(pred.model_uncertainty >= 0) and np.all(pred.lower <= pred.upper)
    row = ens.evaluate(ds).summary()
    assert np.isfinite(row["ause_model"]) and np.isfinite(row["epe"])
    ens.set_data_uncertainty("confidence")
    assert np.all(ens.predict(ds[0]["left"], ds[0]["right"]).data_uncertainty <= 1)


@pytest.mark.parametrize("loss", ["smooth_l1", "kg", "uc"])
def test_sednet(tiny, loss):
    ds, base = tiny
    head = SEDNetHead(loss=loss, epochs=2, pixels_per_image=300, tsud_quantile=0.9 if loss == "uc" else None)
    summary = head.fit(base, ds).evaluate(ds).summary()
    assert np.isfinite(summary["epe"])
    assert np.isnan(summary["ause_data"]) if loss == "smooth_l1" else np.isfinite(summary["ause_data"])


def test_sgbm_left_right(tiny):
    ds, _ = tiny
    s = ds[0]
    disp, lr, matched = sgbm_left_right(s["left"].numpy(), s["right"].numpy(), max_disp=16)
    assert disp.shape == lr.shape == (32, 64) and np.all(lr >= 0)
