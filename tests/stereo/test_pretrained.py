"""The pieces behind the shipped model: real-scene loader, augmentation, inference scale,
calibration, compact NUQ features, checkpoint -> pipeline, pretrained() and the recipe."""
import copy
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from bayesrisk.stereo.augment import AugmentedCrops, StereoAugment
from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

SHARED_REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def _sample(h=64, w=128, d=10.0):
    rng = np.random.default_rng(0)
    left = torch.from_numpy(rng.random((3, h, w), dtype=np.float32))
    disp = torch.full((h, w), d)
    valid = torch.ones(h, w, dtype=torch.bool)
    valid[:4] = False
    return {"left": left, "right": left.clone(), "disparity": disp, "valid": valid, "name": "s"}


# ----------------------------------------------------------------------------- augmentation
def test_augment_scales_disparity_with_the_horizontal_factor():
    aug = StereoAugment((32, 64), scale_range=(0.5, 0.5), stretch_prob=0.0, eraser_prob=0, vflip_prob=0)
    out = aug(_sample(h=128, w=256), np.random.default_rng(1))
    assert out["left"].shape == (3, 32, 64) and out["disparity"].shape == (32, 64)
    d = out["disparity"][out["valid"]]
    assert torch.allclose(d, torch.full_like(d, 5.0))  # 10 px at half width = 5 px


def test_augment_is_a_pure_function_of_the_generator_and_changes_per_epoch():
    ds = AugmentedCrops([_sample()], StereoAugment((32, 64)), seed=3)
    a, b = ds[0], ds[0]
    assert torch.equal(a["left"], b["left"]) and torch.equal(a["disparity"], b["disparity"])
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["left"], a["left"])


def test_augment_invalidates_disparities_beyond_max_disp_and_keeps_views_consistent():
    aug = StereoAugment((32, 64), scale_range=(1.0, 1.0), stretch_prob=0, max_disp=8, asymmetric_prob=0,
                        blur_prob=0, jpeg_prob=0, noise_std=(0, 0), eraser_prob=0, vflip_prob=0)
    out = aug(_sample(d=10.0), np.random.default_rng(0))
    assert not out["valid"].any()
    # symmetric colour jitter on identical views keeps them identical
    assert torch.allclose(out["left"], out["right"], atol=1e-6)


def test_augment_eraser_only_touches_the_right_view():
    aug = StereoAugment((64, 128), scale_range=(1.0, 1.0), stretch_prob=0, eraser_prob=1.0, asymmetric_prob=0,
                        blur_prob=0, jpeg_prob=0, noise_std=(0, 0), vflip_prob=0, brightness=0, contrast=0,
                        saturation=0, hue=0, gamma=(1, 1))
    out = aug(_sample(h=128, w=256), np.random.default_rng(0))
    # identical views and an identity colour jitter: they differ only inside the erased rectangles
    differs = (out["left"] - out["right"]).abs().amax(dim=0) > 1e-4
    assert 0.02 < differs.float().mean() < 0.9
    fill = out["right"][:, differs]
    assert torch.allclose(fill, fill[:, :1].expand_as(fill), atol=1e-5)  # one flat fill colour


def test_augment_rejects_bad_settings():
    with pytest.raises(ValueError, match="scale_range"):
        StereoAugment((32, 64), scale_range=(0, 1))
    with pytest.raises(ValueError, match="eraser_prob"):
        StereoAugment((32, 64), eraser_prob=2)


# ----------------------------------------------------------------------------- real scenes
@pytest.mark.skipif(not SHARED_REAL.is_dir(), reason="the shared real scenes are not on this machine")
def test_real_scenes_decode_each_layout():
    from bayesrisk.stereo.datasets import RealScenes

    ds = RealScenes(SHARED_REAL, scenes=["ETH3D/terrace_2s", "KITTI2012/000070_10", "Middlebury2006/Aloe_half"],
                    offsets={"Middlebury2006/Aloe_half": 0.5}, max_disp=256)
    for i, (lo, hi) in enumerate([(8.0, 17.5), (4.0, 148.0), (21.9, 106.1)]):
        s = ds[i]
        d = s["disparity"][s["valid"]]
        assert lo <= float(d.min()) and float(d.max()) <= hi, (s["name"], float(d.min()), float(d.max()))
    with pytest.raises(FileNotFoundError, match="not found"):
        RealScenes(SHARED_REAL, scenes=["ETH3D/nope"])


