"""StereoUncertaintyPipeline end to end on tiny synthetic data."""
import numpy as np
import pytest
import torch
from sklearn.base import clone

from bayesrisk.decomposition import HALF_GAUSSIAN_FACTOR
from bayesrisk.stereo import SyntheticStereo
from bayesrisk.stereo.pipeline import StereoPrediction, StereoUncertaintyPipeline
from bayesrisk.stereo.training import TrainConfig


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


def test_numpy_scalar_params_save(tiny_pipeline, tmp_path):
    """(docs/reliability.md C6) parameters as GridSearchCV.best_params_ holds them (numpy ints) save."""
    import copy

    pipe = copy.deepcopy(tiny_pipeline).set_params(batch_size=np.int64(2), lr=np.float64(1e-3))
    loaded = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "m.bayesrisk"))
    assert loaded.batch_size == 2 and type(loaded.batch_size) is int and loaded.lr == 1e-3


def test_same_random_state_gives_identical_predictions(tiny_stereo, tiny_pipeline):
    other = clone(tiny_pipeline).fit(tiny_stereo)
    a = tiny_pipeline.predict(*_pair(tiny_stereo))
    b = other.predict(*_pair(tiny_stereo))
    np.testing.assert_array_equal(a.disparity, b.disparity)
    np.testing.assert_array_equal(a.model_uncertainty, b.model_uncertainty)


def test_regression_head_with_entropy_and_no_model_uncertainty(tiny_stereo):
    pipe = StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=(32, 48), head="regression",
                                     data_uncertainty="entropy", model_uncertainty=None, verbose=0)
    pipe.fit(tiny_stereo)
    pred = pipe.predict(*_pair(tiny_stereo))
    assert pred.model_uncertainty is None and pred.model_uncertainty_bound is None
    assert (pred.data_uncertainty >= 0).all() and (pred.data_uncertainty <= np.log(16) + 1e-4).all()
    summary = pipe.evaluate(tiny_stereo).summary()
    assert np.isnan(summary["ause_model"]) and np.isfinite(summary["ause_data"])


def test_mc_dropout_gives_positive_model_uncertainty(tiny_stereo):
    pipe = StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=None, model_uncertainty="mc_dropout",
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
    with pytest.raises(NotFittedError):
        StereoUncertaintyPipeline().predict_disparity(*_pair(tiny_stereo))


@pytest.mark.parametrize("settings", [dict(), dict(point_estimate="mode", mode_radius=2),
                                      dict(point_estimate="median", inference_scale=0.75)])
def test_predict_disparity_is_the_disparity_of_predict(tiny_pipeline, tiny_stereo, settings):
    pipe = clone(tiny_pipeline)
    pipe.__dict__.update({k: v for k, v in tiny_pipeline.__dict__.items() if k.endswith("_")})
    pipe.set_params(**settings)
    left, right = _pair(tiny_stereo)
    alone = pipe.predict_disparity(left, right)
    full = pipe.predict(left, right, calibrated=False).disparity
    assert alone.shape == (32, 64) and alone.dtype == np.float32
    np.testing.assert_array_equal(alone, full)
    l2 = torch.stack([tiny_stereo[0]["left"], tiny_stereo[1]["left"]])
    r2 = torch.stack([tiny_stereo[0]["right"], tiny_stereo[1]["right"]])
    batch = pipe.predict_disparity(l2, r2)
    assert batch.shape == (2, 32, 64)
    np.testing.assert_allclose(batch[0], alone, atol=1e-4)  # a batch rounds the convolutions differently
    with pytest.raises(ValueError, match="differ in shape"):
        pipe.predict_disparity(left, right[:, :20])


def test_nuq_bandwidth_selected_by_grid_search_with_the_ause_scorer(tiny_stereo, tmp_path):
    from sklearn.model_selection import GridSearchCV

    from bayesrisk.metrics import make_ause_scorer
    from bayesrisk.nuq import NUQKernelRegressor

    search = GridSearchCV(NUQKernelRegressor(n_neighbors=10), {"bandwidth": ["scott", 5.0]},
                          scoring=make_ause_scorer(kind="model"), cv=2)
    pipe = StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=None, nuq=search, nuq_pixels_per_image=40,
                                     verbose=0).fit(tiny_stereo)
    assert isinstance(pipe.nuq_, NUQKernelRegressor)
    assert pipe.nuq_.bandwidth == pipe.nuq_search_.best_params_["bandwidth"]
    pred = pipe.predict(*_pair(tiny_stereo))
    assert np.isfinite(pred.model_uncertainty).all()
    loaded = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "g.bayesrisk"))
    assert loaded.nuq_.bandwidth == pipe.nuq_.bandwidth


