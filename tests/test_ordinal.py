import pickle

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.utils.estimator_checks import parametrize_with_checks

from bayesrisk.decomposition import UncertaintyDecomposition
from bayesrisk.distribution import BinnedDistribution
from bayesrisk.ordinal import OrdinalDistributionRegressor, OrdinalMLP

torch.set_num_threads(1)


def _small(**kwargs):
    params = dict(n_bins=16, max_epochs=20, lr=1e-2, batch_size=32, hidden_layer_sizes=(32,))
    params.update(kwargs)
    return OrdinalDistributionRegressor(**params)


# One expected failure (poor_score is not needed: 20 epochs at lr=1e-2 reach R^2 > 0.5
# on check_regressors_train's data): mini-batch training sees repeated samples in other
# batches than weighted ones, so weights are not exactly repeats.
# check_methods_subset_invariance passes: inference runs in float64.
SAMPLE_WEIGHT_XFAIL = {
    "check_sample_weight_equivalence_on_dense_data":
        "stochastic mini-batches: a repeated sample lands in other batches than a weighted one",
}


@parametrize_with_checks([_small(), _small(point_estimate="mode", mode_radius=1)],
                         expected_failed_checks=lambda est: SAMPLE_WEIGHT_XFAIL)
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def _hetero(rng, n):
    X = rng.uniform(0.0, 3.0, size=(n, 1))
    sd = 0.05 + 0.3 * X[:, 0]
    y = np.sin(2 * X[:, 0]) + sd * rng.randn(n)
    return X, y, sd


@pytest.fixture(scope="module")
def hetero_fit():
    rng = np.random.RandomState(0)
    X, y, _ = _hetero(rng, 2000)
    X_test, y_test, sd_test = _hetero(rng, 4000)
    reg = OrdinalDistributionRegressor(n_bins=32, max_epochs=20, lr=5e-3, batch_size=128, random_state=0)
    reg.fit(X, y)
    return reg, X, y, X_test, y_test, sd_test


def _toy(n=120, d=3, seed=0):
    rng = np.random.RandomState(seed)
    X = rng.randn(n, d)
    y = X[:, 0] + 0.1 * rng.randn(n)
    return X, y


# --------------------------------------------------------------- behaviour
def test_data_variance_tracks_true_noise_variance(hetero_fit):
    reg, *_, X_test, y_test, sd_test = hetero_fit
    u = reg.predict_uncertainty(X_test)
    rho = spearmanr(u.data, sd_test**2).correlation
    print(f"Spearman(U_d, true variance) = {rho:.3f}")
    assert rho >= 0.8
    ratio = np.mean(u.data) / np.mean(sd_test**2)
    print(f"mean U_d / mean true variance = {ratio:.3f}")
    assert 0.6 < ratio < 1.6


def test_interval_coverage_on_held_out_data(hetero_fit):
    reg, *_, X_test, y_test, _ = hetero_fit
    lo, hi = reg.predict_interval(X_test, confidence_level=0.95, interpolate=True)
    cov_interp = np.mean((y_test >= lo) & (y_test <= hi))
    elo, ehi = reg.predict_interval(X_test, confidence_level=0.95)
    cov_edge = np.mean((y_test >= elo) & (y_test <= ehi))
    print(f"95% coverage: interpolated {cov_interp:.4f}, bin-edge {cov_edge:.4f}")
    assert 0.93 <= cov_interp <= 0.97
    # edge intervals contain the interpolated ones: conservative, but not absurdly
    assert np.all(elo <= lo) and np.all(hi <= ehi)
    assert cov_interp <= cov_edge <= 0.99


