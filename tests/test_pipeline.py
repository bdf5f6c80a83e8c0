"""StereoUncertaintyPipeline end to end on tiny synthetic data."""
import numpy as np
import pytest
import torch
from sklearn.base import clone

from bayesrisk.decomposition import HALF_GAUSSIAN_FACTOR
from bayesrisk.stereo.pipeline import StereoPrediction, StereoUncertaintyPipeline


def _pair(ds, i=0):
    s = ds[i]
    return s["left"], s["right"]


def test_predict_maps_shapes_units_and_identities(tiny_pipeline, tiny_stereo):
    pred = tiny_pipeline.predict(*_pair(tiny_stereo))
    assert isinstance(pred, StereoPrediction)
    for name, arr in pred.maps().items():
        assert arr.shape == (32, 64), name
        assert arr.dtype == (np.float64 if "model" in name or "total" in name else np.float32), name
        assert np.isfinite(arr).all(), name
    assert (pred.data_uncertainty >= 0).all() and (pred.model_uncertainty >= 0).all()
    np.testing.assert_allclose(pred.total_uncertainty, pred.data_uncertainty + pred.model_uncertainty)
    np.testing.assert_allclose(pred.model_uncertainty_bound, HALF_GAUSSIAN_FACTOR * np.sqrt(pred.model_uncertainty),
                               rtol=1e-6)
    assert (pred.lower <= pred.upper).all()
    assert ((pred.disparity >= 0) & (pred.disparity <= 16)).all()
    d = pred.decomposition
    np.testing.assert_allclose(d.total, pred.total_uncertainty)


def test_history_records_tsud_after_half_the_epochs(tiny_pipeline):
    hist = tiny_pipeline.history_
    assert [h["tsud"] for h in hist] == [False, True]
    assert hist[0]["pixels_used"] == hist[0]["pixels_valid"]
    assert hist[1]["pixels_used"] < hist[1]["pixels_valid"]


def test_arbitrary_size_numpy_and_batch_inputs(tiny_pipeline, tiny_stereo):
    left, right = _pair(tiny_stereo)
    # odd size, cropped from the scene: padded internally and cropped back
    l_odd, r_odd = left[:, :29, :51], right[:, :29, :51]
    pred = tiny_pipeline.predict(l_odd, r_odd)
    assert pred.disparity.shape == (29, 51)
    # uint8 HxWx3 numpy gives the same as the equivalent float tensor
    lu8 = (left.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    ru8 = (right.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    p_np = tiny_pipeline.predict(lu8, ru8)
    p_t = tiny_pipeline.predict(torch.from_numpy(lu8).permute(2, 0, 1) / 255.0,
                                torch.from_numpy(ru8).permute(2, 0, 1) / 255.0)
    np.testing.assert_allclose(p_np.disparity, p_t.disparity, atol=1e-5)
    # grayscale (H, W) is accepted
    assert tiny_pipeline.predict(lu8[..., 0], ru8[..., 0]).disparity.shape == (32, 64)
    # a batch (B, 3, H, W) gives (B, H, W) maps equal to the single predictions
    l2 = torch.stack([tiny_stereo[0]["left"], tiny_stereo[1]["left"]])
    r2 = torch.stack([tiny_stereo[0]["right"], tiny_stereo[1]["right"]])
    pb = tiny_pipeline.predict(l2, r2)
    assert pb.disparity.shape == (2, 32, 64)
    p1 = tiny_pipeline.predict(*_pair(tiny_stereo, 1))
    np.testing.assert_allclose(pb.disparity[1], p1.disparity, atol=1e-4)


def test_pmf_is_returned_on_request(tiny_pipeline, tiny_stereo):
    pred = tiny_pipeline.predict(*_pair(tiny_stereo), return_pmf=True)
    assert pred.pmf.shape == (16, 32, 64)
    np.testing.assert_allclose(pred.pmf.sum(0), 1.0, atol=1e-4)
    centers = np.arange(16) + 0.5
    np.testing.assert_allclose((pred.pmf * centers[:, None, None]).sum(0), pred.disparity, atol=1e-3)


def test_strips_bound_memory_and_keep_shapes(tiny_pipeline, tiny_stereo):
    from bayesrisk.stereo.synthetic import SyntheticStereo

    tall = SyntheticStereo(1, height=160, width=64, max_disp=16, seed=5)[0]
    whole = tiny_pipeline.predict(tall["left"], tall["right"])
    pipe = clone(tiny_pipeline).set_params(max_forward_pixels=96 * 64)
    for attr in ("model_", "model_config_", "bin_edges_", "nuq_"):
        setattr(pipe, attr, getattr(tiny_pipeline, attr))
    strips = pipe.predict(tall["left"], tall["right"])
    assert strips.disparity.shape == whole.disparity.shape
    assert np.isfinite(strips.disparity).all()
    # away from the strip seams the two agree closely
    assert np.median(np.abs(strips.disparity - whole.disparity)) < 0.5
    with pytest.raises(ValueError, match="max_forward_pixels"):
        pipe.set_params(max_forward_pixels=64 * 8).predict(tall["left"], tall["right"])


def test_evaluate_reports_the_paper_columns(tiny_pipeline, tiny_stereo):
    ev = tiny_pipeline.evaluate(tiny_stereo)
    assert len(ev.rows) == len(tiny_stereo)
    summary = ev.summary()
    for key in ("epe", "d1", "ause_data", "ause_model", "ause_total", "ci95", "mean_data", "mean_model"):
        assert np.isfinite(summary[key]), key
    assert 0 <= summary["ci95"] <= 1 and 0 <= summary["d1"] <= 1
    assert summary["ause_data"] >= 0
    md = ev.to_markdown()
    assert "EPE" in md and "AUSE model" in md
    assert ev.to_csv().count("\n") == len(tiny_stereo) + 2


def test_save_load_roundtrip_identical(tiny_pipeline, tiny_stereo, tmp_path):
    path = tiny_pipeline.save(tmp_path / "m.bayesrisk")
    loaded = StereoUncertaintyPipeline.load(path)
    a = tiny_pipeline.predict(*_pair(tiny_stereo))
    b = loaded.predict(*_pair(tiny_stereo))
    for (name, x), y in zip(a.maps().items(), b.maps().values()):
        if "model" in name or "total" in name:
            # NUQ is refitted from the stored embeddings on load: equal up to float64 rounding
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)
    with pytest.raises(FileExistsError):
        tiny_pipeline.save(path)
    tiny_pipeline.save(path, overwrite=True)


def test_same_random_state_gives_identical_predictions(tiny_stereo, tiny_pipeline):
    other = clone(tiny_pipeline).fit(tiny_stereo)
    a = tiny_pipeline.predict(*_pair(tiny_stereo))
    b = other.predict(*_pair(tiny_stereo))
    np.testing.assert_array_equal(a.disparity, b.disparity)
    np.testing.assert_array_equal(a.model_uncertainty, b.model_uncertainty)


def test_regression_head_with_entropy_and_no_model_uncertainty(tiny_stereo):
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=(32, 48), head="regression",
                                     data_uncertainty="entropy", model_uncertainty=None, verbose=0)
    pipe.fit(tiny_stereo)
    pred = pipe.predict(*_pair(tiny_stereo))
    assert pred.model_uncertainty is None and pred.model_uncertainty_bound is None
    assert (pred.data_uncertainty >= 0).all() and (pred.data_uncertainty <= np.log(16) + 1e-4).all()
    summary = pipe.evaluate(tiny_stereo).summary()
    assert np.isnan(summary["ause_model"]) and np.isfinite(summary["ause_data"])