# -- bins: n_bins / bin_spacing ----------------------------------------------------------------
_MAPS = ("disparity", "data_uncertainty", "model_uncertainty", "lower", "upper", "pmf")


def test_default_bins_are_bit_for_bit_the_one_pixel_head(tiny_pipeline, tiny_stereo):
    from bayesrisk.bins import make_bin_edges

    assert tiny_pipeline.n_bins is None and tiny_pipeline.bin_spacing == "uniform"
    assert tiny_pipeline.model_config_.uses_default_bins and tiny_pipeline.model_.head.edges is None
    np.testing.assert_array_equal(tiny_pipeline.bin_edges_, np.arange(17.0))
    # n_bins = max_disp spelled out: the same training and the same outputs, bit for bit
    explicit = clone(tiny_pipeline).set_params(n_bins=16, bin_spacing="uniform").fit(tiny_stereo)
    assert explicit.model_.head.edges is None
    np.testing.assert_array_equal(explicit.bin_edges_, make_bin_edges(16, 0.0, 16.0))
    assert [h["loss"] for h in explicit.history_] == [h["loss"] for h in tiny_pipeline.history_]
    a = tiny_pipeline.predict(*_pair(tiny_stereo, 1), return_pmf=True)
    b = explicit.predict(*_pair(tiny_stereo, 1), return_pmf=True)
    for name in _MAPS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.fixture(scope="module", params=["uniform", "log"])
def k8_pipeline(request, tiny_stereo):
    pipe = StereoUncertaintyPipeline(max_disp=16, n_bins=8, bin_spacing=request.param, epochs=2, batch_size=2,
                                     crop_size=None, nuq_pixels_per_image=40, random_state=0, verbose=0)
    return pipe.fit(tiny_stereo)


def test_k_bins_fit_and_predict_on_their_edges(k8_pipeline, tiny_stereo):
    from bayesrisk.bins import bin_centers, make_bin_edges

    pipe = k8_pipeline
    edges = make_bin_edges(8, 0.0, 16.0, spacing=pipe.bin_spacing)
    np.testing.assert_array_equal(pipe.bin_edges_, edges)
    assert pipe.model_.num_bins == 8 and pipe.model_.head.edges is not None
    assert [h["tsud"] for h in pipe.history_] == [False, True]
    assert all(np.isfinite(h["loss"]) for h in pipe.history_)
    pred = pipe.predict(*_pair(tiny_stereo), return_pmf=True)
    for name, arr in pred.maps().items():
        assert arr.shape == (32, 64) and np.isfinite(arr).all(), name
    assert pred.pmf.shape == (8, 32, 64)
    np.testing.assert_allclose(pred.pmf.sum(0), 1.0, atol=1e-5)
    centers = bin_centers(edges)
    mean = (pred.pmf * centers[:, None, None]).sum(0)
    np.testing.assert_allclose(mean, pred.disparity, atol=1e-4)
    np.testing.assert_allclose((pred.pmf * (centers[:, None, None] - mean) ** 2).sum(0), pred.data_uncertainty,
                               rtol=1e-3, atol=1e-3)
    assert ((pred.disparity >= 0) & (pred.disparity <= 16)).all()
    assert ((pred.lower <= pred.disparity) & (pred.disparity <= pred.upper)).all()
    assert np.isin(pred.lower, edges.astype(np.float32)).all() and np.isin(pred.upper, edges.astype(np.float32)).all()
    assert (pred.model_uncertainty >= 0).all()
    assert np.isfinite(pipe.evaluate(tiny_stereo).summary()["epe"])


