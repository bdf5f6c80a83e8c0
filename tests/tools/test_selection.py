"""Selective prediction: risk-coverage curves, AURC, accepted masks, thresholds, scorers, CLI."""
import numpy as np
import pytest

from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.tools.selection import (
    accept_mask,
    accepted_pixels,
    reject_fraction,
    threshold_for_coverage,
    threshold_for_risk,
)
from bayesrisk.metrics import (
    aurc_score,
    excess_aurc_score,
    make_aurc_scorer,
    make_selective_risk_scorer,
    risk_coverage_curve,
    selective_risk,
)


@pytest.fixture
def problem(rng):
    y = rng.normal(size=500)
    scale = rng.uniform(0.1, 2.0, size=500)
    pred = y + scale * rng.normal(size=500)
    return y, pred, scale


def test_curve_by_hand():
    y = np.zeros(4)
    pred = np.array([0.1, 2.0, 0.3, 1.0])
    curve = risk_coverage_curve(y, pred, np.array([1.0, 4.0, 2.0, 3.0]))
    np.testing.assert_allclose(curve.coverage, [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(curve.risk, [0.1, 0.2, 0.4 / 3 + 1.0 / 3, 3.4 / 4])
    np.testing.assert_allclose(curve.oracle, curve.risk)
    assert curve.excess_aurc == pytest.approx(0.0)
    squared = risk_coverage_curve(y, pred, np.array([1.0, 4.0, 2.0, 3.0]), error="squared")
    assert squared.risk[-1] == pytest.approx(np.mean(pred ** 2))


def test_oracle_is_minimum_and_random_is_mean_error(problem, rng):
    y, pred, scale = problem
    err = np.abs(pred - y)
    oracle = aurc_score(y, pred, err)
    informative = aurc_score(y, pred, scale)
    constant = aurc_score(y, pred, np.ones_like(y))
    shuffled = aurc_score(y, pred, rng.permutation(scale))
    assert oracle < informative < constant
    assert constant == pytest.approx(err.mean())
    assert abs(shuffled - constant) < 0.15 * constant
    for unc in (scale, -scale, rng.uniform(size=len(y))):
        assert aurc_score(y, pred, unc) >= oracle - 1e-12
    assert excess_aurc_score(y, pred, scale) == pytest.approx(informative - oracle)


def test_scale_free_and_order_free(problem, rng):
    y, pred, scale = problem
    base = aurc_score(y, pred, scale)
    assert aurc_score(y, pred, 1e-30 * scale ** 2) == pytest.approx(base)
    perm = rng.permutation(len(y))
    assert aurc_score(y[perm], pred[perm], scale[perm]) == pytest.approx(base)


def test_ties_in_expectation():
    y = np.zeros(4)
    pred = np.array([1.0, 3.0, 0.0, 0.0])
    curve = risk_coverage_curve(y, pred, np.array([1.0, 1.0, 2.0, 2.0]))
    # first tie group has mean error 2: both orders of that group give the same curve
    np.testing.assert_allclose(curve.risk, [2.0, 2.0, 4 / 3, 1.0])


def test_mask_and_image_shapes(problem):
    y, pred, scale = problem
    Y, P, U = (a[:480].reshape(4, 10, 12) for a in (y, pred, scale))
    mask = np.ones(Y.shape, bool)
    mask[0] = False
    full = aurc_score(Y[1:].ravel(), P[1:].ravel(), U[1:].ravel())
    assert aurc_score(Y, P, U, mask=mask) == pytest.approx(full)


def test_selective_risk(problem):
    y, pred, scale = problem
    err = np.abs(pred - y)
    keep = np.argsort(scale)[:250]
    assert selective_risk(y, pred, scale, 0.5) == pytest.approx(err[keep].mean())
    assert selective_risk(y, pred, scale, 1.0) == pytest.approx(err.mean())


def test_accept_mask_density_exact_with_ties_and_mask():
    unc = np.zeros((2, 10, 10))
    unc[:, :5] = 1.0
    mask = np.ones(unc.shape, bool)
    mask[1, 0, :] = False
    m = accept_mask(unc, 0.3, mask=mask, per_image=True)
    assert m[0].sum() == 30 and m[1].sum() == round(0.3 * 90)
    assert not (m & ~mask).any()
    assert m[0][5:].sum() == 30  # least uncertain rows first
    assert accept_mask(unc, 0.0).sum() == 0 and accept_mask(unc, 1.0).all()


def test_reject_fraction_rejects_most_uncertain():
    unc = np.array([5.0, 1.0, 3.0, 2.0, 4.0])
    np.testing.assert_array_equal(reject_fraction(unc, 0.4), [False, True, True, True, False])


def test_thresholds(problem):
    y, pred, scale = problem
    t = threshold_for_risk(y, pred, scale, target_risk=0.4)
    acc = scale <= t.threshold
    assert np.abs(pred - y)[acc].mean() <= 0.4 + 1e-12
    assert t.coverage == pytest.approx(acc.mean())
    # no larger threshold meets the target
    for u in np.sort(scale)[np.sort(scale) > t.threshold][:50]:
        assert np.abs(pred - y)[scale <= u].mean() > 0.4
    np.testing.assert_array_equal(t.accept(scale), acc)
    c = threshold_for_coverage(y, pred, scale, 0.6)
    assert c.coverage <= 0.6 and c.coverage > 0.59
    impossible = threshold_for_risk(y, pred, scale, target_risk=0.0)
    assert impossible.coverage == 0.0 and not impossible.accept(scale).any()


def test_accepted_pixels_of_decomposition(rng):
    res = UncertaintyDecomposition(mean=np.zeros((3, 8, 8)), data=rng.uniform(size=(3, 8, 8)),
                                   model=rng.uniform(size=(3, 8, 8)))
    m = accepted_pixels(res, 0.25, kind="model")
    assert m.shape == (3, 8, 8) and (m.sum(axis=(1, 2)) == 16).all()
    assert res.model[m].max() <= np.sort(res.model.reshape(3, -1), axis=1)[:, 16].max()
    with pytest.raises(ValueError, match="no 'model'"):
        accepted_pixels(UncertaintyDecomposition(mean=np.zeros((4, 4)), data=np.ones((4, 4))), 0.5, kind="model")
    with pytest.raises(TypeError, match="StereoPrediction"):
        accepted_pixels(np.zeros((4, 4)), 0.5)


@pytest.mark.parametrize("call, match", [
    (lambda: aurc_score(np.zeros(3), np.zeros(4), np.zeros(3)), "shape"),
    (lambda: aurc_score(np.zeros(3), np.zeros(3), np.array([0.0, np.nan, 1.0])), "NaN"),
    (lambda: aurc_score(np.zeros(3), np.zeros(3), np.zeros(3), error="huber"), "error"),
    (lambda: aurc_score(np.zeros(3), np.zeros(3), np.zeros(3), mask=np.zeros(3, bool)), "no valid"),
    (lambda: accept_mask(np.zeros(3), 1.5), r"\[0, 1\]"),
    (lambda: accept_mask(np.zeros(3), 0.5, per_image=True), "per_image"),
    (lambda: selective_risk(np.zeros(3), np.zeros(3), np.zeros(3), 0.0), r"\(0, 1\]"),
    (lambda: threshold_for_risk(np.zeros(3), np.zeros(3), np.zeros(3), -1), ">= 0"),
])
def test_bad_inputs(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()


def test_scorers_rank_informative_uncertainty_higher(rng):
    from sklearn.ensemble import RandomForestRegressor
    from sklearn.model_selection import cross_val_score

    from bayesrisk.meta import BayesRiskRegressor
    from bayesrisk.nuq import NUQKernelRegressor

    X = rng.uniform(-2, 2, size=(400, 1))
    y = np.sin(2 * X[:, 0]) + (0.02 + 0.5 * (X[:, 0] > 0)) * rng.normal(size=400)
    est = BayesRiskRegressor(RandomForestRegressor(20, min_samples_leaf=5, random_state=0),
                             nuq=NUQKernelRegressor(bandwidth=0.2, n_neighbors=60))
    data = cross_val_score(est, X, y, cv=3, scoring=make_aurc_scorer("data", excess=True))
    assert np.all(data <= 0)
    est.fit(X[:300], y[:300])
    res = est.predict_uncertainty(X[300:])
    scorer = make_aurc_scorer("data")
    assert scorer(est, X[300:], y[300:]) == pytest.approx(-aurc_score(y[300:], res.mean, res.data))
    assert scorer(est, X[300:], y[300:]) > -aurc_score(y[300:], res.mean, np.ones(100))
    sr = make_selective_risk_scorer(0.5, kind="data")
    assert sr(est, X[300:], y[300:]) == pytest.approx(-selective_risk(y[300:], res.mean, res.data, 0.5))
    assert repr(scorer) == "make_aurc_scorer(kind='data', error='abs', excess=False)"
    with pytest.raises(ValueError, match="kind"):
        make_aurc_scorer("variance")
    with pytest.raises(ValueError, match="sample_weight"):
        scorer(est, X[300:], y[300:], sample_weight=np.ones(100))


def test_cli_predict_writes_accepted_mask(tiny_pipeline, tmp_path, capsys):
    import shutil

    import cv2

    from bayesrisk.stereo.cli import main
    from bayesrisk.stereo.datasets import BUNDLED_MIDDLEBURY_DIR

    model = tiny_pipeline.save(tmp_path / "tiny.bayesrisk")
    src = BUNDLED_MIDDLEBURY_DIR / "tsukuba"
    shutil.copy(src / "im3.png", tmp_path / "left.png")
    shutil.copy(src / "im4.png", tmp_path / "right.png")
    out = tmp_path / "out"
    rc = main(["predict", str(model), str(tmp_path / "left.png"), str(tmp_path / "right.png"),
               "--out", str(out), "--accept-density", "0.4", "--formats", "npy"])
    assert rc == 0
    mask = cv2.imread(str(out / "left_accepted.png"), cv2.IMREAD_UNCHANGED)
    total = np.load(out / "left_total_uncertainty.npy")
    assert mask.shape == total.shape
    assert (mask > 0).mean() == pytest.approx(0.4, abs=1.0 / mask.size)
    assert total[mask > 0].max() <= total[mask == 0].min()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # an argparse error, like every other malformed option
        main(["predict", str(model), str(tmp_path / "left.png"), str(tmp_path / "right.png"),
              "--out", str(out), "--accept-density", "1.5"])
    assert exc.value.code == 2
    assert "accept-density" in capsys.readouterr().err


def test_accepted_pixels_refuses_a_constant_map():
    """(docs/reliability.md S4) the shipped model's calibrated model map is all 0 (b = 0); ranking it
    accepted the top rows of the image (raster order). A synthetic prediction with b = 0."""
    from bayesrisk.stereo.prediction import StereoPrediction

    rng = np.random.default_rng(0)
    data = rng.uniform(0.5, 2.0, (2, 6, 8))
    res = UncertaintyDecomposition(mean=np.zeros((2, 6, 8)), data=data, model=np.zeros((2, 6, 8)))
    pred = StereoPrediction(disparity=res.mean, data_uncertainty=data, model_uncertainty=res.model,
                            lower=res.mean - 1, upper=res.mean + 1, confidence_level=0.9,
                            raw_model_uncertainty=rng.uniform(1, 9, (2, 6, 8)))
    with pytest.raises(ValueError, match=r"'model' uncertainty of image 0 is constant .*prediction\.tau2"):
        accepted_pixels(pred, 0.5, kind="model")
    assert accepted_pixels(pred, 0.5, kind="total").sum() == 48  # the other maps still rank
    for density in (0.0, 1.0):  # nothing to rank: all or nothing
        assert accepted_pixels(pred, density, kind="model").sum() == density * 96
    # constant only outside the mask is fine
    model = res.model.copy()
    model[:, 0, :] = 5.0
    mask = np.zeros((2, 6, 8), bool)
    mask[:, :2] = True
    ok = UncertaintyDecomposition(mean=res.mean, data=data, model=model)
    assert accepted_pixels(ok, 0.5, kind="model", mask=mask).sum() == 16
