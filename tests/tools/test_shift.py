"""Domain-shift report: statistics, percentile ranks, scale-freeness, AUROC, stereo, CLI."""
import re
import warnings

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from bayesrisk.tools.shift import (
    batch_statistics,
    combine_shift_reports,
    CombinedShiftReference,
    ShiftReference,
)


def _auroc(scores_in, scores_out):
    """AUROC of telling the out-of-domain scores (positives) from the in-domain ones."""
    return roc_auc_score(np.r_[np.zeros(len(scores_in)), np.ones(len(scores_out))], np.r_[scores_in, scores_out])


@pytest.fixture
def reference_maps(rng):
    return [rng.gamma(2.0, 1.0, size=(16, 16)) * rng.uniform(0.8, 1.25) for _ in range(30)]


def test_batch_statistics_by_hand():
    stats, names = batch_statistics([np.arange(101.0), np.ones(5)], percentiles=(50, 90))
    assert names == ["mean", "p50", "p90"]
    np.testing.assert_allclose(stats, [[50, 50, 90], [1, 1, 1]])
    grouped, _ = batch_statistics(np.array([1.0, 2.0, 3.0, 5.0]), groups=[0, 0, 1, 1], percentiles=())
    np.testing.assert_allclose(grouped, [[1.5], [4.0]])
    masked, _ = batch_statistics([np.array([1.0, 100.0])], masks=[np.array([True, False])], percentiles=())
    assert masked[0, 0] == 1.0


def test_in_domain_typical_shifted_flagged(reference_maps, rng):
    ref = ShiftReference().fit(reference_maps)
    in_domain = [rng.gamma(2.0, 1.0, size=(16, 16)) for _ in range(10)]
    shifted = [rng.gamma(2.0, 1.0, size=(16, 16)) * 4.0 for _ in range(10)]
    rep_in, rep_out = ref.score(in_domain), ref.score(shifted)
    assert 20 < np.median(rep_in.percentile[:, 0]) < 80
    assert rep_out.flagged.all() and rep_in.flagged.mean() < 0.3
    assert np.all(rep_out.percentile == 100)
    assert _auroc(rep_in.score, rep_out.score) == 1.0
    assert 0.0 <= rep_in.exceed_fraction.mean() < 0.05 < rep_out.exceed_fraction.mean()
    line = rep_out.summary_line(0)
    assert "UNLIKE" in line and "30 reference images" in line
    assert rep_in.to_markdown().count("\n") == 11


def test_scale_free(reference_maps, rng):
    new = [rng.gamma(2.0, 1.0, size=(16, 16)) * s for s in (0.5, 1.0, 3.0)]
    a = ShiftReference().fit(reference_maps).score(new)
    b = ShiftReference().fit([1e-9 * m for m in reference_maps]).score([1e-9 * m for m in new])
    np.testing.assert_allclose(a.percentile, b.percentile)
    np.testing.assert_allclose(a.score, b.score, atol=1e-9)
    np.testing.assert_array_equal(a.exceed_fraction, b.exceed_fraction)


