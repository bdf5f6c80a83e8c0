"""The network's left-right disagreement as a model part (bayesrisk.stereo.left_right, LeftRightMaps)."""
import copy

import numpy as np
import pytest
import torch

from bayesrisk.stereo.left_right import LEFT_RIGHT_WINDOW, left_right_disagreement, right_view_disparity


def test_consistent_views_disagree_by_nothing():
    d = torch.full((1, 8, 20), 3.0)
    out = left_right_disagreement(d, d.clone(), window=1)
    assert out.dtype == torch.float64 and out.shape == (1, 8, 20)
    assert torch.all(out == 0)


def test_disagreement_is_half_the_squared_offset_and_unmatched_pixels_take_the_mean():
    d_left = torch.full((2, 6, 30), 4.0)
    d_right = d_left + torch.tensor([1.0, 3.0])[:, None, None]
    out = left_right_disagreement(d_left, d_right, window=1)
    # columns 0..3 have their match left of the right image: they take the image's mean
    assert torch.allclose(out[0], torch.full((6, 30), 0.5, dtype=torch.float64))
    assert torch.allclose(out[1], torch.full((6, 30), 4.5, dtype=torch.float64))


def test_the_right_map_is_read_where_the_match_lies():
    width = 40
    d_left = torch.full((1, 4, width), 5.0)
    d_right = torch.zeros(1, 4, width)
    d_right[..., 20] = 5.0  # only the match of left column 25 agrees
    out = left_right_disagreement(d_left, d_right, window=1)
    assert out[0, 0, 25] == 0
    assert out[0, 0, 24] == pytest.approx(12.5) and out[0, 0, 26] == pytest.approx(12.5)
    # a half-pixel disparity reads between two columns
    half = left_right_disagreement(torch.full((1, 4, width), 4.5), d_right, window=1)
    assert half[0, 0, 25] == pytest.approx(0.5 * (4.5 - 2.5) ** 2)


def test_the_window_averages_the_matched_pixels():
    d_left = torch.full((1, 9, 9), 0.0)
    d_right = torch.zeros(1, 9, 9)
    d_right[0, 4, 4] = 3.0
    out = left_right_disagreement(d_left, d_right, window=3)
    assert out[0, 4, 4] == pytest.approx(4.5 / 9) and out[0, 3, 3] == pytest.approx(4.5 / 9)
    assert out[0, 0, 0] == 0
    assert out[0, 0, 0] == left_right_disagreement(d_left, d_right, window=LEFT_RIGHT_WINDOW)[0, 0, 0] * 0


@pytest.mark.parametrize("window", [0, 2, 4.0, True, "15"])
def test_bad_window_is_named(window):
    with pytest.raises(ValueError, match="left_right_window"):
        left_right_disagreement(torch.zeros(1, 4, 4), torch.zeros(1, 4, 4), window=window)


def test_mismatched_maps_are_refused():
    with pytest.raises(ValueError, match="one shape"):
        left_right_disagreement(torch.zeros(1, 4, 4), torch.zeros(1, 4, 5))


def test_right_view_runs_the_mirrored_pair():
    left, right = torch.rand(1, 3, 5, 7), torch.rand(1, 3, 5, 7)
    # a "network" whose disparity is its left input's first channel: the right view then reads
    # the right image, unmirrored
    out = right_view_disparity(lambda lt, rt: lt[:, 0], left, right)
    assert torch.equal(out, right[:, 0])


# ------------------------------------------------------------------------------ in the pipeline
def uncalibrated(pipe):
    """A copy of ``pipe`` without any calibration."""
    pipe = copy.deepcopy(pipe)
    pipe.calibration_ = pipe.other_calibrations_ = None
    return pipe


@pytest.fixture(scope="module")
def left_right_pipeline(tiny_pipeline, tiny_stereo):
    pipe = uncalibrated(tiny_pipeline).set_params(left_right=True, left_right_window=3)
    return pipe.calibrate(tiny_stereo, pixels_per_image=500)