def test_k_bins_strips_and_batches(k8_pipeline, tiny_stereo):
    from bayesrisk.stereo.synthetic import SyntheticStereo

    tall = SyntheticStereo(1, height=160, width=64, max_disp=16, seed=5)[0]
    pipe = clone(k8_pipeline).set_params(max_forward_pixels=96 * 64)
    for attr in ("model_", "model_config_", "bin_edges_", "nuq_"):
        setattr(pipe, attr, getattr(k8_pipeline, attr))
    strips = pipe.predict(tall["left"], tall["right"], return_pmf=True)
    assert strips.pmf.shape == (8, 160, 64) and np.isfinite(strips.disparity).all()
    l2 = torch.stack([tiny_stereo[0]["left"], tiny_stereo[1]["left"]])
    r2 = torch.stack([tiny_stereo[0]["right"], tiny_stereo[1]["right"]])
    assert k8_pipeline.predict(l2, r2, return_pmf=True).pmf.shape == (2, 8, 32, 64)


def test_k_bins_save_load_params_and_clone(k8_pipeline, tiny_stereo, tmp_path):
    params = k8_pipeline.get_params()
    assert params["n_bins"] == 8 and params["bin_spacing"] == k8_pipeline.bin_spacing
    assert clone(k8_pipeline).get_params() == params
    loaded = StereoUncertaintyPipeline.load(k8_pipeline.save(tmp_path / "k8.bayesrisk"))
    assert loaded.n_bins == 8 and loaded.bin_spacing == k8_pipeline.bin_spacing
    assert loaded.model_config_ == k8_pipeline.model_config_
    np.testing.assert_array_equal(loaded.bin_edges_, k8_pipeline.bin_edges_)
    a = k8_pipeline.predict(*_pair(tiny_stereo), return_pmf=True)
    b = loaded.predict(*_pair(tiny_stereo), return_pmf=True)
    for name in _MAPS:
        if name == "model_uncertainty":   # NUQ is refitted from the stored embeddings
            np.testing.assert_allclose(a.model_uncertainty, b.model_uncertainty, rtol=1e-12, atol=0)
        else:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_files_without_the_bins_parameters_load_as_default_bins(tiny_pipeline, tiny_stereo, tmp_path):
    import json

    from bayesrisk.persistence import load_checked, save_checked
    from bayesrisk.stereo.pipeline import PIPELINE_KIND

    path = tiny_pipeline.save(tmp_path / "new.bayesrisk")
    payload = load_checked(path, kind=PIPELINE_KIND)
    params, config = json.loads(payload["pipeline_params"]), json.loads(payload["model_config"])
    for d in (params, config):
        del d["n_bins"], d["bin_spacing"]
    payload["pipeline_params"], payload["model_config"] = json.dumps(params), json.dumps(config)
    old = save_checked(payload, tmp_path / "old.bayesrisk", kind=PIPELINE_KIND)
    loaded = StereoUncertaintyPipeline.load(old)
    assert loaded.n_bins is None and loaded.bin_spacing == "uniform" and loaded.model_.head.edges is None
    np.testing.assert_array_equal(loaded.predict(*_pair(tiny_stereo)).disparity,
                                  tiny_pipeline.predict(*_pair(tiny_stereo)).disparity)
    # edges that do not match the configuration are refused
    payload["bin_edges"] = torch.linspace(0, 16, 9, dtype=torch.float64)
    bad = save_checked(payload, tmp_path / "bad.bayesrisk", kind=PIPELINE_KIND)
    with pytest.raises(ValueError, match="bin edges"):
        StereoUncertaintyPipeline.load(bad)


def test_k_bins_with_mc_dropout(tiny_stereo):
    pipe = StereoUncertaintyPipeline(random_state=0, max_disp=16, n_bins=8, bin_spacing="log", epochs=1, crop_size=None,
                                     model_uncertainty="mc_dropout", mc_samples=2, model_params={"dropout": 0.3},
                                     verbose=0).fit(tiny_stereo)
    pred = pipe.predict(*_pair(tiny_stereo))
    assert pred.disparity.shape == (32, 64) and (pred.model_uncertainty >= 0).all()
    assert ((pred.disparity >= 0) & (pred.disparity <= 16)).all()