def test_real_scenes_refuse_an_unknown_layout(tmp_path):
    from bayesrisk.stereo.datasets import RealScenes

    (tmp_path / "Other" / "x").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no scene folders recognised"):
        RealScenes(tmp_path)


# ----------------------------------------------------------------------------- inference scale
def test_inference_scale_returns_maps_at_input_size_in_input_pixels(tiny_pipeline, tiny_stereo):
    s = tiny_stereo[0]
    pipe = copy.copy(tiny_pipeline)
    full = pipe.predict(s["left"], s["right"])
    pipe.inference_scale = 0.5
    half = pipe.predict(s["left"], s["right"])
    assert half.disparity.shape == full.disparity.shape and half.inference_scale == 0.5
    # the same as predicting the resized pair at scale 1, upsampled and doubled back to input px
    from bayesrisk.stereo.inference_scale import resize_images, resize_map

    lt, rt = resize_images(s["left"][None], 0.5), resize_images(s["right"][None], 0.5)
    pipe.inference_scale = 1.0
    small = pipe.predict(lt, rt)
    expected = resize_map(torch.from_numpy(small.disparity), full.disparity.shape) * 2.0
    np.testing.assert_allclose(half.disparity, expected[0].numpy(), rtol=1e-5, atol=1e-5)
    exp_var = resize_map(torch.from_numpy(small.data_uncertainty), full.disparity.shape) * 4.0
    np.testing.assert_allclose(half.data_uncertainty, exp_var[0].numpy(), rtol=1e-4, atol=1e-5)


def test_inference_scale_validation_and_pmf_refusal(tiny_pipeline, tiny_stereo):
    s = tiny_stereo[0]
    pipe = copy.copy(tiny_pipeline)
    for bad in (0, 4.5, "big", True):
        pipe.inference_scale = bad
        with pytest.raises(ValueError, match="inference_scale"):
            pipe.predict(s["left"], s["right"])
    pipe.inference_scale = 0.5
    with pytest.raises(ValueError, match="return_pmf"):
        pipe.predict(s["left"], s["right"], return_pmf=True)


def test_enlarged_inference_and_the_auto_upper_limit(tiny_pipeline, tiny_stereo, monkeypatch):
    import bayesrisk.stereo.pipeline as pipeline_module
    from bayesrisk.stereo import inference_scale as isc

    s = tiny_stereo[0]
    pipe = copy.copy(tiny_pipeline)
    pipe.inference_scale = 2.0
    big = pipe.predict(s["left"], s["right"])
    assert big.inference_scale == 2.0 and big.disparity.shape == tuple(s["left"].shape[-2:])
    # "auto" on a scene whose disparities are small: bounded by max_auto_scale
    calls = []

    def small_disparities(logits, centers, dim):
        calls.append(1)
        return torch.full(logits.shape[:dim] + logits.shape[dim + 1:], 1.0), None

    monkeypatch.setattr(isc, "pmf_moments", small_disparities)
    big_images = torch.rand(1, 3, 96, 128), torch.rand(1, 3, 96, 128)
    forward = pipe._forward
    centers = torch.arange(16) + 0.5
    assert isc.resolve_scale("auto", forward, *big_images, centers, 16) == 1.0          # default: never enlarge
    assert isc.resolve_scale("auto", forward, *big_images, centers, 16, 2.5) == 2.5     # capped by the limit
    assert len(calls) == 2
    with pytest.raises(ValueError, match="max_auto_scale must be a number in"):
        isc.resolve_scale("auto", forward, *big_images, centers, 16, 0.5)
    pipe.max_auto_scale = 5
    with pytest.raises(ValueError, match="max_auto_scale"):
        pipe.check_params()
    assert pipeline_module.check_max_auto_scale(1) == 1.0


