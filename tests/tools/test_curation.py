"""Label-noise curation: out-of-fold scores, the ranked report, the filter, stereo pixels."""
import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor
from sklearn.model_selection import KFold

from bayesrisk.tools.curation import (
    filter_label_noise,
    label_noise_report,
    noise_scores,
    out_of_fold_uncertainty,
    rank_label_noise,
)
from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor


def _estimator():
    return BayesRiskRegressor(RandomForestRegressor(30, min_samples_leaf=5, random_state=0),
                              nuq=NUQKernelRegressor(bandwidth=0.15, n_neighbors=60),
                              data_uncertainty="nuq")


@pytest.fixture(scope="module")
def heteroscedastic():
    """Quiet left half, very noisy right half; 10 wrong labels planted in the quiet half."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, size=(400, 1))
    noise = np.where(X[:, 0] > 0, 1.0, 0.03)
    y = np.sin(2 * X[:, 0]) + noise * rng.normal(size=400)
    quiet = np.flatnonzero(X[:, 0] < 0)
    bad = rng.choice(quiet, 10, replace=False)
    y[bad] += rng.choice([-1, 1], 10) * 1.2
    is_bad = np.zeros(400, bool)
    is_bad[bad] = True
    return X, y, is_bad


def test_noise_scores_by_hand():
    res = UncertaintyDecomposition(mean=np.zeros(3), data=np.array([4.0, 1.0, 0.0]),
                                   model=np.array([0.0, 3.0, 1.0]))
    y = np.array([2.0, 2.0, 1.0])
    np.testing.assert_allclose(noise_scores(y, res), [1.0, 2.0, 1.0 / np.sqrt(1e-6 * 2.5)])
    np.testing.assert_allclose(noise_scores(y, res, normalize="total"), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(noise_scores(y, res, normalize="none"), [2.0, 2.0, 1.0])


def test_out_of_fold_never_grades_itself(heteroscedastic):
    X, y, _ = heteroscedastic
    est = _estimator()
    oof = out_of_fold_uncertainty(est, X, y, cv=4, random_state=0)
    insample = est.fit(X, y).predict_uncertainty(X)
    # out-of-fold residuals are larger than in-sample ones: the sample was not in the fit
    assert np.mean(np.abs(y - oof.mean)) > np.mean(np.abs(y - insample.mean))
    assert oof.data.shape == oof.model.shape == (400,) and np.isfinite(oof.mean).all()
    same = out_of_fold_uncertainty(est, X, y, cv=KFold(4, shuffle=True, random_state=0))
    assert same.mean.shape == (400,)


def test_corrupted_labels_rank_first_and_beat_plain_residual(heteroscedastic):
    X, y, is_bad = heteroscedastic
    report = rank_label_noise(_estimator(), X, y, cv=4, random_state=0)
    plain = rank_label_noise(_estimator(), X, y, cv=4, normalize="none", random_state=0)
    p, r = report.precision_recall(is_bad)
    p_plain, _ = plain.precision_recall(is_bad)
    assert p == r
    assert p >= 0.6  # measured 0.7 (the planted outliers inflate their own local variance)
    assert p > p_plain  # the plain residual flags the noisy (right) half instead
    np.testing.assert_array_equal(np.sort(report.order), np.arange(400))
    assert np.all(np.diff(report.score[report.order]) <= 0)
    table = report.to_markdown(n=3)
    assert table.count("\n") == 4 and str(report.order[0]) in table


def test_keep_and_filter(heteroscedastic):
    X, y, is_bad = heteroscedastic
    report = rank_label_noise(_estimator(), X, y, cv=4, random_state=0)
    keep = report.keep(n=10)
    assert len(keep) == 390 and np.all(np.diff(keep) > 0)
    assert not np.isin(report.top(n=10), keep).any()
    by_threshold = report.keep(threshold=5.0)
    assert np.all(report.score[by_threshold] <= 5.0)
    kept = filter_label_noise(_estimator(), X, y, fraction=0.025, cv=4, random_state=0)
    np.testing.assert_array_equal(kept, keep)
    assert is_bad[kept].sum() < is_bad.sum()


def test_bad_inputs(heteroscedastic):
    X, y, _ = heteroscedastic
    with pytest.raises(TypeError, match="predict_uncertainty"):
        rank_label_noise(RandomForestRegressor(), X, y)
    with pytest.raises(ValueError, match="folds"):
        out_of_fold_uncertainty(_estimator(), X, y, cv=1)
    with pytest.raises(ValueError, match="normalize"):
        noise_scores(y, UncertaintyDecomposition(mean=y, data=np.ones_like(y)), normalize="std")
    with pytest.raises(ValueError, match="shape"):
        noise_scores(y[:5], UncertaintyDecomposition(mean=y, data=np.ones_like(y)))
    with pytest.raises(ValueError, match="exactly one"):
        filter_label_noise(_estimator(), X, y)
    report = rank_label_noise(_estimator(), X[:60], y[:60], cv=3)
    with pytest.raises(ValueError, match="fraction"):
        report.keep(fraction=1.5)


def test_stereo_noisy_ground_truth_patch_stands_out(tiny_pipeline, tiny_stereo):
    from bayesrisk.stereo.tools import rank_noisy_pixels

    class Corrupted:
        def __len__(self):
            return len(tiny_stereo)

        def __getitem__(self, i):
            s = dict(tiny_stereo[i])
            if i == 1:
                d = s["disparity"].clone()
                d[8:24, 16:40] += 6.0  # a shifted ground-truth patch
                s["disparity"] = d
            return s

    clean = rank_noisy_pixels(tiny_pipeline, tiny_stereo)
    report = rank_noisy_pixels(tiny_pipeline, Corrupted())
    assert report.image_score[1] > clean.image_score[1] + 0.05
    np.testing.assert_allclose(report.image_score[[0, 2, 3]], clean.image_score[[0, 2, 3]])
    patch = np.zeros((32, 64), bool)
    patch[8:24, 16:40] = True
    z = report.scores[1]
    assert np.nanmean(z[patch]) > 2 * np.nanmean(z[~patch])
    top = report.pixel_ranking_mask(patch.sum() / (4 * 32 * 64))
    assert sum(int(t.sum()) for t in top) == pytest.approx(patch.sum(), abs=2)
    assert top[1][patch].mean() > 3 * top[1][~patch].mean()
    assert "| 1 |" in report.to_markdown()


def test_nan_threshold_and_pipelines(heteroscedastic):
    """threshold=NaN kept everything (S12); a Pipeline the scorers unwrap was refused,
    and a model without predict_uncertainty is told how to get one (weak message)."""
    from sklearn.linear_model import BayesianRidge
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    X, y, _ = heteroscedastic
    report = rank_label_noise(_estimator(), X[:60], y[:60], cv=3)
    with pytest.raises(ValueError, match="threshold is NaN"):
        report.keep(threshold=float("nan"))
    with pytest.raises(ValueError, match="threshold is NaN"):
        filter_label_noise(_estimator(), X[:60], y[:60], threshold=np.nan, cv=3)
    piped = rank_label_noise(make_pipeline(StandardScaler(), _estimator()), X[:60], y[:60], cv=3)
    assert piped.score.shape == (60,)
    with pytest.raises(TypeError, match=r"BayesianRidge has no predict_uncertainty.*BayesRiskRegressor\(BayesianRidge"):
        rank_label_noise(make_pipeline(StandardScaler(), BayesianRidge()), X, y)


def test_label_noise_report_ranks_given_out_of_fold_predictions(heteroscedastic):
    """What rank_label_noise returns, from out-of-fold predictions made once."""
    X, y, _ = heteroscedastic
    oof = out_of_fold_uncertainty(_estimator(), X, y, cv=4, random_state=0)
    for normalize in ("data", "total", "none"):
        report = label_noise_report(y, oof, normalize=normalize)
        ref = rank_label_noise(_estimator(), X, y, cv=4, random_state=0, normalize=normalize)
        np.testing.assert_array_equal(report.order, ref.order)
        np.testing.assert_allclose(report.score, noise_scores(y, oof, normalize=normalize))
        np.testing.assert_allclose(report.residual, y - oof.mean)
        assert report.normalize == normalize
    np.testing.assert_allclose(label_noise_report(y, oof).data_std, np.sqrt(oof.data))
    with pytest.raises(ValueError, match="normalize"):
        label_noise_report(y, oof, normalize="model")