def test_prediction_api_shapes_and_consistency(hetero_fit):
    reg, X, y, X_test, *_ = hetero_fit
    mean, std = reg.predict(X_test[:10], return_std=True)
    dist = reg.predict_distribution(X_test[:10])
    assert isinstance(dist, BinnedDistribution) and dist.shape == (10,)
    np.testing.assert_array_equal(mean, dist.mean())
    np.testing.assert_array_equal(std, dist.std())
    u = reg.predict_uncertainty(X_test[:10])
    assert isinstance(u, UncertaintyDecomposition) and u.model is None
    np.testing.assert_allclose(u.data, std**2, rtol=1e-12)
    assert reg.transform(X_test[:10]).shape == (10, 32)
    assert reg.transform(X_test[:10]).dtype == np.float32
    assert reg.score(X_test, reg.predict(X_test)) == 1.0
    assert not hasattr(reg, "predict_proba")
    assert reg.bin_edges_.shape == (33,) and reg.bin_centers_.shape == reg.bin_widths_.shape == (32,)
    assert reg.bin_edges_[0] < y.min() and reg.bin_edges_[-1] > y.max()
    assert reg.n_iter_ == 20 and len(reg.loss_curve_) == 20 and reg.loss_curve_[-1] < reg.loss_curve_[0]
    assert next(reg.module_.parameters()).device.type == "cpu"


def test_within_bin_variance_option():
    X, y = _toy()
    a = _small(max_epochs=2, random_state=0).fit(X, y)
    b = _small(max_epochs=2, random_state=0, within_bin_variance=True).fit(X, y)
    _, sa = a.predict(X, return_std=True)
    _, sb = b.predict(X, return_std=True)
    np.testing.assert_allclose(sb**2 - sa**2, a.bin_widths_[0] ** 2 / 12, rtol=1e-6)


# --------------------------------------------------------------- reproducibility, clone, pickle
def test_reproducible_bitwise_and_leaves_global_rng_alone():
    X, y = _toy()
    torch.manual_seed(123)
    state = torch.get_rng_state()
    p1 = _small(max_epochs=3, random_state=7, dropout=0.2).fit(X, y).predict(X)
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(999)  # global state must not matter
    p2 = _small(max_epochs=3, random_state=7, dropout=0.2).fit(X, y).predict(X)
    np.testing.assert_array_equal(p1, p2)
    p3 = _small(max_epochs=3, random_state=8, dropout=0.2).fit(X, y).predict(X)
    assert not np.array_equal(p1, p3)


def test_fit_equals_repeated_partial_fit():
    X, y = _toy()
    full = _small(max_epochs=3, random_state=0, target_range=(-5, 5)).fit(X, y)
    part = _small(max_epochs=3, random_state=0, target_range=(-5, 5))
    for _ in range(3):
        part.partial_fit(X, y)
    assert part.n_iter_ == 3
    np.testing.assert_array_equal(full.predict(X), part.predict(X))


def test_clone_and_pickle_round_trip():
    X, y = _toy()
    reg = _small(max_epochs=3, random_state=0).fit(X, y)
    twin = clone(reg)
    assert not hasattr(twin, "module_")
    np.testing.assert_array_equal(twin.fit(X, y).predict(X), reg.predict(X))
    restored = pickle.loads(pickle.dumps(reg))
    np.testing.assert_array_equal(restored.predict(X), reg.predict(X))
    np.testing.assert_array_equal(restored.transform(X), reg.transform(X))
    restored.partial_fit(X, y)  # optimizer state survived the round trip
    assert restored.n_iter_ == 4


# --------------------------------------------------------------- TSUD
def test_tsud_drops_targets_only_after_start():
    X, y = _toy(n=200)
    reg = _small(max_epochs=6, random_state=0, tsud_quantile=0.9, tsud_start=0.5).fit(X, y)
    dropped = np.asarray(reg.tsud_dropped_)
    assert dropped.shape == (6,)
    assert np.all(dropped[:3] == 0)
    # about 10 % of each batch (batches of 32 -> 3 per batch, 7 batches)
    assert np.all(dropped[3:] > 0)
    assert np.all(np.abs(dropped[3:] - 0.1 * 200) <= 7)
    off = _small(max_epochs=6, random_state=0).fit(X, y)
    assert np.all(np.asarray(off.tsud_dropped_) == 0)
    # identical until TSUD starts
    np.testing.assert_array_equal(off.loss_curve_[:3], reg.loss_curve_[:3])
    assert off.loss_curve_[3] != reg.loss_curve_[3]


# --------------------------------------------------------------- options
class _TinyNet(torch.nn.Module):
    def __init__(self, n_features_in, n_bins, width=8):
        super().__init__()
        self.hidden = torch.nn.Linear(n_features_in, width)
        self.act = torch.nn.Tanh()
        self.out = torch.nn.Linear(width, n_bins)

    def forward(self, x):
        return self.out(self.act(self.hidden(x)))