def test_auto_scale_does_not_enlarge_very_elongated_pairs(tiny_pipeline, monkeypatch):
    """(docs/reliability.md Also) "auto" enlarged a 4000x64 pair 1.28 times (28 s against 3.5 s): beyond
    AUTO_MAX_ASPECT it runs at 1 with a warning; a normal pair is enlarged as before."""
    from bayesrisk.stereo import inference_scale as isc

    monkeypatch.setattr(isc, "pmf_moments", lambda logits, centers, dim: (
        torch.full(logits.shape[:dim] + logits.shape[dim + 1:], 1.0), None))
    centers = torch.arange(16) + 0.5
    normal = torch.rand(1, 3, 64, 256)
    assert isc.resolve_scale("auto", tiny_pipeline._forward, normal, normal, centers, 16, 2.0) == 2.0
    for shape in ((64, 8 * 64 + 16), (8 * 64 + 16, 64)):
        wide = torch.rand(1, 3, *shape)
        with pytest.warns(UserWarning, match=r"would enlarge this .* pair 2\.00 times.*inference_scale=<number>"):
            assert isc.resolve_scale("auto", tiny_pipeline._forward, wide, wide, centers, 16, 2.0) == 1.0
    assert isc.resolve_scale(2.0, tiny_pipeline._forward, wide, wide, centers, 16) == 2.0  # a number is obeyed


def test_auto_scale_probe_runs_at_a_quarter_of_the_size(tiny_pipeline):
    """The coarse pass of "auto" at AUTO_PROBE_SCALE (0.25); half size when the quarter would be under
    32 px; no pass (factor 1) under 64 px."""
    from bayesrisk.stereo import inference_scale as isc

    shapes = []

    def forward(lt, rt):
        shapes.append(tuple(lt.shape[-2:]))
        return tiny_pipeline._forward(lt, rt)

    centers = torch.as_tensor(tiny_pipeline.bin_edges_[:-1] + 0.5, dtype=torch.float32)
    for hw, probe in (((160, 256), (40, 64)), ((96, 128), (48, 64)), ((48, 256), None)):
        shapes.clear()
        pair = torch.rand(1, 3, *hw)
        s = isc.resolve_scale("auto", forward, pair, pair, centers, tiny_pipeline.max_disp, 1.5)
        assert shapes == ([probe] if probe else []), hw
        assert 0 < s <= 1.5


def test_auto_scale_is_one_for_small_images(tiny_pipeline, tiny_stereo):
    pipe = copy.copy(tiny_pipeline)
    pipe.inference_scale = "auto"
    assert pipe.predict(tiny_stereo[0]["left"], tiny_stereo[0]["right"]).inference_scale == 1.0


# ----------------------------------------------------------------------------- calibration
def test_calibrate_sets_scales_and_conformal_interval(tiny_pipeline, tiny_stereo):
    pipe = copy.copy(tiny_pipeline)
    pipe.calibrate(tiny_stereo)
    cal = pipe.calibration_
    assert cal["data_scale"] >= 0 and cal["model_scale"] >= 0 and cal["n_pixels"] > 0
    s = tiny_stereo[1]
    pred = pipe.predict(s["left"], s["right"], confidence_level=0.9)
    raw = pipe.predict(s["left"], s["right"], calibrated=False)
    np.testing.assert_allclose(pred.data_uncertainty, cal["data_scale"] * raw.data_uncertainty, rtol=1e-5, atol=1e-8)
    half = (pred.upper - pred.lower) / 2
    from bayesrisk.stereo.calibration import conformal_quantile

    q = conformal_quantile(cal["scores"], 0.9)
    mask = pred.lower > 0  # the lower bound is clipped at 0 px
    np.testing.assert_allclose(half[mask], q * np.sqrt(pred.total_uncertainty[mask]), rtol=1e-4)
    # in-sample, the conformal interval covers at least the nominal share of the calibration pixels
    cover = []
    for i in range(len(tiny_stereo)):
        t = tiny_stereo[i]
        p = pipe.predict(t["left"], t["right"], confidence_level=0.9)
        v = t["valid"].numpy()
        g = t["disparity"].numpy()
        cover.append(((g >= p.lower) & (g <= p.upper))[v])
    assert np.concatenate(cover).mean() >= 0.85


