"""Per-image stereo metrics and their aggregation (hand-checked small cases)."""
import numpy as np
import pytest

from bayesrisk.stereo.evaluation import StereoEvaluation, evaluate_maps, format_markdown_table


def test_evaluate_maps_hand_values():
    gt = np.array([[1.0, 2.0], [3.0, 100.0]])
    valid = np.array([[True, True], [True, False]])
    pred = np.array([[1.0, 3.0], [7.0, 0.0]])  # errors 0, 1, 4 on valid pixels
    data = np.array([[0.1, 0.2], [0.3, 9.0]])  # perfectly ranked
    row = evaluate_maps(gt, valid, pred, data=data, model=data * 0 + 4.0,
                        lower=pred - 0.5, upper=pred + 0.5, name="x")
    assert row["n_valid"] == 3
    assert row["epe"] == pytest.approx(5 / 3)
    assert row["d1"] == pytest.approx(1 / 3)  # only |e| = 4 > 3 px and > 5 %
    assert row["ause_data"] == pytest.approx(0.0, abs=1e-12)
    assert row["ci95"] == pytest.approx(1 / 3)
    assert row["mean_data"] == pytest.approx(0.2)
    assert row["mean_model"] == pytest.approx(2 * np.sqrt(2 / np.pi) * 2.0)
    # ranking measures in px: the oracle's AURC mean(0, 1/2, 5/3) for the perfect ranking, the
    # mean error for the constant model part; sparsification area 0 for a perfect ranking
    assert row["aurc_data"] == pytest.approx((0 + 0.5 + 5 / 3) / 3)
    assert row["aurc_total"] == pytest.approx(row["aurc_data"]) and row["aurc_model"] == pytest.approx(5 / 3)
    assert row["area_data"] == pytest.approx(0.0, abs=1e-12) and row["area_model"] > 0


def test_sparsification_area_is_the_unnormalised_ause():
    rng = np.random.default_rng(0)
    gt, pred, u = rng.uniform(1, 9, (3, 20, 30))
    row = evaluate_maps(gt, gt > 0, pred, data=u)
    assert row["area_data"] == pytest.approx(row["ause_data"] * row["epe"])
    assert np.isnan(row["aurc_model"]) and np.isnan(row["area_model"])
    ev = StereoEvaluation()
    ev.add(row)
    ev.add(evaluate_maps(gt[:5], gt[:5] > 0, pred[:5] + 1, data=-u[:5]))
    s = ev.summary()
    assert s["aurc_data"] == pytest.approx((600 * row["aurc_data"] + 150 * ev.rows[1]["aurc_data"]) / 750)


def test_missing_parts_are_nan_and_shapes_checked():
    gt = np.ones((3, 3))
    row = evaluate_maps(gt, gt > 0, gt)
    assert np.isnan(row["ause_data"]) and np.isnan(row["ci95"]) and row["epe"] == 0
    with pytest.raises(ValueError, match="shape mismatch"):
        evaluate_maps(gt, gt > 0, np.ones((2, 3)))
    empty = evaluate_maps(gt, gt < 0, gt)
    assert empty["n_valid"] == 0 and np.isnan(empty["epe"])


def test_summary_is_pixel_weighted():
    ev = StereoEvaluation()
    ev.add({"name": "a", "n_valid": 1, "seconds": 1.0, "epe": 1.0, "d1": 0.0, "ause_data": 0.1, "ause_model": 0.2,
            "ause_total": 0.3, "ci95": 1.0, "mean_data": 1.0, "mean_model": 1.0})
    ev.add({"name": "b", "n_valid": 3, "seconds": 1.0, "epe": 5.0, "d1": 1.0, "ause_data": 0.5, "ause_model": 0.2,
            "ause_total": 0.3, "ci95": 0.0, "mean_data": 1.0, "mean_model": 1.0})
    s = ev.summary()
    assert s["epe"] == pytest.approx(4.0) and s["ause_data"] == pytest.approx(0.4) and s["ci95"] == pytest.approx(0.25)
    table = format_markdown_table([dict(s, name="all")])
    assert "| all | 4.000 | 75.00 |" in table