def test_custom_module_and_penultimate_embedding():
    X, y = _toy()
    reg = _small(module=_TinyNet, module_kwargs={"width": 5}, max_epochs=2, random_state=0)
    reg.fit(X, y)
    assert isinstance(reg.module_, _TinyNet)
    assert reg.transform(X).shape == (120, 16)
    reg.set_params(embedding="penultimate")
    assert reg.transform(X).shape == (120, 5)
    assert reg.get_feature_names_out().shape == (5,)
    mlp = _small(embedding="penultimate", max_epochs=1, random_state=0).fit(X, y)
    assert isinstance(mlp.module_, OrdinalMLP) and mlp.transform(X).shape == (120, 32)


def test_early_stopping_restores_best_and_stops():
    X, y = _toy(n=200)
    reg = _small(max_epochs=200, early_stopping=True, n_iter_no_change=3, random_state=0).fit(X, y)
    assert reg.n_iter_ < 200
    assert len(reg.validation_loss_curve_) == reg.n_iter_
    assert reg.best_loss_ == pytest.approx(min(reg.validation_loss_curve_))


def test_log_spacing_and_optimizer_class():
    rng = np.random.RandomState(0)
    X = rng.rand(150, 2)
    y = np.exp(2 * X[:, 0]) + 0.05 * rng.rand(150)
    reg = _small(spacing="log", optimizer=torch.optim.SGD, lr=0.1, max_epochs=3, random_state=0).fit(X, y)
    assert np.all(np.diff(reg.bin_widths_) > 0)
    assert reg.bin_edges_[0] < y.min() and reg.bin_edges_[-1] > y.max()
    assert np.all(np.isfinite(reg.predict(X)))


def test_verbose_progress_bar(capsys):
    X, y = _toy(n=40)
    _small(max_epochs=2, verbose=1, random_state=0).fit(X, y)
    assert "epoch" in capsys.readouterr().err


# --------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "params, match",
    [
        (dict(n_bins=1), "n_bins must be an integer >= 2"),
        (dict(n_bins=3.5), "n_bins must be an integer >= 2"),
        (dict(spacing="linear"), "spacing must be one of"),
        (dict(target_range=(1.0, 0.0)), "target_range must be"),
        (dict(target_range=(0.0, np.inf)), "target_range must be"),
        (dict(target_range=(-1.0, 1.0), spacing="log", bin_offset=0.5), "low \\+ offset > 0"),
        (dict(spacing="log", bin_offset=-10.0), "min\\(y\\) \\+ bin_offset > 0"),
        (dict(lr=0.0), "lr must be"),
        (dict(batch_size=0), "batch_size must be"),
        (dict(max_epochs=0), "max_epochs must be"),
        (dict(tsud_quantile=0.0), "tsud_quantile must be"),
        (dict(tsud_start=2.0), "tsud_start must be"),
        (dict(validation_fraction=1.0), "validation_fraction must be"),
        (dict(dropout=1.0), "dropout must be"),
        (dict(hidden_layer_sizes=(0,)), "hidden_layer_sizes must be"),
        (dict(optimizer="lbfgs"), "optimizer must be one of"),
        (dict(embedding="features"), "embedding must be one of"),
        (dict(device="tpu9"), "device must be a valid torch device"),
        (dict(point_estimate="argmax"), "point_estimate must be one of \\('mean', 'median', 'mode'\\)"),
        (dict(point_estimate=None), "point_estimate must be one of"),
        (dict(point_estimate="mode", mode_radius=-1), "mode_radius must be an integer >= 0"),
        (dict(mode_radius=2.0), "mode_radius must be an integer >= 0"),
        (dict(mode_radius=True), "mode_radius must be an integer >= 0"),
    ],
)
def test_bad_parameters(params, match):
    X, y = _toy(n=30)
    kwargs = dict(max_epochs=1)
    kwargs.update(params)
    with pytest.raises(ValueError, match=match):
        _small(**kwargs).fit(X, y)