def test_calibration_survives_save_load_and_refit_drops_it(tiny_pipeline, tiny_stereo, tmp_path):
    pipe = copy.copy(tiny_pipeline)
    pipe.calibrate(tiny_stereo)
    pipe.training_info_ = {"datasets": ["synthetic"]}
    path = pipe.save(tmp_path / "m.bayesrisk")
    back = StereoUncertaintyPipeline.load(path)
    assert back.calibration_["data_scale"] == pipe.calibration_["data_scale"]
    np.testing.assert_array_equal(back.calibration_["scores"], pipe.calibration_["scores"])
    assert back.training_info_ == {"datasets": ["synthetic"]}
    s = tiny_stereo[0]
    np.testing.assert_allclose(back.predict(s["left"], s["right"]).upper, pipe.predict(s["left"], s["right"]).upper,
                               rtol=1e-6)
    back.refit_nuq()
    assert back.calibration_ is None


def test_score_exponent_sets_the_interval_half_width_and_survives_save_load(tiny_pipeline, tiny_stereo, tmp_path):
    """calibrate(score_exponent=g): scores |e| / total**g, half-width q total**g; the exponent is
    stored and saved; a calibration without it (an older file) reads as 0.5."""
    from bayesrisk.stereo.calibration import calibrated_maps, conformal_quantile

    pipe = copy.copy(tiny_pipeline)
    pipe.calibrate(tiny_stereo, score_exponent=0.7)
    cal = pipe.calibration_
    assert cal["score_exponent"] == 0.7
    s = tiny_stereo[1]
    pred = pipe.predict(s["left"], s["right"], confidence_level=0.9)
    half = (pred.upper - pred.lower) / 2
    mask = pred.lower > 0
    q = conformal_quantile(cal["scores"], 0.9)
    np.testing.assert_allclose(half[mask], q * pred.total_uncertainty[mask] ** 0.7, rtol=1e-4)
    # in-sample coverage still at least about the nominal share with the other score
    cover = []
    for i in range(len(tiny_stereo)):
        t = tiny_stereo[i]
        p = pipe.predict(t["left"], t["right"], confidence_level=0.9)
        cover.append(((t["disparity"].numpy() >= p.lower) & (t["disparity"].numpy() <= p.upper))[t["valid"].numpy()])
    assert np.concatenate(cover).mean() >= 0.85
    back = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "g.bayesrisk"))
    assert back.calibration_["score_exponent"] == 0.7
    np.testing.assert_allclose(back.predict(s["left"], s["right"]).upper, pipe.predict(s["left"], s["right"]).upper,
                               rtol=1e-6)
    old = {k: v for k, v in cal.items() if k != "score_exponent"}
    mean, data = torch.full((1, 2, 2), 5.0), torch.full((1, 2, 2), 4.0)
    _, _, (lo, hi) = calibrated_maps(old, mean, data, None, 0.9)
    q = conformal_quantile(old["scores"], 0.9)
    np.testing.assert_allclose(hi.numpy(), 5.0 + q * np.sqrt(4.0 * old["data_scale"]), rtol=1e-5)


@pytest.mark.parametrize("bad", [0, -0.5, 2.5, True, "0.6", float("nan")])
def test_score_exponent_out_of_range_is_named(tiny_pipeline, tiny_stereo, bad):
    pipe = copy.copy(tiny_pipeline)
    with pytest.raises(ValueError, match=r"score_exponent must be a number in \(0, 2\]"):
        pipe.calibrate(tiny_stereo, score_exponent=bad)