@pytest.mark.parametrize(
    "params, match",
    [
        ({"n_bins": 1}, "n_bins"),
        ({"n_bins": 8.0}, "n_bins"),
        ({"n_bins": True}, "n_bins"),
        ({"n_bins": "8"}, "n_bins"),
        ({"bin_spacing": "linear"}, "bin_spacing"),
        ({"head": "regression", "n_bins": 8}, "n_bins"),
        ({"head": "regression", "bin_spacing": "log"}, "bin_spacing"),
        ({"model_params": {"n_bins": 8}}, "pipeline parameter"),
        ({"model_params": {"bin_spacing": "log"}}, "pipeline parameter"),
    ],
)
def test_bad_bins_parameters_are_named(tiny_stereo, params, match):
    pipe = StereoUncertaintyPipeline(verbose=0, **{"max_disp": 16, **params})
    assert pipe.get_params()["n_bins"] == params.get("n_bins")  # __init__ stores them untouched
    with pytest.raises(ValueError, match=match):
        pipe.fit(tiny_stereo)


def test_refit_nuq_changes_only_the_model_uncertainty(tiny_pipeline, tiny_stereo):
    import copy

    from bayesrisk.nuq import NUQKernelRegressor

    s = tiny_stereo[0]
    before = tiny_pipeline.predict(s["left"], s["right"])
    view = copy.copy(tiny_pipeline)  # shares the network; the session fixture stays untouched
    view.refit_nuq(NUQKernelRegressor(bandwidth=0.5))
    after = view.predict(s["left"], s["right"])
    assert np.array_equal(before.disparity, after.disparity)
    assert np.array_equal(before.data_uncertainty, after.data_uncertainty)
    assert not np.allclose(before.model_uncertainty, after.model_uncertainty)
    assert view.nuq_.bandwidth == 0.5 and tiny_pipeline.nuq_ is not view.nuq_
    # refitting with the original estimator gives back the original maps
    view.refit_nuq(tiny_pipeline.nuq_)
    assert np.allclose(view.predict(s["left"], s["right"]).model_uncertainty, before.model_uncertainty, rtol=1e-10)


def test_refit_nuq_on_raw_embeddings_fits_a_new_projection(tiny_pipeline, tiny_stereo):
    import copy

    s = tiny_stereo[0]
    before = tiny_pipeline.predict(s["left"], s["right"])
    raw = tiny_pipeline.nuq_train_embeddings_
    assert tiny_pipeline.nuq_components is None and tiny_pipeline.embedding_projection_ is None
    view = copy.copy(tiny_pipeline)
    view.set_params(nuq_components=4)
    view.refit_nuq(embeddings=raw)
    assert view.embedding_projection_["components"].shape == (4, raw.shape[1])
    assert view.nuq_train_embeddings_.shape == (len(raw), 4)
    assert tiny_pipeline.nuq_train_embeddings_ is raw and tiny_pipeline.embedding_projection_ is None
    assert np.isfinite(view.predict(s["left"], s["right"]).model_uncertainty).all()
    view.set_params(nuq_components=None)  # back to the raw features: the original maps
    view.refit_nuq(tiny_pipeline.nuq_, embeddings=raw)
    assert view.embedding_projection_ is None
    assert np.allclose(view.predict(s["left"], s["right"]).model_uncertainty, before.model_uncertainty, rtol=1e-10)
    with pytest.raises(ValueError, match="one row per stored training target"):
        view.refit_nuq(embeddings=raw[:-1])
    bad = np.array(raw, copy=True)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        view.refit_nuq(embeddings=bad)


def test_refit_nuq_needs_stored_embeddings(tiny_stereo):
    pipe = StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=None, model_uncertainty=None, verbose=0)
    with pytest.raises(ValueError, match="model_uncertainty='nuq'"):
        pipe.fit(tiny_stereo).refit_nuq()


def test_load_does_not_repeat_the_truncation_warning(tiny_pipeline, tmp_path):
    import copy
    import warnings

    from bayesrisk.nuq import NUQKernelRegressor, TruncationWarning

    view = copy.copy(tiny_pipeline)  # shares the network; the session fixture stays untouched
    with pytest.warns(TruncationWarning):  # a bandwidth far too wide for 20 neighbours
        view.refit_nuq(NUQKernelRegressor(bandwidth=1e3))
    path = view.save(tmp_path / "wide.bayesrisk")
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncationWarning)
        loaded = StereoUncertaintyPipeline.load(path)
    assert loaded.nuq_.truncation_ratio_ > 0.05  # the same diagnostic, kept on the estimator