def test_bad_data_and_modules():
    X, y = _toy(n=30)
    Xn = X.copy()
    Xn[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        _small().fit(Xn, y)
    yi = y.copy()
    yi[3] = np.inf
    with pytest.raises(ValueError, match="infinity"):
        _small().fit(X, yi)
    with pytest.raises(ValueError, match="2D array"):
        _small().fit(X[:, 0], y)
    with pytest.raises(ValueError, match="inconsistent numbers of samples"):
        _small().fit(X, y[:-1])
    with pytest.raises(ValueError, match=r"y has \d+ value\(s\) outside the target range \[-0.5, 0.5\]"):
        _small(target_range=(-0.5, 0.5)).fit(X, y)
    with pytest.raises(TypeError, match="not an instance"):
        _small(module=_TinyNet(3, 16)).fit(X, y)
    with pytest.raises(ValueError, match="logits"):
        _small(module=lambda d, k: _TinyNet(d, k + 1), n_bins=8).fit(X, y)
    with pytest.raises(ValueError, match="early_stopping needs at least 2 samples"):
        _small(early_stopping=True).fit(X[:1], y[:1])
    with pytest.raises(NotFittedError):
        _small().predict(X)
    reg = _small(max_epochs=1, random_state=0).fit(X, y)
    with pytest.raises(ValueError, match="X has 2 features"):
        reg.predict(X[:, :2])
    with pytest.raises(ValueError, match="confidence_level must be in"):
        reg.predict_interval(X, confidence_level=95)


def test_partial_fit_keeps_bins_and_warns_outside_learned_range():
    X, y = _toy(n=60)
    reg = _small(random_state=0).partial_fit(X, y)
    edges = reg.bin_edges_.copy()
    with pytest.warns(UserWarning, match="outside the target range"):
        reg.partial_fit(X, y * 10)
    np.testing.assert_array_equal(reg.bin_edges_, edges)
    fixed = _small(random_state=0, target_range=(-5.0, 5.0)).partial_fit(X, y)
    with pytest.raises(ValueError, match="outside the target range"):
        fixed.partial_fit(X, y * 10)


# --------------------------------------------------------------- weights, levels
def test_sample_weight_weights_the_loss():
    rng = np.random.RandomState(0)
    X = rng.uniform(-1, 1, size=(400, 1))
    y = np.where(rng.rand(400) < 0.5, 0.0, 2.0) + 0.05 * rng.randn(400)  # two modes
    high = y > 1.0
    sw = np.where(high, 10.0, 1.0)
    kw = dict(n_bins=16, max_epochs=15, lr=1e-2, random_state=0, target_range=(-0.5, 2.5))
    plain = OrdinalDistributionRegressor(**kw).fit(X, y)
    weighted = OrdinalDistributionRegressor(**kw).fit(X, y, sample_weight=sw)
    # the weighted fit puts more mass on the up-weighted mode
    assert weighted.predict(X).mean() > plain.predict(X).mean() + 0.3
    # equal weights are exactly no weights; a constant factor changes nothing either
    ones = OrdinalDistributionRegressor(**kw).fit(X, y, sample_weight=np.full(400, 3.0))
    np.testing.assert_array_equal(ones.predict(X), plain.predict(X))
    twice = OrdinalDistributionRegressor(**kw).fit(X, y, sample_weight=2 * sw)
    np.testing.assert_allclose(twice.predict(X), weighted.predict(X), rtol=1e-5, atol=1e-5)
    es = OrdinalDistributionRegressor(early_stopping=True, **kw).fit(X, y, sample_weight=sw)
    assert np.all(np.isfinite(es.validation_loss_curve_))
    OrdinalDistributionRegressor(**kw).partial_fit(X, y, sample_weight=sw)
    with pytest.raises(ValueError, match="(?i)sample.weight"):
        OrdinalDistributionRegressor(**kw).fit(X, y, sample_weight=-sw)


def test_rows_do_not_depend_on_the_batch():
    X, y = _toy(300)
    reg = _small(random_state=0).fit(X, y)
    Q = np.random.RandomState(1).randn(700, 3)
    full_t, full_m = reg.transform(Q), reg.predict(Q)
    one_t = np.vstack([reg.transform(Q[i:i + 1]) for i in range(0, 700, 7)])
    one_m = np.concatenate([reg.predict(Q[i:i + 1]) for i in range(0, 700, 7)])
    np.testing.assert_array_equal(one_t, full_t[::7])
    np.testing.assert_allclose(one_m, full_m[::7], rtol=1e-12, atol=1e-12)


def test_confidence_level_lists_and_return_std():
    X, y = _toy()
    reg = _small(random_state=0, max_epochs=3).fit(X, y)
    lo, hi = reg.predict_interval(X[:5], confidence_level=[0.5, 0.95])
    assert lo.shape == hi.shape == (5, 2)
    lo95, hi95 = reg.predict_interval(X[:5], confidence_level=np.float64(0.95))
    np.testing.assert_array_equal(lo[:, 1], lo95)
    np.testing.assert_array_equal(hi[:, 1], hi95)
    _, std = reg.predict(X[:5], return_std=True)  # sqrt(total): no model part here
    np.testing.assert_allclose(std ** 2, reg.predict_uncertainty(X[:5]).total)
    with pytest.raises(ValueError, match="confidence_level"):
        reg.predict_interval(X[:5], confidence_level=[0.5, 1.0])


# --------------------------------------------------------------- point estimates
def _two_modes(rng, n):
    """y = +1 with probability 0.75 where x > 0 (0.25 where x < 0), else -1; small noise."""
    X = rng.uniform(-1, 1, size=(n, 1))
    p_up = np.where(X[:, 0] > 0, 0.75, 0.25)
    y = np.where(rng.rand(n) < p_up, 1.0, -1.0) + 0.05 * rng.randn(n)
    return X, y


@pytest.fixture(scope="module")
def bimodal_fit():
    rng = np.random.RandomState(0)
    X, y = _two_modes(rng, 800)
    X_test, y_test = _two_modes(rng, 3000)
    reg = OrdinalDistributionRegressor(n_bins=24, target_range=(-1.6, 1.6), max_epochs=15, lr=1e-2,
                                       hidden_layer_sizes=(32,), random_state=0).fit(X, y)
    return reg, X, y, X_test, y_test


def test_median_and_mode_beat_the_mean_on_two_modes(bimodal_fit):
    reg, X, y, X_test, y_test = bimodal_fit
    mae, tol_err, u = {}, {}, {}
    for estimate in ("mean", "median", "mode"):
        reg.set_params(point_estimate=estimate, mode_radius=2)
        pred, std = reg.predict(X_test, return_std=True)
        mae[estimate] = float(np.mean(np.abs(pred - y_test)))
        tol_err[estimate] = float(np.mean(np.abs(pred - y_test) > 0.3))  # a D1-like tolerance error
        u[estimate] = reg.predict_uncertainty(X_test)
        np.testing.assert_array_equal(u[estimate].mean, pred)
        np.testing.assert_allclose(std ** 2, u[estimate].data, rtol=1e-12)
    reg.set_params(point_estimate="mean", mode_radius=4)
    print(f"MAE {mae}, fraction |error| > 0.3 {tol_err}")
    # the mean sits between the modes (~0.5 from the nearer one): MAE ~0.75 against ~0.5 on a mode
    assert mae["median"] < mae["mean"] - 0.1 and mae["mode"] < mae["mean"] - 0.1
    assert tol_err["mode"] < 0.5 * tol_err["mean"]
    # the data uncertainty of a point is its expected squared error: never below the variance,
    # and its gap is (mean - point)^2
    var = u["mean"].data
    for estimate in ("median", "mode"):
        assert np.all(u[estimate].data >= var * (1 - 1e-12))
        np.testing.assert_allclose(u[estimate].data - var, (u["mean"].mean - u[estimate].mean) ** 2,
                                   rtol=1e-6, atol=1e-10)
        assert np.mean(u[estimate].data) > np.mean(var) + 0.1
    # the interval is the PMF's whatever the point
    dist = reg.predict_distribution(X_test[:50])
    lo, hi = reg.set_params(point_estimate="mode").predict_interval(X_test[:50])
    reg.set_params(point_estimate="mean")
    np.testing.assert_array_equal(lo, dist.interval()[0])
    np.testing.assert_array_equal(hi, dist.interval()[1])


def test_point_estimate_is_inference_only_and_matches_the_distribution(bimodal_fit):
    reg, X, y, X_test, _ = bimodal_fit
    Q = X_test[:40]
    dist = reg.predict_distribution(Q)
    # the default is exactly the PMF mean and variance (the estimator's results before the option)
    mean, std = reg.predict(Q, return_std=True)
    np.testing.assert_array_equal(mean, dist.mean())
    np.testing.assert_array_equal(std, dist.std())
    np.testing.assert_array_equal(reg.predict_uncertainty(Q).data, dist.var())
    # a model fitted with another point_estimate has the same network; set_params after fit works
    mode = clone(reg).set_params(point_estimate="mode", mode_radius=1).fit(X, y)
    np.testing.assert_array_equal(mode.transform(Q), reg.transform(Q))
    np.testing.assert_array_equal(mode.predict(Q), dist.mode_mean(1))
    med = pickle.loads(pickle.dumps(mode.set_params(point_estimate="median", within_bin_variance=True)))
    point, std = med.predict(Q, return_std=True)
    np.testing.assert_array_equal(point, dist.median())
    np.testing.assert_allclose(std ** 2, dist.risk(dist.median(), within_bin=True), rtol=1e-12)
    # a bad value set after fit is refused at predict time, naming the parameter
    with pytest.raises(ValueError, match="point_estimate must be one of"):
        clone(reg).set_params(point_estimate="Mode").fit(X, y)
    bad = pickle.loads(pickle.dumps(reg)).set_params(mode_radius=-3, point_estimate="mode")
    with pytest.raises(ValueError, match="mode_radius must be an integer >= 0, got -3"):
        bad.predict(Q)
    with pytest.raises(ValueError, match="point_estimate must be one of"):
        bad.set_params(point_estimate="max").predict_uncertainty(Q)


def test_feature_names_out_checks_the_fitted_names():
    """(docs/reliability.md S12) input_features that differ from feature_names_in_ are refused (as by
    scikit-learn's transformers), not silently accepted."""
    pd = pytest.importorskip("pandas")
    X, y = _toy()
    df = pd.DataFrame(X, columns=[f"f{j}" for j in range(X.shape[1])])
    reg = _small(max_epochs=1, random_state=0).fit(df, y)
    out = reg.get_feature_names_out()
    np.testing.assert_array_equal(reg.get_feature_names_out(list(df.columns)), out)
    with pytest.raises(ValueError, match="feature_names_in_"):
        reg.get_feature_names_out(["x"] * X.shape[1])
    with pytest.raises(ValueError, match="input_features should have length"):
        _small(max_epochs=1, random_state=0).fit(X, y).get_feature_names_out(["f0"])


# --------------------------------------------------------------------------- float32 limits: targets, far queries, weight decay
def test_odr_refuses_targets_float32_cannot_hold():
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 2))
    y = X[:, 0] + 3
    with pytest.raises(ValueError, match=r"y \(or target_range\) reaches magnitude .*e\+39.*float32"):
        OrdinalDistributionRegressor(n_bins=8, max_epochs=1).fit(X, y * 1e39)
    with pytest.raises(ValueError, match=r"reaches magnitude 1e\+20"):
        OrdinalDistributionRegressor(n_bins=8, max_epochs=1, target_range=(0, 1e20)).fit(X, y)
    odr = OrdinalDistributionRegressor(n_bins=8, max_epochs=1).fit(X, y * 1e15)  # within the limit: finite
    assert np.isfinite(odr.predict(X)).all()


def test_odr_predict_far_outside_float32_names_the_input():
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 2))
    odr = OrdinalDistributionRegressor(n_bins=8, max_epochs=1).fit(X, X[:, 0])
    with pytest.raises(ValueError, match=r"X has values too far from the training data .* 1 row\(s\) .*1e\+300"):
        odr.predict(np.array([[1e300, 0.0], [0.0, 0.0]]))


@pytest.mark.parametrize("wd", [float("inf"), float("nan")])
def test_odr_weight_decay_must_be_finite(wd):
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    with pytest.raises(ValueError, match="weight_decay must be a finite number >= 0"):
        OrdinalDistributionRegressor(weight_decay=wd).fit(np.ones((4, 1)), np.arange(4.0))