def test_prediction_holds_both_model_parts(tiny_pipeline, tiny_stereo):
    pipe = copy.deepcopy(tiny_pipeline).set_params(left_right=True, left_right_window=3)
    s = tiny_stereo[0]
    pred = pipe.predict(s["left"], s["right"], calibrated=False)
    plain = tiny_pipeline.predict(s["left"], s["right"], calibrated=False)
    assert len(pred.model_parts) == 2
    np.testing.assert_allclose(pred.model_parts[0], plain.model_uncertainty, rtol=1e-6)
    np.testing.assert_allclose(pred.model_uncertainty, 0.5 * (pred.model_parts[0] + pred.model_parts[1]))
    np.testing.assert_array_equal(pred.disparity, plain.disparity)
    assert np.all(pred.model_parts[1] >= 0) and plain.model_parts is None


def test_left_right_alone_is_the_model_part(tiny_pipeline, tiny_stereo):
    pipe = copy.deepcopy(tiny_pipeline).set_params(left_right=True, model_uncertainty=None, left_right_window=3)
    s = tiny_stereo[0]
    pred = pipe.predict(s["left"], s["right"], calibrated=False)
    assert len(pred.model_parts) == 1
    np.testing.assert_array_equal(pred.model_uncertainty, pred.model_parts[0])


def test_calibration_scales_each_part(left_right_pipeline, tiny_stereo):
    cal = left_right_pipeline.calibration_
    assert cal["model_parts"] == ["nuq", "left_right"] and len(cal["model_scales"]) == 2
    s = tiny_stereo[1]
    pred = left_right_pipeline.predict(s["left"], s["right"])
    expected = sum(b * part for b, part in zip(cal["model_scales"], pred.model_parts))
    np.testing.assert_allclose(pred.model_uncertainty, expected, rtol=1e-6)
    assert np.all(pred.lower <= pred.disparity) and np.all(pred.disparity <= pred.upper)


def test_a_calibration_of_other_parts_is_refused(left_right_pipeline, tiny_pipeline, tiny_stereo):
    s = tiny_stereo[0]
    pipe = copy.deepcopy(left_right_pipeline).set_params(left_right=False)
    with pytest.raises(ValueError, match=r"model parts \['nuq', 'left_right'\].*calibrate\(\) again"):
        pipe.predict(s["left"], s["right"])
    pipe.predict(s["left"], s["right"], calibrated=False)  # raw maps need no calibration
    plain = uncalibrated(tiny_pipeline).calibrate(tiny_stereo, pixels_per_image=200)
    with pytest.raises(ValueError, match=r"model parts \['nuq'\]"):
        plain.set_params(left_right=True).predict(s["left"], s["right"])


def test_a_calibration_of_another_window_is_refused(left_right_pipeline, tiny_stereo):
    s = tiny_stereo[0]
    assert left_right_pipeline.calibration_["left_right_window"] == 3
    other = copy.deepcopy(left_right_pipeline).set_params(left_right_window=5)
    with pytest.raises(ValueError, match=r"left_right_window=3.*set_params\(left_right_window=3\)"):
        other.predict(s["left"], s["right"])
    other.predict(s["left"], s["right"], calibrated=False)  # raw maps need no calibration
    # a calibration saved before the window was recorded was fitted with the window of then, 15
    old = copy.deepcopy(left_right_pipeline)
    del old.calibration_["left_right_window"]
    with pytest.raises(ValueError, match="left_right_window=15"):
        old.predict(s["left"], s["right"])
    old.set_params(left_right_window=15).predict(s["left"], s["right"])


def test_pretrain_adds_the_left_right_calibration_beside_the_main_one(tiny_pipeline, tiny_stereo, monkeypatch):
    from bayesrisk.experiments import pretrain as pt

    pipe = uncalibrated(tiny_pipeline).set_params(left_right_window=3).calibrate(tiny_stereo, pixels_per_image=200)
    main = pipe.calibration_
    monkeypatch.setattr(pt, "left_right_calibration_set", lambda root, recipe: tiny_stereo)
    left_right = pt.calibrate_left_right(pipe, "unused", pt.PretrainRecipe())
    assert pipe.calibration_ is main and pipe.other_calibrations_ == [left_right] and pipe.left_right is False
    assert left_right["model_parts"] == ["nuq", "left_right"] and left_right["left_right_window"] == 3
    s = tiny_stereo[0]
    pred = pipe.set_params(left_right=True).predict(s["left"], s["right"])  # calibrated for it at once
    assert pred.model_parts is not None and len(pred.model_parts) == 2


