"""The one out-of-fold loop (bayesrisk._crossfit) and its four callers."""
import numpy as np
import pytest
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.linear_model import BayesianRidge, Ridge
from sklearn.model_selection import GroupKFold, KFold

from bayesrisk._crossfit import check_cv_splits, fit_out_of_fold
from bayesrisk.calibration import CalibratedUncertaintyRegressor
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor
from bayesrisk.tools.curation import out_of_fold_uncertainty

pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


def _data(n=120, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, size=(n, 2))
    return X, np.sin(X[:, 0]) + X[:, 1] + 0.2 * rng.normal(size=n)


class _Records(RegressorMixin, BaseEstimator):
    """Mean regressor that records what ``fit`` and ``predict`` received."""

    def fit(self, X, y, sample_weight=None, tag=None):
        self.fit_type_ = type(X).__name__
        self.columns_ = list(getattr(X, "columns", []))
        self.n_fit_ = len(X)
        self.n_weights_ = None if sample_weight is None else len(sample_weight)
        self.tag_ = tag
        self.mean_ = float(np.average(y, weights=sample_weight))
        return self

    def predict(self, X):
        self.predict_type_ = type(X).__name__
        return np.full(len(X), self.mean_)


def test_int_cv_is_the_shuffled_kfold_and_folds_partition_the_rows():
    X, y = _data(103)
    splits = check_cv_splits(4, X, y, random_state=0, partition=True)
    want = list(KFold(4, shuffle=True, random_state=0).split(X))
    assert len(splits) == 4
    for (tr, te), (tr0, te0) in zip(splits, want):
        np.testing.assert_array_equal(tr, tr0)
        np.testing.assert_array_equal(te, te0)
        assert not np.intersect1d(tr, te).size and len(tr) + len(te) == 103
    np.testing.assert_array_equal(np.sort(np.concatenate([te for _, te in splits])), np.arange(103))
    # a RandomState instance is drawn from, as KFold does
    rs = np.random.RandomState(5)
    a = check_cv_splits(3, X, random_state=rs)
    b = check_cv_splits(3, X, random_state=rs)
    assert not np.array_equal(a[0][1], b[0][1])


def test_splitters_masks_and_empty_test_folds():
    X, y = _data(60)
    groups = np.repeat(np.arange(6), 10)
    for tr, te in check_cv_splits(GroupKFold(3), X, y, groups):
        assert not np.isin(groups[te], groups[tr]).any()
    mask = np.zeros(60, bool)
    mask[:20] = True
    # a boolean mask and negative indices are rows too; a pair with no test rows is dropped
    splits = check_cv_splits([(~mask, mask), (np.arange(20), np.arange(-40, 0)), (np.arange(60), [])], X)
    assert len(splits) == 2
    np.testing.assert_array_equal(splits[0][1], np.arange(20))
    np.testing.assert_array_equal(splits[1][1], np.arange(20, 60))


@pytest.mark.parametrize("cv, kw, match", [
    (1, {}, "cv must be >= 2 folds, got 1"),
    (61, {}, "cv=61 folds but only 60 samples"),
    ("loo", {}, "cv must be an int >= 2, a CV splitter .* got 'loo'"),
    (None, {}, "cv must be an int >= 2"),
    (2.5, {}, "cv must be an int >= 2"),
    (True, {}, "cv must be an int >= 2"),
    (3, {"groups": np.zeros(60)}, "GroupKFold\\(3\\)"),
    ([(np.arange(30), np.arange(30, 60))], {"groups": np.zeros(60)}, "used as given"),
    ([(np.arange(40), np.arange(30, 60))], {}, "10 rows are in both train and test"),
    ([np.arange(60)], {}, "cv split 0 is not a \\(train, test\\) pair"),
    ([([], np.arange(10))], {}, "cv split 0 has an empty training part"),
    ([(np.arange(30), np.arange(30, 61))], {}, "index 60 outside the 60 samples"),
    ([(np.arange(30), np.arange(30, 60) + 0.5)], {}, "integer row indices"),
    ([(np.ones(5, bool), np.arange(5))], {}, "boolean mask of shape \\(5,\\)"),
    ([], {}, "produced no test folds"),
    ([(np.arange(30, 60), np.arange(30)), (np.arange(20), np.arange(20, 60))], {}, "test folds overlap: 10 rows"),
    ([(np.arange(30, 60), np.arange(30))], {"partition": True}, "30 samples are never and 0 more than once"),
])
def test_bad_cv_is_named(cv, kw, match):
    X, y = _data(60)
    with pytest.raises(ValueError, match=match):
        check_cv_splits(cv, X, y, **kw)