def test_calibrate_refuses_non_variance_data_maps(tiny_pipeline, tiny_stereo):
    pipe = copy.copy(tiny_pipeline)
    pipe.data_uncertainty = "entropy"
    with pytest.raises(ValueError, match="variance"):
        pipe.calibrate(tiny_stereo)


def test_too_few_calibration_scores_warn_and_pixels_per_image_is_named(tiny_pipeline, tiny_stereo):
    """a level the scores cannot support gave [0, inf] silently (S6); the tabular
    calibrator's InfiniteIntervalWarning now says so. pixels_per_image=0 blamed zero variances."""
    from bayesrisk.calibration import InfiniteIntervalWarning

    pipe = copy.copy(tiny_pipeline)
    with pytest.raises(ValueError, match="pixels_per_image must be an integer >= 1"):
        pipe.calibrate(tiny_stereo, pixels_per_image=0)
    pipe.calibrate(tiny_stereo, pixels_per_image=1)  # 4 images: 4 scores
    s = tiny_stereo[0]
    with pytest.warns(InfiniteIntervalWarning, match=r"4 calibration samples .* \[0, inf\) px"):
        pred = pipe.predict(s["left"], s["right"], confidence_level=0.9)
    assert np.isinf(pred.upper).all()
    pipe.calibrate(tiny_stereo)
    with pytest.warns(InfiniteIntervalWarning):
        pipe.predict(s["left"], s["right"], confidence_level=0.99999)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InfiniteIntervalWarning)
        pipe.predict(s["left"], s["right"], confidence_level=0.9)


# ----------------------------------------------------------------------------- compact NUQ
def test_pca_float16_features_are_stored_losslessly(tiny_stereo, tmp_path):
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, batch_size=2, crop_size=None, nuq_pixels_per_image=40,
                                     nuq_components=4, nuq_query_stride=2, random_state=0, verbose=0).fit(tiny_stereo)
    assert pipe.nuq_train_embeddings_.shape[1] == 4
    np.testing.assert_array_equal(pipe.nuq_train_embeddings_.astype(np.float16).astype(np.float32),
                                  pipe.nuq_train_embeddings_)
    back = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "p.bayesrisk"))
    s = tiny_stereo[0]
    np.testing.assert_allclose(back.predict(s["left"], s["right"]).model_uncertainty,
                               pipe.predict(s["left"], s["right"]).model_uncertainty, rtol=1e-6)
    with pytest.raises(ValueError, match="nuq_components"):
        StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, nuq_components=10_000, verbose=0).fit(tiny_stereo)


# ----------------------------------------------------------------------------- checkpoints, shipped model
def test_from_checkpoint_rebuilds_the_trained_network(tiny_stereo, tmp_path):
    ckpt = tmp_path / "ckpt.bayesrisk"
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, batch_size=2, crop_size=None, model_uncertainty=None,
                                     random_state=0, verbose=0).fit(tiny_stereo, checkpoint_path=ckpt)
    back = StereoUncertaintyPipeline.from_checkpoint(ckpt, verbose=0, nuq_pixels_per_image=20)
    s = tiny_stereo[0]
    with pytest.raises(ValueError, match="fit_uncertainty"):
        back.predict(s["left"], s["right"])
    back.model_uncertainty = None
    np.testing.assert_array_equal(back.predict(s["left"], s["right"]).disparity, pipe.predict(s["left"], s["right"]).disparity)
    back.model_uncertainty = "nuq"
    back.fit_uncertainty(tiny_stereo)
    assert back.predict(s["left"], s["right"]).model_uncertainty is not None