def test_combined_reference_flags_a_shift_seen_by_one_quantity(reference_maps, rng):
    other = [rng.lognormal(0.0, 0.5, size=(16, 16)) * rng.uniform(0.8, 1.25) for _ in range(30)]
    ref = CombinedShiftReference(quantities=("tau^2", "U_d")).fit({"tau^2": reference_maps, "U_d": other})
    n = 10
    tau2 = [rng.gamma(2.0, 1.0, size=(16, 16)) for _ in range(2 * n)]
    u_d = [rng.lognormal(0.0, 0.5, size=(16, 16)) * (1.0 if i < n else 4.0) for i in range(2 * n)]
    rep = ref.score({"tau^2": tau2, "U_d": u_d})              # the last n: shifted in U_d only
    singles = [ref.references_[q].score(v) for q, v in (("tau^2", tau2), ("U_d", u_d))]
    np.testing.assert_allclose(rep.score, np.max([r.score / r.score_std for r in singles], axis=0))
    np.testing.assert_allclose(rep.tail_probability,
                               np.minimum(1.0, 2 * np.min([r.tail_probability for r in singles], axis=0)))
    assert _auroc(rep.score[:n], rep.score[n:]) == 1.0 and rep.flagged[n:].all()
    np.testing.assert_array_equal(rep.flagged, rep.tail_probability <= 0.05)
    assert np.median(rep.tail_probability[:n]) > 0.2 and rep.tail_probability[n:].max() < 1e-3
    assert _auroc(rep.score[:n], rep.score[n:]) > _auroc(np.mean([r.score for r in singles], axis=0)[:n],
                                                           np.mean([r.score for r in singles], axis=0)[n:]) - 1e-12
    assert rep.statistics.shape == (2 * n, 6) and rep.quantity == ref.quantity == "any of tau^2, U_d"
    line = rep.summary_line(n)
    assert "U_d above 100% of 30 reference images" in line and "UNLIKE" in line
    assert "| U_d p99 %ile |" in rep.to_markdown()
    # in domain, a single quantity's tail probability is about uniform
    assert 0.2 < np.median(singles[0].tail_probability) < 0.8


def test_combined_reference_errors(reference_maps):
    ref = CombinedShiftReference(quantities=("a", "b")).fit({"a": reference_maps, "b": reference_maps})
    with pytest.raises(ValueError, match=r"no \['b'\]"):
        ref.score({"a": reference_maps})
    with pytest.raises(ValueError, match="distinct"):
        CombinedShiftReference(quantities=("a", "a")).fit({"a": reference_maps})
    with pytest.raises(ValueError, match="quantity"):
        CombinedShiftReference(quantities=("a",), reference_params={"quantity": "x"}).fit({"a": reference_maps})
    single = ShiftReference().fit(reference_maps)
    with pytest.raises(ValueError, match="different images"):
        combine_shift_reports([single.score(reference_maps[:2]), single.score(reference_maps[:3])])
    with pytest.raises(ValueError, match="single-quantity"):
        combine_shift_reports([ref.score({"a": reference_maps, "b": reference_maps})])
    with pytest.raises(ValueError, match="at least one"):
        combine_shift_reports([])
    with pytest.raises(ValueError, match="test_level"):
        combine_shift_reports([single.score(reference_maps[:2])], test_level=1.0)


@pytest.mark.parametrize("call, match", [
    (lambda: ShiftReference().fit([np.ones(3)]), "at least 2"),
    (lambda: ShiftReference().fit(np.ones(10)), "groups"),
    (lambda: ShiftReference().fit([np.ones(3), np.array([1.0, np.nan])]), "NaN"),
    (lambda: ShiftReference().fit([np.ones(3), np.array([])]), "no values"),
    (lambda: ShiftReference(pixel_quantile=1.0).fit([np.ones(3)] * 2), "pixel_quantile"),
    (lambda: batch_statistics([np.ones(3)], percentiles=(100,)), "percentiles"),
    (lambda: ShiftReference().fit([np.ones(3)] * 2).score([np.ones(3)], names=["a", "b"]), "names"),
])
def test_bad_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_unfitted_reference_raises():
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        ShiftReference().score([np.ones(3)])