def test_fit_out_of_fold_clones_subsets_and_predicts_on_the_test_rows():
    X, y = _data(90)
    splits = check_cv_splits(3, X, random_state=0)
    est = _Records()
    w = np.linspace(0.5, 2.0, 90)
    fitted, preds = fit_out_of_fold(est, X, y, splits, fit_params={"sample_weight": w, "tag": "t"})
    assert not hasattr(est, "mean_")  # the original is not fitted
    for f, p, (tr, te) in zip(fitted, preds, splits):
        assert f is not est and f.n_fit_ == f.n_weights_ == len(tr) and f.tag_ == "t"
        assert f.mean_ == pytest.approx(np.average(y[tr], weights=w[tr]))
        np.testing.assert_array_equal(p, np.full(len(te), f.mean_))
    _, outs = fit_out_of_fold(est, X, y, splits, predict=lambda m, Xt: (m.n_fit_, len(Xt)))
    assert outs == [(len(tr), len(te)) for tr, te in splits]


def test_a_dataframe_reaches_the_estimator():
    pd = pytest.importorskip("pandas")
    X, y = _data(60)
    df = pd.DataFrame(X, columns=["a", "b"])
    fitted, _ = fit_out_of_fold(_Records(), df, y, check_cv_splits(3, df, random_state=0))
    assert all(f.fit_type_ == f.predict_type_ == "DataFrame" and f.columns_ == ["a", "b"] for f in fitted)
    res = BayesRiskRegressor(_Records(), nuq_target="residual", embedding="input", random_state=0,
                             residual_neighbors=None).fit(df, y)
    assert res.estimator_.fit_type_ == "DataFrame"


def test_n_jobs_two_gives_the_results_of_one():
    X, y = _data(150)
    base = BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor(n_neighbors=15))
    one = CalibratedUncertaintyRegressor(base, cv=4, random_state=0).fit(X, y)
    two = CalibratedUncertaintyRegressor(base, cv=4, random_state=0, n_jobs=2).fit(X, y)
    np.testing.assert_array_equal(one.calibration_indices_, two.calibration_indices_)
    np.testing.assert_array_equal(one.calibration_scores_, two.calibration_scores_)
    np.testing.assert_array_equal(one.predict_interval(X[:10])[0], two.predict_interval(X[:10])[0])
    r1 = BayesRiskRegressor(Ridge(), nuq_target="residual", random_state=0).fit(X, y)
    r2 = BayesRiskRegressor(Ridge(), nuq_target="residual", random_state=0, n_jobs=2).fit(X, y)
    np.testing.assert_array_equal(r1.residuals_, r2.residuals_)
    assert r1.residual_scores_ == r2.residual_scores_
    o1 = out_of_fold_uncertainty(base, X, y, cv=3, random_state=0)
    o2 = out_of_fold_uncertainty(base, X, y, cv=3, n_jobs=2, random_state=0)
    np.testing.assert_array_equal(o1.mean, o2.mean)
    np.testing.assert_array_equal(o1.model, o2.model)


@pytest.mark.parametrize("make", [
    lambda n_jobs: CalibratedUncertaintyRegressor(BayesianRidge(), cv=3, n_jobs=n_jobs),
    lambda n_jobs: BayesRiskRegressor(Ridge(), nuq_target="residual", n_jobs=n_jobs),
])
@pytest.mark.parametrize("bad", [0, 1.5, "2", True])
def test_bad_n_jobs_is_refused(make, bad):
    X, y = _data(60)
    with pytest.raises(ValueError, match="n_jobs must be None or a non-zero integer"):
        make(bad).fit(X, y)


def test_curation_refuses_bad_n_jobs_and_folds_that_miss_rows():
    X, y = _data(60)
    base = BayesRiskRegressor(Ridge())
    with pytest.raises(ValueError, match="n_jobs must be None or a non-zero integer"):
        out_of_fold_uncertainty(base, X, y, n_jobs=0)
    with pytest.raises(ValueError, match="exactly one test fold"):
        out_of_fold_uncertainty(base, X, y, cv=[(np.arange(30, 60), np.arange(30))])