def test_pretrained_names_what_is_available(monkeypatch, tmp_path):
    import bayesrisk.stereo.model_file as mf

    monkeypatch.setattr(mf, "PRETRAINED_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="no pretrained model 'nope'"):
        StereoUncertaintyPipeline.pretrained("nope")


@pytest.mark.skipif(not (Path(__file__).resolve().parents[2] / "bayesrisk" / "stereo" / "data" / "pretrained"
                         / "real-v1.bayesrisk").is_file(), reason="no shipped model in this checkout")
def test_shipped_model_loads_and_records_its_training():
    pipe = StereoUncertaintyPipeline.pretrained()
    info = pipe.training_info_
    assert info["epochs_trained"] >= 1 and info["data"]["real_scenes"]
    assert set(info["data"]["validation_scenes"]).isdisjoint(info["data"]["real_scenes"])
    assert pipe.calibration_ is not None and pipe.inference_scale == "auto"
    from bayesrisk.experiments.pretrain import INFERENCE_SETTINGS

    assert {k: pipe.get_params()[k] for k in INFERENCE_SETTINGS} == INFERENCE_SETTINGS  # fast path included
    # its left-right calibration fits the default window, and none of its scenes is evaluated on
    from bayesrisk.experiments import pretrain as pt

    left_right = pipe.set_params(left_right=True)._calibration()
    assert left_right["model_parts"] == ["nuq", "left_right"]
    assert set(left_right["scenes"]).isdisjoint(pt.VAL_SCENES + pt.TEST_SCENES)


def test_recipe_splits_are_disjoint():
    from bayesrisk.experiments import pretrain as pt

    groups = [set(pt.TRAIN_SCENES), set(pt.CALIBRATION_SCENES), set(pt.VAL_SCENES)]
    for i in range(3):
        for j in range(i + 1, 3):
            assert groups[i].isdisjoint(groups[j])
    assert set(pt.BUNDLED_TRAIN_SCENES).isdisjoint(pt.TEST_SCENES)


def test_pretrained_doc_table_is_the_generated_report():
    """docs/pretrained.md shows exactly what report_markdown makes of the committed finalize.json."""
    import json
    import re

    from bayesrisk.experiments.pretrain_docs import report_markdown
    from bayesrisk.stereo.model_file import DEFAULT_PRETRAINED

    root = Path(__file__).resolve().parents[2]
    result = json.loads((root / "pretrain" / DEFAULT_PRETRAINED / "finalize.json").read_text())
    text = (root / "docs" / "pretrained.md").read_text()
    block = re.search(r"<!-- generated:pretrained -->\n(.*?)<!-- /generated:pretrained -->", text, flags=re.S)
    assert block is not None and block.group(1) == report_markdown(result)


def test_pretrained_versions_table_is_generated():
    """The comparison of the recorded models in docs/pretrained.md is versions_markdown of
    every committed pretrain/<name>/finalize.json."""
    import json
    import re

    from bayesrisk.experiments.pretrain_docs import versions_markdown

    root = Path(__file__).resolve().parents[2]
    results = {f.parent.name: json.loads(f.read_text()) for f in sorted((root / "pretrain").glob("*/finalize.json"))}
    assert len(results) >= 2
    text = (root / "docs" / "pretrained.md").read_text()
    block = re.search(r"<!-- generated:pretrained-versions -->\n(.*?)<!-- /generated:pretrained-versions -->",
                      text, flags=re.S)
    assert block is not None and block.group(1) == versions_markdown(results)


def test_fine_tuning_recipe_starts_from_the_shipped_weights(monkeypatch, tmp_path):
    import json

    from bayesrisk.experiments import pretrain

    # earlier runs' stored recipes still compare equal (new fields are left out at their defaults)
    stored = Path(__file__).resolve().parents[2] / "pretrain" / "real-v1" / "recipe.json"
    assert pretrain.RECIPES["real-v1"].to_dict() == json.loads(stored.read_text())
    assert pretrain.initial_weights(pretrain.RECIPES["real-v1"]) is None
    v3 = pretrain.RECIPES["real-v3"]
    assert v3.to_dict()["init_weights"] == "real-v1" and v3.to_dict()["augment"] == {"asymmetric_prob": 0.5}
    weights = pretrain.initial_weights(v3)
    shipped = StereoUncertaintyPipeline.pretrained()
    assert all(torch.equal(weights[k], v) for k, v in shipped.model_.state_dict().items())
    # another network configuration, or a missing file, is refused by name
    import dataclasses

    with pytest.raises(ValueError, match="another network configuration"):
        pretrain.initial_weights(dataclasses.replace(v3, model_params={"input_norm": "instance"}))
    with pytest.raises(FileNotFoundError, match="real-v0"):
        pretrain.initial_weights(dataclasses.replace(v3, init_weights="real-v0"))


def test_point_estimate_mode_changes_the_disparity_and_needs_its_own_calibration(tiny_pipeline, tiny_stereo):
    pipe = copy.deepcopy(tiny_pipeline)
    s = tiny_stereo[0]
    mean_pred = pipe.predict(s["left"], s["right"])
    pipe.set_params(point_estimate="mode", mode_radius=2)
    mode_pred = pipe.predict(s["left"], s["right"])
    assert mode_pred.disparity.shape == mean_pred.disparity.shape
    assert not np.allclose(mode_pred.disparity, mean_pred.disparity)
    # the variance map is the expected squared error of the point: never below the PMF variance
    assert np.all(mode_pred.data_uncertainty >= mean_pred.data_uncertainty * (1 - 1e-5) - 1e-6)
    pipe.calibrate(tiny_stereo)
    assert pipe.calibration_["point_estimate"] == "mode" and pipe.calibration_["mode_radius"] == 2
    pipe.predict(s["left"], s["right"])
    pipe.set_params(point_estimate="mean")
    with pytest.raises(ValueError, match=r"calibration was fitted for the disparity mode \(radius 2\)"):
        pipe.predict(s["left"], s["right"])
    assert pipe.predict(s["left"], s["right"], calibrated=False).disparity.shape == mean_pred.disparity.shape
    with pytest.raises(ValueError, match="point_estimate must be one of"):
        pipe.set_params(point_estimate="argmax").check_params()


def test_write_pretrained_docs_rewrites_only_its_blocks(tmp_path):
    import json
    import shutil

    from bayesrisk.experiments.pretrain_docs import report_markdown, write_pretrained_docs

    root = Path(__file__).resolve().parents[2]
    records = tmp_path / "pretrain"
    for name in ("real-v1", "real-v2"):
        (records / name).mkdir(parents=True)
        shutil.copyfile(root / "pretrain" / name / "finalize.json", records / name / "finalize.json")
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- generated:pretrained -->\nold\n<!-- /generated:pretrained -->\nmiddle\n"
                   "<!-- generated:pretrained-versions -->\nold\n<!-- /generated:pretrained-versions -->\nend\n")
    write_pretrained_docs(doc, records, shipped="real-v1")
    text = doc.read_text()
    assert text.startswith("intro\n") and "\nmiddle\n" in text and text.endswith("end\n") and "\nold\n" not in text
    assert report_markdown(json.loads((records / "real-v1" / "finalize.json").read_text())) in text
    with pytest.raises(FileNotFoundError, match="real-v9"):
        write_pretrained_docs(doc, records, shipped="real-v9")
    doc.write_text("no blocks\n")
    with pytest.raises(ValueError, match="generated:pretrained"):
        write_pretrained_docs(doc, records, shipped="real-v1")
    assert doc.read_text() == "no blocks\n"