def test_stereo_references_and_cli(tiny_pipeline, tiny_stereo, tmp_path, capsys):
    from bayesrisk.stereo.cli import main
    from bayesrisk.stereo.datasets import BUNDLED_MIDDLEBURY_DIR
    from bayesrisk.stereo.synthetic import SyntheticStereo
    from bayesrisk.stereo.tools import (shift_reference_from_dataset, shift_reference_from_embeddings,
                                        shift_report)

    held_out = SyntheticStereo(6, height=32, width=64, max_disp=16, seed=7, with_occluded=False)
    ref = shift_reference_from_dataset(tiny_pipeline, held_out)
    assert ref.n_reference_ == 6
    rep = shift_report(tiny_pipeline, ref, tiny_stereo)
    assert len(rep) == 4 and rep.names[0] == tiny_stereo[0]["name"]
    emb_ref = shift_reference_from_embeddings(tiny_pipeline)
    assert emb_ref.n_reference_ == 4  # 160 stored cells in blocks of 40: one per training image
    with pytest.raises(ValueError, match="blocks"):
        shift_reference_from_embeddings(tiny_pipeline, block_size=100)

    model = tiny_pipeline.save(tmp_path / "tiny.bayesrisk")
    left = BUNDLED_MIDDLEBURY_DIR / "tsukuba" / "im3.png"
    right = BUNDLED_MIDDLEBURY_DIR / "tsukuba" / "im4.png"
    assert main(["predict", str(model), str(left), str(right), "--out", str(tmp_path / "o"),
                 "--formats", "npy", "--shift-report"]) == 0
    out = capsys.readouterr().out
    assert "shift im3.png:" in out and "reference images" in out