def test_with_mc_dropout_is_refused(tiny_pipeline):
    pipe = copy.deepcopy(tiny_pipeline).set_params(left_right=True, model_uncertainty="mc_dropout")
    with pytest.raises(ValueError, match="left_right=True combines with"):
        pipe._strategies()


def test_save_and_load_keep_the_parts(left_right_pipeline, tiny_stereo, tmp_path):
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    path = left_right_pipeline.save(tmp_path / "lr.bayesrisk")
    back = StereoUncertaintyPipeline.load(path)
    assert back.left_right is True and back.left_right_window == 3
    assert back.calibration_["model_scales"] == left_right_pipeline.calibration_["model_scales"]
    s = tiny_stereo[0]
    np.testing.assert_allclose(back.predict(s["left"], s["right"]).model_uncertainty,
                               left_right_pipeline.predict(s["left"], s["right"]).model_uncertainty)


def test_one_calibration_is_kept_per_set_of_parts(left_right_pipeline, tiny_stereo, tmp_path):
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    pipe = copy.deepcopy(left_right_pipeline)
    with_lr = pipe.calibration_
    pipe.set_params(left_right=False).calibrate(tiny_stereo, pixels_per_image=200)
    assert pipe.calibration_["model_parts"] == ["nuq"] and pipe.other_calibrations_ == [with_lr]
    s = tiny_stereo[1]
    plain = pipe.predict(s["left"], s["right"])
    np.testing.assert_allclose(plain.model_uncertainty, pipe.calibration_["model_scale"] * plain.tau2)
    pred = pipe.set_params(left_right=True).predict(s["left"], s["right"])  # the kept calibration
    expected = sum(b * part for b, part in zip(with_lr["model_scales"], pred.model_parts))
    np.testing.assert_allclose(pred.model_uncertainty, expected, rtol=1e-6)
    # calibrating the same parts again replaces that calibration only
    pipe.calibrate(tiny_stereo, pixels_per_image=300)
    assert pipe.calibration_["model_parts"] == ["nuq", "left_right"] and pipe.calibration_["n_pixels"] != with_lr["n_pixels"]
    assert [c["model_parts"] for c in pipe.other_calibrations_] == [["nuq"]]
    back = StereoUncertaintyPipeline.load(pipe.save(tmp_path / "two.bayesrisk"))
    assert [c["model_parts"] for c in back.other_calibrations_] == [["nuq"]]
    np.testing.assert_array_equal(back.other_calibrations_[0]["scores"], pipe.other_calibrations_[0]["scores"])
    back.set_params(left_right=False)
    np.testing.assert_allclose(back.predict(s["left"], s["right"]).model_uncertainty, plain.model_uncertainty)


def test_batches_and_inference_scales(left_right_pipeline, tiny_stereo):
    pipe = copy.deepcopy(left_right_pipeline)
    s0, s1 = tiny_stereo[0], tiny_stereo[1]
    batch = pipe.predict(torch.stack([s0["left"], s1["left"]]), torch.stack([s0["right"], s1["right"]]),
                         calibrated=False)
    one = pipe.predict(s1["left"], s1["right"], calibrated=False)
    assert batch.model_parts[1].shape == (2, 32, 64)
    np.testing.assert_allclose(batch.model_parts[1][1], one.model_parts[1], rtol=1e-3, atol=1e-4)  # batched float32
    # at another inference scale the parts come back at the input size, in px**2 of the input
    pipe.set_params(inference_scale=2.0)
    big = pipe.predict(s1["left"], s1["right"], calibrated=False)
    assert all(part.shape == (32, 64) for part in big.model_parts)
    np.testing.assert_allclose(big.model_uncertainty, 0.5 * (big.model_parts[0] + big.model_parts[1]), rtol=1e-6)
    calibrated = pipe.predict(s1["left"], s1["right"])
    cal = pipe.calibration_
    np.testing.assert_allclose(calibrated.model_uncertainty,
                               sum(b * p for b, p in zip(cal["model_scales"], calibrated.model_parts)), rtol=1e-6)