def test_residual_target_reports_the_excess_risk(tiny_pipeline, tiny_stereo):
    """nuq_target="residual": NUQ learns the network's residuals (its own disparity minus the
    ground truth on the training cells) and the model map is b_hat**2, its squared kernel mean."""
    import copy

    from bayesrisk.stereo.uncertainty import project

    view = copy.copy(tiny_pipeline)
    view.set_params(nuq_target="residual")
    view.fit_uncertainty(tiny_stereo)
    X_disp, y_disp = tiny_pipeline.extract_embeddings(tiny_stereo)
    np.testing.assert_array_equal(view.nuq_train_embeddings_, X_disp)  # the same cells at scale 1
    s = tiny_stereo[0]
    disp = tiny_pipeline.predict(s["left"], s["right"]).disparity
    # residual targets: the predicted disparity minus the ground truth (y_disp), per cell
    assert not np.allclose(view.nuq_train_targets_, y_disp)
    assert abs(np.mean(view.nuq_train_targets_ + y_disp) - disp[s["valid"].numpy()].mean()) < 3.0
    pred = view.predict(s["left"], s["right"], calibrated=False)
    np.testing.assert_array_equal(pred.disparity, tiny_pipeline.predict(s["left"], s["right"]).disparity)
    # the model map on the 1/4 grid, recomputed from the fitted NUQ: mean**2
    _, emb = view._forward(s["left"][None], s["right"][None])
    flat = project(emb[0].permute(1, 2, 0).reshape(-1, emb.shape[1]).numpy(), view.embedding_projection_)
    u = view.nuq_.predict_uncertainty(flat)
    cells = (u.mean ** 2).reshape(emb.shape[-2:])
    assert pred.model_uncertainty.mean() == pytest.approx(cells.mean(), rel=0.3)  # bilinear keeps the mean
    np.testing.assert_allclose(np.ravel(pred.tau2_cells), u.model)  # the shift tools still read tau**2
    with pytest.raises(ValueError, match="nuq_target"):
        clone(view).set_params(nuq_target="bias").check_params()


def test_scaled_residual_target_is_the_residual_in_units_of_the_pmf_spread(tiny_pipeline, tiny_stereo):
    """nuq_target="scaled_residual": the same cells, targets residual / sqrt(cell U_d + floor),
    and the model map is that cell spread times b_hat**2."""
    import copy

    from bayesrisk.stereo.uncertainty import SCALED_RESIDUAL_FLOOR, NUQMaps, cell_spread

    plain, scaled = copy.copy(tiny_pipeline), copy.copy(tiny_pipeline)
    plain.set_params(nuq_target="residual")
    scaled.set_params(nuq_target="scaled_residual")
    Xr, r = plain.extract_embeddings(tiny_stereo)
    Xs, z = scaled.extract_embeddings(tiny_stereo)
    np.testing.assert_array_equal(Xr, Xs)
    ratio = r[np.abs(z) > 1e-6] / z[np.abs(z) > 1e-6]
    assert (ratio >= np.sqrt(SCALED_RESIDUAL_FLOOR) * 0.999).all()  # sqrt(U_d + floor), same sign
    assert np.ptp(ratio) > 0  # a per-cell scale, not one constant
    scaled.fit_uncertainty(tiny_stereo)
    s = tiny_stereo[0]
    _, emb = scaled._forward(s["left"][None], s["right"][None])
    data = torch.from_numpy(np.asarray(scaled.predict(s["left"], s["right"], calibrated=False).data_uncertainty))[None]
    maps = NUQMaps(scaled.nuq_, scaled.embedding_projection_, 1, "scaled_residual")
    with_spread = maps.tau2(emb, (32, 64), data=data)
    without = NUQMaps(scaled.nuq_, scaled.embedding_projection_, 1, "residual").tau2(emb, (32, 64))
    spread = cell_spread(data, emb.shape[-2:])
    assert float(spread.min()) >= SCALED_RESIDUAL_FLOOR
    pred = scaled.predict(s["left"], s["right"], calibrated=False)
    np.testing.assert_allclose(pred.model_uncertainty, with_spread[0].numpy(), rtol=1e-6)
    assert not np.allclose(with_spread, without)
    with pytest.raises(ValueError, match="needs the data variance"):
        maps.tau2(emb, (32, 64))
    with pytest.raises(ValueError, match="scaled_residual"):
        clone(scaled).set_params(data_uncertainty="entropy").check_params()
    # without NUQ the target is not used, so a recipe may carry it (the experiment profiles do)
    clone(scaled).set_params(data_uncertainty="entropy", model_uncertainty=None).check_params()


pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


class _Edited(torch.utils.data.Dataset):
    """SyntheticStereo 64x96 (max_disp 32) samples with ``fn(index, sample)`` applied; counts reads."""

    def __init__(self, fn=None, n=2):
        self.base, self.fn, self.n, self.reads = SyntheticStereo(n, height=64, width=96, max_disp=32, seed=0), fn, n, 0

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        self.reads += 1
        s = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in self.base[i].items()}
        return s if self.fn is None else self.fn(i, s)


def _corner_1000(i, s):
    if i == 1:
        s["disparity"][-2:, -2:] = 1000.0
        s["valid"][-2:, -2:] = True
    return s


def _pipe(**kw):
    params = dict(max_disp=32, epochs=1, batch_size=2, crop_size=(32, 48), nuq_pixels_per_image=20, random_state=0, verbose=0)
    params.update(kw)
    return StereoUncertaintyPipeline(**params)


def _no_training(monkeypatch):
    import bayesrisk.stereo.pipeline as pl

    def boom(*a, **k):
        raise AssertionError("training started before the data was checked")
    monkeypatch.setattr(pl, "train_stereo_model", boom)


# --------------------------------------------------------------------------- bad inputs to the pipeline: predict, fit, evaluate
@pytest.fixture(scope="module")
def pipe():
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    return StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=20,
                                     verbose=0).fit(ds)


IMG = np.random.default_rng(1).integers(0, 256, (32, 64, 3), dtype=np.uint8)


@pytest.mark.parametrize("left, right, exc, match", [
    (np.full((32, 64, 3), np.nan, np.float32), IMG, ValueError, "left contains NaN or inf"),
    (IMG, np.full((32, 64, 3), np.inf, np.float32), ValueError, "right contains NaN or inf"),
    (IMG.astype(np.float32), IMG, ValueError, r"left float values of dtype float32 must lie in \[0, 1\].*divide by 255"),
    (IMG, IMG[:, :48], ValueError, "left and right images differ in shape"),
    (IMG[:8, :8], IMG[:8, :8], ValueError, "at least 16x16 px, got 8x8"),
    (IMG.astype(object), IMG, TypeError, "left must be a numeric image array, got dtype object"),
    (IMG[None], IMG[None], ValueError, r"left must be an \(H, W\) or \(H, W, 3\) image array"),
    (IMG[:0], IMG[:0], ValueError, "left is empty"),
    (torch.rand(2, 32, 64), torch.rand(2, 32, 64), ValueError, r"left tensor must be \(3, H, W\)"),
    (IMG[..., :2], IMG[..., :2], ValueError, "left must be an"),
])
def test_pipeline_predict_rejects(pipe, left, right, exc, match):
    with pytest.raises(exc, match=match):
        pipe.predict(left, right)


def test_pipeline_predict_accepted_variants(pipe):
    """Grayscale (expanded to 3 channels), float16 in [0, 1], RGBA, odd sizes, bool: finite maps."""
    ref = pipe.predict(IMG, IMG)
    gray = IMG[..., 0]
    for left, right, shape in [
        (gray, gray, (32, 64)),
        ((IMG / 255).astype(np.float16), (IMG / 255).astype(np.float16), (32, 64)),
        (np.dstack([IMG, np.full((32, 64), 255, np.uint8)]), IMG, (32, 64)),
        (IMG[:17, :33], IMG[:17, :33], (17, 33)),
    ]:
        pred = pipe.predict(left, right)
        for name, arr in pred.maps().items():
            assert arr.shape == shape and np.isfinite(arr).all(), name
    assert np.isfinite(ref.total_uncertainty).all() and (ref.total_uncertainty >= 0).all()
    with pytest.raises(ValueError, match="confidence_level must be in"):
        pipe.predict(IMG, IMG, confidence_level=1.5)


def test_pipeline_unfitted():
    from sklearn.exceptions import NotFittedError

    from bayesrisk.stereo import StereoUncertaintyPipeline

    with pytest.raises(NotFittedError):
        StereoUncertaintyPipeline().predict(IMG, IMG)