def _hand_result(with_scores=True):
    """A finalize.json-like result of one group: ours, SGBM library / tuned (left-right) / PKRN."""
    def row(method, epe, d1, **unc):
        base = {"group": "G", "method": method, "name": f"G: {method}", "epe": epe, "d1": d1, "seconds": 0.5,
                "ci95": float("nan"), "mean_data": float("nan"), "mean_model": float("nan"),
                "ause_data": float("nan"), "ause_model": float("nan"), "ause_total": float("nan")}
        return dict(base, **unc)

    rows = [row("ours", 1.5, 0.08, ause_data=0.21, ause_model=0.4, ause_total=0.19, ci95=0.95, mean_data=2.0,
                mean_model=0.3, aurc_data=0.61, area_data=0.31, aurc_total=0.59, area_total=0.29),
            row("sgbm", 1.2, 0.07)]
    result = {"rows": rows, "sgbm_block": 3, "sgbm_block_epe": {3: 1.0, 5: 1.1},
              "training_info": {"recipe": {"name": "real-v1"}, "epochs_trained": 20, "training_hours": 1.0,
                                "training_commit": "abc", "finalize_commit": "def", "torch": "2"},
              "calibration": {"n_pixels": 10, "data_scale": 1.0, "model_scale": 0.5, "coverage_before": 0.9}}
    if with_scores:
        rows += [row("sgbm_tuned", 1.1, 0.069, ause_data=0.27, ause_total=0.27, aurc_data=0.72, area_data=0.30,
                     aurc_total=0.72, area_total=0.30),
                 row("sgbm_pkrn", 1.1, 0.069, ause_data=0.33, ause_total=0.33, aurc_data=0.8, area_data=0.36,
                     aurc_total=0.8, area_total=0.36)]
        result.update(sgbm_fill="devkit", sgbm_range=None, sgbm_pkrn={"measure": "pkrn", "window": 5})
    return result