def test_neighbor_distance_matches_brute_force(rng):
    from sklearn.neighbors import NearestNeighbors

    from bayesrisk.nuq import NUQKernelRegressor

    X = rng.normal(size=(300, 3))
    nuq = NUQKernelRegressor(bandwidth=[0.5, 1.0, 2.0], n_neighbors=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # truncation: irrelevant to the distances
        nuq.fit(X, X[:, 0])
    Q = np.vstack([rng.normal(size=(20, 3)), [[9.0, 0.0, 0.0]]])
    h = np.array([0.5, 1.0, 2.0])
    dist, _ = NearestNeighbors(n_neighbors=3).fit(X / h).kneighbors(Q / h)
    np.testing.assert_allclose(nuq.neighbor_distance(Q), dist[:, 0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(nuq.neighbor_distance(Q, n_neighbors=3), dist[:, 2], rtol=1e-6, atol=1e-9)
    assert nuq.neighbor_distance(Q)[-1] > 10  # far outside the data: many bandwidths away
    for bad in (0, 301, 1.5, True):
        with pytest.raises(ValueError, match="n_neighbors"):
            nuq.neighbor_distance(Q, n_neighbors=bad)


def test_quantity_label_in_report():
    ref = ShiftReference(quantity="NN distance").fit([np.ones(3), 2 * np.ones(3)])
    line = ref.score([5 * np.ones(3)]).summary_line()
    assert "mean NN distance above 100% of 2 reference images" in line and "UNLIKE" in line
    with pytest.raises(ValueError, match="quantity"):
        ShiftReference(quantity="").fit([np.ones(3)] * 2)


def test_stereo_shift_quantities(tiny_pipeline, tiny_stereo, tmp_path, capsys):
    import copy

    from bayesrisk.stereo.cli import main
    from bayesrisk.stereo.datasets import BUNDLED_MIDDLEBURY_DIR
    from bayesrisk.stereo.synthetic import SyntheticStereo
    from bayesrisk.stereo.tools import (shift_reference_from_dataset, shift_reference_from_embeddings,
                                        shift_report, shift_values)

    pipe = copy.deepcopy(tiny_pipeline)
    # a calibration whose model scale is 0 (as the shipped model's): the calibrated tau^2 map is 0,
    # the shift tools must still see the raw tau^2
    pipe.calibration_ = {"data_scale": 1.0, "model_scale": 0.0, "scores": np.linspace(0.1, 3.0, 50)}
    s = tiny_stereo[0]
    assert float(np.max(pipe.predict(s["left"], s["right"]).model_uncertainty)) == 0.0
    both = shift_values(pipe, s["left"], s["right"], quantity=("tau2", "distance"))
    st = pipe.nuq_query_stride
    cells = -(-(-(-s["left"].shape[1] // 4)) // st) * -(-(-(-s["left"].shape[2] // 4)) // st)
    assert both["tau2"].shape == both["distance"].shape == (cells,)
    assert both["tau2"].max() > 0 and both["distance"].min() >= 0
    np.testing.assert_allclose(shift_values(pipe, s["left"], s["right"]), both["tau2"])
    # the prediction carries the same raw cells (the CLI's shift report reads them: no second pass)
    pred = pipe.predict(s["left"], s["right"])
    np.testing.assert_array_equal(pred.tau2_cells, both["tau2"])
    import torch

    batch = pipe.predict(torch.stack([torch.as_tensor(s["left"])] * 2),
                         torch.stack([torch.as_tensor(s["right"])] * 2), calibrated=False)
    assert batch.tau2_cells.shape == (2, cells)
    np.testing.assert_allclose(batch.tau2_cells[1], both["tau2"], rtol=1e-3)  # batched float32 convs

    held_out = SyntheticStereo(4, height=32, width=64, max_disp=16, seed=7, with_occluded=False)
    for quantity, label in (("tau2", "tau^2"), ("distance", "NN distance")):
        ref = shift_reference_from_dataset(pipe, held_out, quantity=quantity)
        assert ref.quantity == label and ref.statistics_.min() > 0
        rep = shift_report(pipe, ref, tiny_stereo)  # the quantity is read from the reference
        assert len(rep) == 4 and label in rep.summary_line(0)
    emb_ref = shift_reference_from_embeddings(pipe, quantity="distance")
    X = pipe.nuq_train_embeddings_[:40]  # training cells: their own nearest neighbour is themselves
    assert np.allclose(pipe.nuq_.neighbor_distance(X), 0.0) and emb_ref.statistics_.min() > 0  # left-out refits
    with pytest.raises(ValueError, match="quantity"):
        shift_reference_from_dataset(pipe, held_out, quantity="mass")
    with pytest.raises(ValueError, match="pass quantity="):
        shift_report(pipe, ShiftReference().set_params(quantity="other").fit([np.ones(3)] * 2), tiny_stereo)

    model = pipe.save(tmp_path / "tiny.bayesrisk")
    left = BUNDLED_MIDDLEBURY_DIR / "tsukuba" / "im3.png"
    right = BUNDLED_MIDDLEBURY_DIR / "tsukuba" / "im4.png"
    assert main(["predict", str(model), str(left), str(right), "--out", str(tmp_path / "o"),
                 "--formats", "npy", "--shift-report", "--shift-quantity", "distance"]) == 0
    out = capsys.readouterr().out
    assert "shift im3.png:" in out and "NN distance above" in out
    # the ok line labels the calibrated means and adds the raw tau^2 (b tau^2 is 0 with b = 0)
    assert "mean b·τ² 0 px² (calibrated, b = 0)" in out and "(calibrated, a = 1)" in out
    assert float(re.search(r"mean τ² (\S+) px² \(raw\)", out).group(1)) > 0


def test_predict_line_prints_the_raw_tau2_whatever_the_model_scale(tiny_pipeline, tiny_stereo):
    import copy

    from bayesrisk.stereo.cli import _prediction_means

    s = tiny_stereo[0]
    raw_pred = tiny_pipeline.predict(s["left"], s["right"])
    assert raw_pred.raw_model_uncertainty is None and raw_pred.tau2 is raw_pred.model_uncertainty
    line = _prediction_means(tiny_pipeline, raw_pred)
    tau2 = re.search(r"mean τ² (\S+) px² \(raw\)", line).group(1)
    assert "mean U_d" in line and "calibrated" not in line and float(tau2) > 0
    for b in (0.0, 0.5):  # the calibrated prediction carries the raw tau^2 beside b tau^2 (one pass)
        pipe = copy.deepcopy(tiny_pipeline)
        pipe.calibration_ = {"data_scale": 1.0, "model_scale": b, "scores": np.linspace(0.1, 3.0, 50)}
        pred = pipe.predict(s["left"], s["right"])
        np.testing.assert_array_equal(pred.tau2, raw_pred.model_uncertainty)
        np.testing.assert_allclose(pred.model_uncertainty, b * raw_pred.model_uncertainty)
        line = _prediction_means(pipe, pred)
        assert f"(calibrated, b = {b:g}), mean τ² {tau2} px² (raw)" in line


def test_stereo_shift_data_quantity(tiny_pipeline, tiny_stereo):
    from bayesrisk.stereo.synthetic import SyntheticStereo
    from bayesrisk.stereo.tools import (shift_reference_from_dataset, shift_reference_from_embeddings,
                                        shift_report, shift_values)

    s = tiny_stereo[0]
    values = shift_values(tiny_pipeline, s["left"], s["right"], quantity="data")
    raw = tiny_pipeline.predict(s["left"], s["right"], calibrated=False).data_uncertainty
    step = 4 * tiny_pipeline.nuq_query_stride
    np.testing.assert_allclose(values, raw[::step, ::step].ravel())           # the uncalibrated map, on a grid
    held_out = SyntheticStereo(4, height=32, width=64, max_disp=16, seed=7, with_occluded=False)
    ref = shift_reference_from_dataset(tiny_pipeline, held_out, quantity="data")
    assert ref.quantity == "U_d"
    assert "U_d" in shift_report(tiny_pipeline, ref, tiny_stereo).summary_line(0)
    with pytest.raises(ValueError, match="needs images"):
        shift_reference_from_embeddings(tiny_pipeline, quantity="data")
    # "model": the uncalibrated model part on the same grid, from the same prediction
    both = shift_values(tiny_pipeline, s["left"], s["right"], quantity=("data", "model"))
    raw_model = tiny_pipeline.predict(s["left"], s["right"], calibrated=False).model_uncertainty
    np.testing.assert_allclose(both["model"], raw_model[::step, ::step].ravel())
    np.testing.assert_allclose(both["data"], values)
    assert shift_reference_from_dataset(tiny_pipeline, held_out, quantity="model").quantity == "U_m"


def test_stereo_combined_shift_reference(tiny_pipeline, tiny_stereo):
    from bayesrisk.tools.shift import CombinedShiftReference
    from bayesrisk.stereo.synthetic import SyntheticStereo
    from bayesrisk.stereo.tools import (shift_reference_from_dataset, shift_reference_from_embeddings,
                                        shift_report, shift_values)

    s = tiny_stereo[0]
    every = shift_values(tiny_pipeline, s["left"], s["right"], quantity="any")
    assert sorted(every) == ["data", "distance", "model", "tau2"]
    held_out = SyntheticStereo(4, height=32, width=64, max_disp=16, seed=7, with_occluded=False)
    ref = shift_reference_from_dataset(tiny_pipeline, held_out, quantity="any", percentiles=(90,))
    assert isinstance(ref, CombinedShiftReference) and list(ref.quantities) == ["tau^2", "NN distance", "U_d", "U_m"]
    assert ref.references_["U_d"].statistic_names_ == ["mean", "p90"]
    rep = shift_report(tiny_pipeline, ref, tiny_stereo)
    assert len(rep) == 4 and rep.statistics.shape == (4, 8) and rep.quantity == "any of tau^2, NN distance, U_d, U_m"
    single = shift_report(tiny_pipeline, ref.references_["U_d"], tiny_stereo)
    assert np.all(rep.score >= single.score / single.score_std - 1e-12)
    pair = shift_reference_from_dataset(tiny_pipeline, held_out, quantity=("tau2", "data"))
    assert list(pair.quantities) == ["tau^2", "U_d"] and len(shift_report(tiny_pipeline, pair, tiny_stereo)) == 4
    with pytest.raises(ValueError, match="leave quantity=None"):
        shift_report(tiny_pipeline, ref, tiny_stereo, quantity="tau2")
    with pytest.raises(ValueError, match="needs images"):
        shift_reference_from_embeddings(tiny_pipeline, quantity="any")
    with pytest.raises(ValueError, match="distinct"):
        shift_reference_from_dataset(tiny_pipeline, held_out, quantity=("tau2", "tau2"))


# ------------------------------------------------------------------ infinite values, parameters, ROC AUC
def test_reference_refuses_infinite_values(reference_maps):
    """S1: +inf in the reference (NUQ with prior_count=0 far away) is refused at fit; a new
    image with inf values is scored as shifted, never NaN / "within the training range"."""
    bad = [m.copy() for m in reference_maps]
    bad[3][0, 0] = np.inf
    with pytest.raises(ValueError, match="reference image/batch 3 has 1 infinite"):
        ShiftReference().fit(bad)
    ref = ShiftReference().fit(reference_maps)
    far = np.full((16, 16), np.inf)
    rep = ref.score([far])
    assert rep.flagged[0] and not np.isnan(rep.score[0]) and "UNLIKE" in rep.summary_line(0)


def test_below_every_reference_image_gives_no_verdict(reference_maps):
    """S5: a reference near the quantity's ceiling cannot call a far lower image (an all-black
    pair on the shipped model scores -33) "within the training range"."""
    ref = ShiftReference().fit(reference_maps)
    rep = ref.score([np.full((16, 16), 1e-3), reference_maps[0] * 1.01])
    assert rep.inconclusive.tolist() == [True, False] and not rep.flagged.any()
    assert "NO VERDICT" in rep.summary_line(0) and "within the training range" in rep.summary_line(1)
    assert "no verdict" in rep.to_markdown()
    combined = combine_shift_reports([rep, rep])
    assert combined.inconclusive.tolist() == [True, False]


def test_reference_parameters_and_roc_auc_inputs_are_checked(reference_maps):
    """S12 (max_pooled=1.7 truncated, names="ab" split, an AUROC of NaN scores) and the weak
    messages of max_pooled=None and percentiles="ab"."""
    for bad in (1.7, None, True, 0):
        with pytest.raises(ValueError, match="max_pooled must be an integer >= 1"):
            ShiftReference(max_pooled=bad).fit(reference_maps)
    for bad in ("ab", ["a"], 5):
        with pytest.raises(ValueError, match="percentiles must be a sequence of numbers"):
            ShiftReference(percentiles=bad).fit(reference_maps)
    ref = ShiftReference().fit(reference_maps)
    with pytest.raises(ValueError, match="names must be a sequence"):
        ref.score(reference_maps[:2], names="ab")
    with pytest.raises(ValueError, match="NaN"):  # sklearn's roc_auc_score refuses NaN itself
        roc_auc_score([0, 0, 1], [np.nan, 0.1, 0.5])


def test_two_sided_flags_images_below_every_reference_image(reference_maps, rng):
    """alternative="two-sided": an image far more certain than every reference image (a
    random-dot stereogram on the shipped model) is flagged, not given "no verdict"; in-domain
    images keep small scores and the tail is two-sided."""
    low, high = np.full((16, 16), 1e-3), reference_maps[0] * 50.0
    in_domain = [rng.gamma(2.0, 1.0, size=(16, 16)) for _ in range(10)]
    one = ShiftReference().fit(reference_maps).score([low, high] + in_domain)
    two = ShiftReference(alternative="two-sided").fit(reference_maps).score([low, high] + in_domain)
    assert one.flagged[:2].tolist() == [False, True] and one.inconclusive[0]
    assert two.flagged[:2].tolist() == [True, True] and not two.inconclusive.any()
    np.testing.assert_allclose(two.score, np.abs(one.score))
    np.testing.assert_allclose(two.tail_probability, np.minimum(1, 2 * np.minimum(one.tail_probability,
                                                                                   1 - one.tail_probability)))
    assert _auroc(two.score[2:], two.score[:2]) == 1.0 and two.flagged[2:].mean() < 0.3
    assert "below 100% of 30 reference images" in two.summary_line(0) and "UNLIKE" in two.summary_line(0)
    assert "above 100%" in two.summary_line(1)
    combined = CombinedShiftReference(quantities=("a", "b"), reference_params={"alternative": "two-sided"}).fit(
        {"a": reference_maps, "b": reference_maps}).score({"a": [low, low], "b": [in_domain[0], low]})
    assert combined.flagged.all() and combined.alternative == "two-sided"
    with pytest.raises(ValueError, match="alternative"):
        ShiftReference(alternative="less").fit(reference_maps)
