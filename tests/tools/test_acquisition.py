"""Active learning: ranking the pool, the refit loop, stereo pairs."""
import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor
from sklearn.linear_model import Ridge

from bayesrisk.tools.acquisition import acquisition_scores, active_learning_curve, rank_for_labeling
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, size=(200, 2))
    y = X[:, 0] - X[:, 1] + 0.05 * rng.normal(size=200)
    return BayesRiskRegressor(Ridge(), nuq=NUQKernelRegressor(bandwidth=0.1, n_neighbors=50)).fit(X, y)


def test_far_inputs_rank_first_by_model(fitted):
    pool = np.array([[0.5, 0.5], [4.0, 4.0], [0.2, 0.8], [2.0, -1.0]])
    order = rank_for_labeling(fitted, pool, by="model")
    assert set(order[:2]) == {1, 3} and sorted(order) == [0, 1, 2, 3]
    np.testing.assert_array_equal(rank_for_labeling(fitted, pool, by="model", n=1), [order[0]])
    scores = acquisition_scores(fitted, pool, by="model")
    assert np.all(np.diff(scores[order]) <= 0)


def test_diverse_batch_is_spread_out(fitted):
    rng = np.random.default_rng(1)
    far = np.concatenate([np.full((20, 2), 5.0) + 0.01 * rng.normal(size=(20, 2)),
                          np.full((20, 2), -4.0) + 0.01 * rng.normal(size=(20, 2))])
    pool = np.concatenate([far, rng.uniform(0, 1, size=(40, 2))])
    top = rank_for_labeling(fitted, pool, by="model", n=2)
    diverse = rank_for_labeling(fitted, pool, by="model", n=2, batch="diverse", diversity_factor=20,
                                random_state=0)
    assert np.all(diverse < 40)  # both from the unexplored clusters ...
    assert (pool[diverse[0], 0] > 0) != (pool[diverse[1], 0] > 0)  # ... one from each
    assert len(top) == 2
    with pytest.raises(ValueError, match="batch"):
        rank_for_labeling(fitted, pool, n=2, batch="greedy")


def test_random_is_seeded_permutation(fitted):
    pool = np.zeros((30, 2))
    a = rank_for_labeling(fitted, pool, by="random", random_state=1)
    b = rank_for_labeling(fitted, pool, by="random", random_state=1)
    np.testing.assert_array_equal(a, b)
    assert sorted(a) == list(range(30)) and not np.array_equal(a, np.arange(30))


def test_bad_inputs(fitted):
    with pytest.raises(ValueError, match="by must be"):
        rank_for_labeling(fitted, np.zeros((3, 2)), by="entropy")
    with pytest.raises(ValueError, match="n must be"):
        rank_for_labeling(fitted, np.zeros((3, 2)), n=5)
    with pytest.raises(ValueError, match="empty"):
        rank_for_labeling(fitted, np.zeros((0, 2)))
    with pytest.raises(TypeError, match="predict_uncertainty"):
        rank_for_labeling(Ridge().fit(np.zeros((3, 2)), np.zeros(3)), np.zeros((3, 2)))


