"""Stereo baselines on tiny synthetic scenes (32x64, max_disp 16, 1 epoch)."""
import numpy as np
import pytest
import torch

from bayesrisk.stereo.baselines import (
    MultiplierWeights,
    SEDNetHead,
    StereoBootstrapEnsemble,
    TSUDWeights,
    WildBootstrapTargets,
    make_recipe,
    sgbm_left_right,
)
from bayesrisk.stereo.synthetic import SyntheticStereo
from bayesrisk.stereo.training import EpochSeededCrops


@pytest.fixture(scope="module")
def tiny():
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    base = make_recipe("gwcnet_var", max_disp=16, epochs=1, crop_size=None, batch_size=2, random_state=0, verbose=0)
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
    head = SEDNetHead(loss=loss, epochs=2, pixels_per_image=300)
    summary = head.fit(base, ds).evaluate(ds).summary()
    assert np.isfinite(summary["epe"]) and head.backbone_ is base and head.finetune_seconds_ == 0.0
    assert np.isnan(summary["ause_data"]) if loss == "smooth_l1" else np.isfinite(summary["ause_data"])


def test_tsud_weights(tiny):
    ds, _ = tiny
    def score(left, right):  # an (H, W) map: the red channel
        return left[0]

    wrapped = TSUDWeights(ds, score, 0.75)
    s, w = ds[0], wrapped[0]["weight"]
    assert w.shape == (32, 64) and set(w.unique().tolist()) <= {0.0, 1.0}
    assert float(w[~s["valid"]].sum()) == 0.0
    kept = s["valid"] & (w == 1)
    assert float(s["left"][0][kept].max()) <= float(s["left"][0][s["valid"] & (w == 0)].min())
    assert wrapped.dropped_fraction == pytest.approx(0.25, abs=0.01)
    crop = EpochSeededCrops(wrapped, (16, 32), seed=0)[0]
    assert crop["weight"].shape == (16, 32)
    with pytest.raises(ValueError, match="quantile"):
        TSUDWeights(ds, score, 0.0)


def _mean_sigma(head, ds):
    return float(np.mean([np.sqrt(head.predict(ds[i]["left"], ds[i]["right"]).data_uncertainty / 2).mean()
                          for i in range(len(ds))]))


def test_sednet_tsud_finetunes_a_copy(tiny):
    ds, base = tiny
    before = {k: v.clone() for k, v in base.model_.state_dict().items()}
    kw = {"loss": "uc", "epochs": 40, "batch_pixels": 1024, "pixels_per_image": 2000}
    plain = SEDNetHead(**kw).fit(base, ds)
    head = SEDNetHead(tsud_quantile=0.5, tsud_finetune_epochs=1, **kw).fit(base, ds, train_dataset=ds)
    after = base.model_.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the passed backbone is untouched
    assert head.backbone_ is not base
    assert any(not torch.equal(before[k], v) for k, v in head.backbone_.model_.state_dict().items())
    assert head.tsud_dropped_ == pytest.approx(0.5, abs=0.02) and head.finetune_seconds_ > 0
    pred = head.predict(ds[0]["left"], ds[0]["right"])
    for m in (pred.disparity, pred.data_uncertainty, pred.lower, pred.upper):
        assert m.shape == (32, 64) and np.isfinite(m).all()
    # masking the head's own loss let sigma run away on the dropped pixels (about 3x here);
    # TSUD on the disparity loss keeps sigma at the plain head's scale
    assert _mean_sigma(head, ds) < 2.0 * _mean_sigma(plain, ds)
    summary = head.evaluate(ds).summary()
    assert np.isfinite(summary["epe"]) and np.isfinite(summary["ause_data"])


def test_sednet_bad_params(tiny):
    ds, base = tiny
    with pytest.raises(ValueError, match="loss must be"):
        SEDNetHead(loss="l2").fit(base, ds)
    with pytest.raises(ValueError, match="tsud_quantile"):
        SEDNetHead(tsud_quantile=1.5).fit(base, ds)
    with pytest.raises(ValueError, match="sigma head"):
        SEDNetHead(loss="smooth_l1", tsud_quantile=0.9).fit(base, ds)
    with pytest.raises(ValueError, match="tsud_finetune_epochs"):
        SEDNetHead(tsud_quantile=0.9, tsud_finetune_epochs=0).fit(base, ds)


def test_sgbm_left_right(tiny):
    ds, _ = tiny
    s = ds[0]
    disp, lr, matched = sgbm_left_right(s["left"].numpy(), s["right"].numpy(), max_disp=16)
    assert disp.shape == lr.shape == (32, 64) and np.all(lr >= 0)