def test_report_shows_sgbm_uncertainty_rows_and_ranking_table():
    from bayesrisk.experiments.pretrain_docs import report_markdown

    text = report_markdown(_hand_result())
    # the main table: SGBM's score rows carry its AUSE, the library row none
    assert "| G | StereoSGBM, tuned (block 3), score: left-right check | 1.100 | 6.90 | 0.2700 | – | 0.2700 |" in text
    assert "| G | StereoSGBM, tuned (block 3), score: census PKRN | 1.100 | 6.90 | 0.3300 | – | 0.3300 |" in text
    assert "| G | StereoSGBM, library settings | 1.200 | 7.00 | – | – | – |" in text
    # the ranking table: ours (data, total) and SGBM's two scores with AUSE / area / AURC
    assert "| group | uncertainty | EPE (px) | AUSE | sparsification area (px) | AURC (px) |" in text
    assert "| G | ours: data part U_d | 1.500 | 0.2100 | 0.3100 | 0.6100 |" in text
    assert "| G | ours: calibrated total | 1.500 | 0.1900 | 0.2900 | 0.5900 |" in text
    assert "| G | StereoSGBM: left-right check | 1.100 | 0.2700 | 0.3000 | 0.7200 |" in text
    assert "| G | StereoSGBM: census PKRN | 1.100 | 0.3300 | 0.3600 | 0.8000 |" in text
    assert "KITTI devkit" in text and "each group's" in text and "window 5" in text
    # a record of before (no SGBM scores): its table as it was, no ranking table
    old = report_markdown(_hand_result(with_scores=False))
    assert "| G | StereoSGBM, library settings |" in old and "AURC" not in old and "devkit" not in old


def test_group_and_training_scene_sets():
    from bayesrisk.experiments.pretrain import (BUNDLED_TRAIN_SCENES, EVAL_GROUPS, TEST_SCENES, TRAIN_SCENES,
                                                PretrainRecipe, group_dataset, real_sets)
    from bayesrisk.stereo.datasets import BundledMiddlebury, RealScenes

    test = group_dataset(None, "bundled", TEST_SCENES)  # bundled scenes need no data root
    assert isinstance(test, BundledMiddlebury) and [r.name for r in test.records] == list(TEST_SCENES)
    if not SHARED_REAL.is_dir():
        pytest.skip("the real scenes (shared/data/real) are not here")
    source, scenes, _ = EVAL_GROUPS["ETH3D (val-real)"]
    group = group_dataset(SHARED_REAL.parent, source, scenes)
    assert isinstance(group, RealScenes) and len(group) == len(scenes)
    real, bundled = real_sets(SHARED_REAL.parent, PretrainRecipe())
    assert len(real) == len(TRAIN_SCENES) and len(bundled) == len(BUNDLED_TRAIN_SCENES)