def _extrapolation_problem(seed):
    """Labelled data on x < 0 only; the pool and the test set cover [-3, 3]."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-3, 3, size=(600, 1))
    y = np.sin(1.5 * X[:, 0]) + 0.05 * rng.normal(size=600)
    lab = np.flatnonzero(X[:, 0] < -1)[:20]
    rest = np.setdiff1d(np.arange(600), lab)
    pool, test = rest[:380], rest[380:]
    return X[lab], y[lab], X[pool], y[pool], X[test], y[test]


def test_loop_records_rounds_and_model_beats_random():
    est = BayesRiskRegressor(RandomForestRegressor(20, random_state=0),
                             nuq=NUQKernelRegressor(bandwidth=0.15, n_neighbors=20))
    final = {"model": [], "random": []}
    for seed in range(3):
        data = _extrapolation_problem(seed)
        for by in final:
            hist = active_learning_curve(est, *data, by=by, batch_size=5, n_rounds=3, batch="diverse",
                                         random_state=seed)
            assert hist.n_labeled.tolist() == [20, 25, 30, 35]
            assert len(hist.chosen) == 3 and len(np.unique(np.concatenate(hist.chosen))) == 15
            final[by].append(hist.test_error[-1])
    # tau^2 labels the unexplored x > -1 first (spread by batch="diverse"); random needs more
    # rounds to get there (measured 0.076 vs 0.103; batch="top" gets 0.145: near-duplicates)
    assert np.mean(final["model"]) < np.mean(final["random"])
    assert "| 35 |" in hist.to_markdown()


def test_loop_bad_inputs():
    est = BayesRiskRegressor(Ridge())
    X, y = np.zeros((10, 1)), np.zeros(10)
    with pytest.raises(ValueError, match="pool has 10"):
        active_learning_curve(est, X, y, X, y, X, y, batch_size=5, n_rounds=3)
    with pytest.raises(ValueError, match="batch_size"):
        active_learning_curve(est, X, y, X, y, X, y, batch_size=0)
    with pytest.raises(ValueError, match="error"):
        active_learning_curve(est, X, y, X, y, X, y, error="mape")


def test_stereo_pairs_ranked_by_tau2(tiny_pipeline, tiny_stereo):
    from bayesrisk.stereo.datasets import BundledMiddlebury
    from bayesrisk.stereo.tools import rank_pairs_for_labeling
    from bayesrisk.stereo.synthetic import SyntheticStereo

    class Mixed:  # two in-domain synthetic pairs, then a real pair cropped to the same size
        def __init__(self):
            self.syn = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=5, with_occluded=False)
            self.real = BundledMiddlebury(["tsukuba"], max_disp=16, downscale=4.0)

        def __len__(self):
            return 3

        def __getitem__(self, i):
            if i < 2:
                return self.syn[i]
            s = self.real[0]
            return {"left": s["left"][:, :32, :64], "right": s["right"][:, :32, :64], "name": "tsukuba"}

    order, scores = rank_pairs_for_labeling(tiny_pipeline, Mixed(), by="model", statistic="p90")
    assert sorted(order.tolist()) == [0, 1, 2] and scores.shape == (3,)
    assert np.all(np.diff(scores[order]) <= 0)
    top, _ = rank_pairs_for_labeling(tiny_pipeline, Mixed(), by="total", n=1)
    assert len(top) == 1
    with pytest.raises(ValueError, match="statistic"):
        rank_pairs_for_labeling(tiny_pipeline, Mixed(), statistic="median")


def test_stereo_pairs_ranked_by_raw_tau2_when_calibration_has_no_model_part(tiny_pipeline, tiny_stereo):
    import copy

    from bayesrisk.stereo.tools import rank_pairs_for_labeling

    pipe = copy.deepcopy(tiny_pipeline)
    # model scale 0 (as the shipped model's): the calibrated tau^2 map is 0 on every pair
    pipe.calibration_ = {"data_scale": 2.0, "model_scale": 0.0, "scores": np.linspace(0.1, 3.0, 50)}
    s = tiny_stereo[0]
    assert float(np.max(pipe.predict(s["left"], s["right"]).model_uncertainty)) == 0.0
    order, scores = rank_pairs_for_labeling(pipe, tiny_stereo, by="model")
    raw = [float(np.mean(tiny_pipeline.predict(tiny_stereo[i]["left"], tiny_stereo[i]["right"]).model_uncertainty))
           for i in range(len(tiny_stereo))]
    np.testing.assert_allclose(scores, raw)                    # the raw tau^2, not b tau^2 = 0
    assert scores.min() > 0 and np.array_equal(order, np.argsort(-np.array(raw), kind="stable"))
    # "total" and "data" stay the calibrated maps: a U_d + b tau^2 = 2 U_d here
    _, total = rank_pairs_for_labeling(pipe, tiny_stereo, by="total", statistic="p90")
    _, data = rank_pairs_for_labeling(tiny_pipeline, tiny_stereo, by="data", statistic="p90")
    np.testing.assert_allclose(total, 2.0 * data, rtol=1e-5)


def test_messages_and_nan_labels(fitted):
    """no "AUSE scorers" in rank_for_labeling's message; NaN labels refused (S12);
    rank_pairs_for_labeling refuses n above the number of pairs like rank_for_labeling (S12)."""
    from sklearn.linear_model import BayesianRidge

    X = np.random.default_rng(0).uniform(size=(20, 2))
    y = X[:, 0]
    with pytest.raises(TypeError, match="BayesianRidge has no predict_uncertainty") as err:
        rank_for_labeling(BayesianRidge().fit(X, y), X)
    assert "AUSE" not in str(err.value)
    y_test = y[15:].copy()
    y_test[0] = np.nan
    with pytest.raises(ValueError, match="y_test has 1 NaN"):
        active_learning_curve(BayesRiskRegressor(Ridge()), X[:5], y[:5], X[5:15], y[5:15], X[15:], y_test,
                              batch_size=2, n_rounds=1)


def test_stereo_top_n_above_the_pairs_is_refused(tiny_pipeline, tiny_stereo):
    from bayesrisk.stereo.tools import rank_pairs_for_labeling

    with pytest.raises(ValueError, match=r"n must be an integer in \[0, 4\]"):
        rank_pairs_for_labeling(tiny_pipeline, tiny_stereo, n=5)