class _Modified(torch.utils.data.Dataset):
    def __init__(self, fn, n=2):
        from bayesrisk.stereo import SyntheticStereo

        self.base, self.fn, self.n = SyntheticStereo(n, height=32, width=64, max_disp=16, seed=0), fn, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        s = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in self.base[i].items()}
        return self.fn(s)


def _gt_value(value):
    def fn(s):
        s["disparity"][0, :4] = value
        s["valid"][0, :4] = True
        return s
    return fn


def _small(s):
    for k in ("left", "right"):
        s[k] = s[k][..., :8, :8]
    for k in ("disparity", "valid"):
        s[k] = s[k][:8, :8]
    return s


def _no_valid(s):
    s["valid"][:] = False
    return s


def _drop_gt(s):
    del s["disparity"]
    return s


def _tiny():
    from bayesrisk.stereo import StereoUncertaintyPipeline

    return StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=20, verbose=0)


@pytest.mark.parametrize("fn, exc, match", [
    (_small, ValueError, "multiples of 16.*8x8"),
    (_no_valid, ValueError, "no valid ground-truth pixels"),
    (_drop_gt, ValueError, "need a 'disparity' entry"),
])
def test_pipeline_fit_rejects(fn, exc, match):
    with pytest.raises(exc, match=match):
        _tiny().fit(_Modified(fn))


def test_pipeline_fit_rejects_empty_and_small_crops():
    with pytest.raises(ValueError, match="dataset is empty"):
        _tiny().fit([])
    from bayesrisk.stereo import StereoUncertaintyPipeline

    with pytest.raises(ValueError, match="max_disp must be a positive multiple of 16"):
        StereoUncertaintyPipeline(max_disp=20, verbose=0).fit(_Modified(lambda s: s))
    with pytest.raises(ValueError, match=r"smaller than the crop size 64x64"):
        StereoUncertaintyPipeline(random_state=0, max_disp=16, crop_size=(64, 64), epochs=1, verbose=0).fit(_Modified(lambda s: s))


def test_pipeline_fit_nan_image_raises():
    def nan_left(s):
        s["left"][0, 0, 0] = float("nan")
        return s
    with pytest.raises((ValueError, FloatingPointError), match="(?i)non-finite|nan"):
        _tiny().fit(_Modified(nan_left))


def test_pipeline_fit_nan_gt_marked_valid_named_before_training():
    with pytest.raises(ValueError, match=r"disparity.*(NaN|non-finite).*valid"):
        _tiny().fit(_Modified(_gt_value(float("nan"))))


def test_pipeline_fit_negative_gt_marked_valid_raises():
    with pytest.raises(ValueError, match=r"disparity.*negative"):
        _tiny().fit(_Modified(_gt_value(-3.0)))


def test_evaluate_negative_gt_raises(pipe):
    from bayesrisk.stereo.evaluation import evaluate_prediction

    pred = pipe.predict(IMG, IMG)
    with pytest.raises(ValueError, match=r"gt.*negative"):
        evaluate_prediction(pred, np.full((32, 64), -5, np.float32), np.ones((32, 64), bool))


def test_evaluate_nonfinite_gt_is_excluded(pipe):
    """Documented: evaluate_maps drops non-finite ground truth from ``valid``."""
    from bayesrisk.stereo.evaluation import evaluate_prediction

    pred = pipe.predict(IMG, IMG)
    gt = np.full((32, 64), 5, np.float32)
    gt[:4] = np.nan
    row = evaluate_prediction(pred, gt, np.ones((32, 64), bool))
    assert row["n_valid"] == 28 * 64 and np.isfinite(row["epe"]) and np.isfinite(row["ause_total"])
    with pytest.raises(ValueError, match="shape mismatch: gt"):
        evaluate_prediction(pred, gt[:10], np.ones((10, 64), bool))


def test_evaluate_image_without_valid_gt_warns(pipe):
    from bayesrisk.stereo.evaluation import evaluate_prediction

    pred = pipe.predict(IMG, IMG)
    with pytest.warns(UserWarning, match="no valid ground truth"):
        evaluate_prediction(pred, np.zeros((32, 64), np.float32), np.zeros((32, 64), bool), name="x")


def test_pipeline_gray_left_colour_right_warns(pipe):
    with pytest.warns(UserWarning, match="grayscale"):
        pipe.predict(IMG[..., 0], IMG)