def test_mc_dropout_gives_positive_model_uncertainty(tiny_stereo):
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, model_uncertainty="mc_dropout",
                                     mc_samples=3, model_params={"dropout": 0.3}, verbose=0)
    pipe.fit(tiny_stereo)
    a = pipe.predict(*_pair(tiny_stereo))
    b = pipe.predict(*_pair(tiny_stereo))
    assert a.model_uncertainty.max() > 0
    np.testing.assert_array_equal(a.disparity, b.disparity)  # seeded passes: reproducible
    with pytest.raises(ValueError, match="dropout"):
        StereoUncertaintyPipeline(max_disp=16, model_uncertainty="mc_dropout", verbose=0).fit(tiny_stereo)


@pytest.mark.parametrize(
    "params, match",
    [
        ({"max_disp": 20}, "multiple of 16"),
        ({"head": "softmax"}, "head"),
        ({"data_uncertainty": "variance2"}, "data_uncertainty"),
        ({"model_uncertainty": "bootstrap"}, "model_uncertainty"),
        ({"model_params": {"max_disp": 32}}, "pipeline parameter"),
        ({"epochs": 0}, "epochs"),
    ],
)
def test_bad_parameters_are_named(tiny_stereo, params, match):
    with pytest.raises(ValueError, match=match):
        StereoUncertaintyPipeline(verbose=0, **{"max_disp": 16, **params}).fit(tiny_stereo)


def test_bad_images_are_named(tiny_pipeline, tiny_stereo):
    left, right = _pair(tiny_stereo)
    with pytest.raises(ValueError, match="differ in shape"):
        tiny_pipeline.predict(left, right[:, :, :60])
    bad = left.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        tiny_pipeline.predict(bad, right)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        tiny_pipeline.predict(left * 255, right * 255)
    with pytest.raises(ValueError, match="at least 16x16"):
        tiny_pipeline.predict(left[:, :8, :8], right[:, :8, :8])
    with pytest.raises(ValueError, match="shape"):
        tiny_pipeline.predict(np.zeros((4, 5, 6, 7)), np.zeros((4, 5, 6, 7)))
    with pytest.raises(TypeError, match="dtype"):
        tiny_pipeline.predict(np.array([["a"]], dtype=object), np.array([["a"]], dtype=object))


def test_unfitted_pipeline_refuses_to_predict(tiny_stereo):
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        StereoUncertaintyPipeline().predict(*_pair(tiny_stereo))


def test_nuq_bandwidth_selected_by_grid_search_with_the_ause_scorer(tiny_stereo, tmp_path):
    from sklearn.model_selection import GridSearchCV

    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.scorers import make_ause_scorer

    search = GridSearchCV(NUQKernelRegressor(n_neighbors=10), {"bandwidth": ["scott", 5.0]},
                          scoring=make_ause_scorer(kind="model"), cv=2)
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, nuq=search, nuq_pixels_per_image=40,
                                     verbose=0).fit(tiny_stereo)
    assert isinstance(pipe.nuq_, NUQKernelRegressor)
    assert pipe.nuq_.bandwidth == pipe.nuq_search_.best_params_["bandwidth"]
    pred = pipe.predict(*_pair(tiny_stereo))
    assert np.isfinite(pred.model_uncertainty).all()
    loaded = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "g.bayesrisk"))
    assert loaded.nuq_.bandwidth == pipe.nuq_.bandwidth