def test_pipeline_evaluate_rejects_samples_without_gt(pipe):
    with pytest.raises(ValueError, match="has no ground truth"):
        pipe.evaluate(_Modified(_drop_gt))


def test_pipeline_image_dtypes_issue24(pipe):
    """a uint8 tensor is read like a uint8 array (it was told to "pass uint8 images");
    an int64 array is named as such, not as "float values" (weak messages); a uint16 array of
    8-bit values warns before it is divided by 65535 (S11)."""
    ref = pipe.predict(IMG, IMG)
    t = torch.from_numpy(IMG).permute(2, 0, 1)
    np.testing.assert_array_equal(pipe.predict(t, t).disparity, ref.disparity)
    with pytest.raises(ValueError, match=r"values of dtype int64 must lie in \[0, 1\].*as uint8"):
        pipe.predict(IMG.astype(np.int64), IMG.astype(np.int64))
    with pytest.warns(UserWarning, match=r"uint16 image whose values are all <= 255.*astype\(np.uint8\)"):
        pipe.predict(IMG.astype(np.uint16), IMG.astype(np.uint16))


def test_pipeline_evaluate_and_calibrate_take_numpy_samples(pipe):
    """(docs/reliability.md C4) sample dicts holding numpy arrays (not tensors) failed with `.numpy`."""
    import copy

    from bayesrisk.stereo import SyntheticStereo

    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=3)
    as_numpy = [{k: (v.permute(1, 2, 0).numpy() if k in ("left", "right") else v.numpy() if torch.is_tensor(v) else v)
                 for k, v in ds[i].items()} for i in range(2)]  # (H, W, 3) images, (H, W) maps
    ev = pipe.evaluate(as_numpy)
    ref = pipe.evaluate(ds)
    assert ev.summary()["epe"] == pytest.approx(ref.summary()["epe"])
    copy.copy(pipe).calibrate(as_numpy)


# --------------------------------------------------------------------------- every image a step uses is checked before training
def test_out_of_range_gt_outside_the_crops_is_refused_before_training(monkeypatch):
    _no_training(monkeypatch)
    with pytest.raises(ValueError, match=r"dataset sample .*: disparity has 4 values >= max_disp=32"):
        _pipe().fit(_Edited(_corner_1000))


def test_bad_nuq_dataset_is_refused_before_training(monkeypatch):
    _no_training(monkeypatch)
    with pytest.raises(ValueError, match=r"nuq_dataset sample .*: disparity has 4 values >= max_disp"):
        _pipe().fit(_Edited(), nuq_dataset=_Edited(_corner_1000))
    nan_image = _Edited(lambda i, s: (s["right"].__setitem__((0, 3, 3), float("nan")), s)[1])
    with pytest.raises(ValueError, match=r"nuq_dataset sample .*: the right image contains NaN"):
        _pipe().fit(_Edited(), nuq_dataset=nan_image)


def test_no_valid_gt_anywhere_is_refused_before_training(monkeypatch):
    _no_training(monkeypatch)

    def none_valid(i, s):
        s["valid"][:] = False
        return s
    with pytest.raises(ValueError, match=r"no valid ground-truth pixels in the dataset"):
        _pipe().fit(_Edited(none_valid))


def test_nan_gt_at_invalid_pixels_fits():
    """NaN where valid is False is the documented way to mark unknown ground truth."""
    def nan_unknown(i, s):
        s["disparity"][:5] = float("nan")
        s["valid"][:5] = False
        return s
    pipe = _pipe(crop_size=None, max_disp=32).fit(_Edited(nan_unknown))
    assert np.isfinite(pipe.nuq_train_targets_).all() and len(pipe.nuq_train_targets_) > 0


# --------------------------------------------------------------------------- predict on no pairs
def test_predict_with_zero_pairs_is_refused(tiny_pipeline):
    empty = torch.zeros(0, 3, 32, 64)
    with pytest.raises(ValueError, match=r"left holds no images \(a batch of 0"):
        tiny_pipeline.predict(empty, empty)


# --------------------------------------------------------------------------- weight decay must be finite
@pytest.mark.parametrize("wd", [float("inf"), float("nan"), -1.0])
def test_weight_decay_must_be_finite(wd):
    with pytest.raises(ValueError, match="weight_decay must be a finite number >= 0"):
        TrainConfig(weight_decay=wd)
