"""Bad inputs to every public entry point get a clear error naming the argument and the problem
(or a documented, warned behaviour). The table in docs/reliability.md lists the outcomes."""
import warnings

import numpy as np
import pytest
import torch

from bayesrisk import metrics as M
from bayesrisk.meta import BayesRiskRegressor
from bayesrisk.nuq import NUQKernelRegressor
from bayesrisk.ordinal import OrdinalDistributionRegressor
from bayesrisk.metrics import get_scorer

pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")

RNG = np.random.default_rng(0)
X = RNG.normal(size=(40, 3))
Y = X[:, 0] + 0.1 * RNG.normal(size=40)


def _make(name):
    if name == "odr":
        return OrdinalDistributionRegressor(n_bins=8, max_epochs=2, random_state=0)
    if name == "nuq":
        return NUQKernelRegressor(n_neighbors=5)
    return BayesRiskRegressor(estimator=OrdinalDistributionRegressor(n_bins=8, max_epochs=2, random_state=0),
                              nuq=NUQKernelRegressor(n_neighbors=5))


ESTIMATORS = ["odr", "nuq", "brr"]


def _with(a, idx, value):
    a = np.array(a, dtype=np.float64)
    a[idx] = value
    return a


# --------------------------------------------------------------------------- estimators: fit
@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("X_, y_, match", [
    (_with(X, (0, 0), np.nan), Y, "Input X contains NaN"),
    (_with(X, (3, 1), np.inf), Y, "Input X contains infinity"),
    (_with(X, (3, 1), -np.inf), Y, "Input X contains infinity"),
    (X, _with(Y, 5, np.nan), "Input y contains NaN"),
    (X, _with(Y, 5, np.inf), "Input y contains infinity"),
    (X[:, 0], Y, "Expected 2D array, got 1D array"),
    (X[:, :, None], Y, "Found array with dim 3"),
    (X[:0], Y[:0], "0 sample"),
    (X, np.c_[Y, Y], "y should be a 1d array"),
    (X, Y[:-1], "inconsistent numbers of samples"),
    (np.full((40, 3), "a"), Y, "(could not convert string|not compatible with arrays of bytes/strings)"),
    (X[:, :0], Y, "0 feature"),
])
def test_fit_rejects_bad_data(name, X_, y_, match):
    with pytest.raises(ValueError, match=match):
        _make(name).fit(X_, y_)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_predict_rejects_bad_data(name):
    est = _make(name).fit(X, Y)
    with pytest.raises(ValueError, match="Input X contains NaN"):
        est.predict(_with(X, (1, 1), np.nan))
    with pytest.raises(ValueError, match="X has 2 features, but .* expecting 3 features"):
        est.predict(X[:, :2])
    with pytest.raises(ValueError, match="0 sample"):
        est.predict(X[:0])
    with pytest.raises(ValueError, match="Input X contains NaN"):
        est.predict_uncertainty(_with(X, (1, 1), np.nan))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_unfitted_estimator_raises(name):
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError, match="not fitted"):
        _make(name).predict(X)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_single_sample_is_finite(name):
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        est = _make(name).fit(X[:1], Y[:1])
    u = est.predict_uncertainty(X)
    for part in (u.mean, u.data, u.model):
        if part is not None:
            assert np.isfinite(part).all()
    if name != "odr":  # NUQ shrinks n_neighbors to n_samples and says so
        assert any("larger than n_samples=1" in str(w.message) for w in rec)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_constant_target_is_finite(name):
    est = _make(name).fit(X, np.full(40, 3.0))
    u = est.predict_uncertainty(X)
    assert np.isfinite(u.mean).all() and np.allclose(u.mean, 3.0, atol=0.5)
    for part in (u.data, u.model):
        if part is not None:
            assert np.isfinite(part).all() and (part >= 0).all()


@pytest.mark.parametrize("name", ESTIMATORS)
def test_low_precision_and_object_dtypes_are_converted(name):
    """float16/float32/int/object-of-numbers inputs are converted to float64 (sklearn's check_array);
    the float16 rounding is the only difference."""
    ref = _make(name).fit(X, Y).predict(X)
    for conv in (lambda a: a.astype(np.float16), lambda a: a.astype(object), lambda a: a.astype(np.float32)):
        out = _make(name).fit(conv(X), Y).predict(conv(X))
        assert out.dtype.kind == "f" and np.isfinite(out).all()
        np.testing.assert_allclose(out, ref, atol=0.1 if conv(X).dtype == np.float16 else 1e-5)


def test_odr_y_outside_fixed_range_raises():
    with pytest.raises(ValueError, match=r"y has \d+ value\(s\) outside the target range \[0, 1\].*widen target_range"):
        OrdinalDistributionRegressor(n_bins=8, target_range=(0, 1), max_epochs=1).fit(X, Y)


def test_odr_partial_fit_outside_learned_range_warns():
    est = OrdinalDistributionRegressor(n_bins=8, max_epochs=1, random_state=0).fit(X, Y)
    with pytest.warns(UserWarning, match="outside the target range"):
        est.partial_fit(X, Y * 100)


@pytest.mark.parametrize("params, match", [
    ({"n_bins": 1}, "n_bins"), ({"n_bins": 0}, "n_bins"), ({"lr": -1.0}, "lr"), ({"lr": float("nan")}, "lr"),
    ({"batch_size": 0}, "batch_size"), ({"target_range": (1, 0)}, "target_range"),
    ({"target_range": (0, np.inf)}, "target_range"), ({"spacing": "cubic"}, "spacing"),
])
def test_odr_bad_parameters(params, match):
    with pytest.raises((ValueError, TypeError), match=match):
        OrdinalDistributionRegressor(max_epochs=1, **params).fit(X, Y)


@pytest.mark.parametrize("params, match", [
    ({"bandwidth": -1.0}, "bandwidth"), ({"bandwidth": 0.0}, "bandwidth"), ({"bandwidth": np.nan}, "bandwidth"),
    ({"n_neighbors": 0}, "n_neighbors"), ({"kernel": "cosine"}, "kernel"), ({"prior_count": -1}, "prior_count"),
])
def test_nuq_bad_parameters(params, match):
    with pytest.raises((ValueError, TypeError), match=match):
        NUQKernelRegressor(**params).fit(X, Y)


# --------------------------------------------------------------------------- metrics and scorers
A = RNG.normal(size=50)
B = A + 0.1
U = np.abs(RNG.normal(size=50)) + 0.01
NAN_A = _with(A, 0, np.nan)


@pytest.mark.parametrize("fn", [M.epe, M.d1_error])
def test_error_metrics_bad_inputs(fn):
    with pytest.raises(ValueError, match="y_pred contains NaN or infinite values at 1 of 50"):
        fn(A, NAN_A)
    with pytest.raises(ValueError, match="y_true contains NaN or infinite"):
        fn(_with(A, 3, np.inf), B)
    with pytest.raises(ValueError, match=r"shape mismatch: y_pred has shape \(49,\) but y_true has shape \(50,\)"):
        fn(A, B[:-1])
    with pytest.raises(ValueError, match="no valid entries: y_true is empty"):
        fn(A[:0], B[:0])
    with pytest.raises(ValueError, match="no valid entries: mask selects nothing"):
        fn(A, B, mask=np.zeros(50, bool))
    with pytest.raises(TypeError, match="y_true must be a numeric array, got dtype object"):
        fn(A.astype(object), B)
    with pytest.raises(TypeError, match="y_true must be a numeric array, got dtype <U1"):
        fn(np.array(["a"] * 50), B)
    with pytest.raises(TypeError, match="mask must be a boolean array"):
        fn(A, B, mask=np.ones(50))
    # NaN under a False mask is fine: the documented way to exclude unknown ground truth
    assert np.isfinite(fn(NAN_A, B, mask=~np.isnan(NAN_A)))
    assert np.isfinite(fn(A.astype(np.float16), B.astype(np.float16)))


def test_ause_bad_inputs():
    with pytest.raises(ValueError, match="uncertainty contains NaN at 1 of 50"):
        M.ause_score(A, B, NAN_A)
    with pytest.raises(ValueError, match=r"shape mismatch: uncertainty has shape \(3,\)"):
        M.ause_score(A, B, U[:3])
    with pytest.raises(ValueError, match="no valid entries"):
        M.ause_score(A[:0], B[:0], U[:0])
    # documented: +inf uncertainty is allowed (ranked most uncertain); one sample and constant errors give 0
    assert np.isfinite(M.ause_score(A, B + RNG.normal(size=50), _with(U, 0, np.inf)))
    assert M.ause_score(A[:1], B[:1], U[:1]) == 0.0
    assert M.ause_score(A, A, U) == 0.0


def test_interval_metrics_bad_inputs():
    with pytest.raises(ValueError, match="y_true contains NaN or infinite"):
        M.coverage_score(NAN_A, B - 1, B + 1)
    with pytest.raises(ValueError, match="lower > upper at 50 of 50"):
        M.coverage_score(A, B + 1, B - 1)
    with pytest.raises(ValueError, match=r"shape mismatch: upper has shape \(2,\)"):
        M.coverage_score(A, B, B[:2])
    with pytest.raises(ValueError, match="lower contains NaN"):
        M.mean_interval_width(NAN_A, B)
    with pytest.raises(ValueError, match="uncertainty has 50 negative values"):
        M.mean_uncertainty(-U)
    with pytest.raises(ValueError, match="uncertainty contains NaN"):
        M.mean_uncertainty(NAN_A)


@pytest.mark.parametrize("scorer", ["ause_total", "ause_model", "coverage95", "calibration95", "interval_width95"])
def test_scorers_reject_nan_targets(scorer):
    try:
        s = get_scorer(scorer)
    except (KeyError, ValueError):
        pytest.skip(f"no scorer {scorer!r}")
    est = NUQKernelRegressor(n_neighbors=5).fit(X, Y)
    if scorer.startswith("interval_width"):  # documented: y is not used by the width scorer
        assert np.isfinite(s(est, X, _with(Y, 0, np.nan)))
        return
    with pytest.raises(ValueError, match="NaN"):
        s(est, X, _with(Y, 0, np.nan))
    with pytest.raises(ValueError, match="shape mismatch|inconsistent"):
        s(est, X, Y[:-1])


# --------------------------------------------------------------------------- stereo pipeline
@pytest.fixture(scope="module")
def pipe():
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(1)
    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
    return StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=20,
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

    return StereoUncertaintyPipeline(max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=20, verbose=0)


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
        StereoUncertaintyPipeline(max_disp=16, crop_size=(64, 64), epochs=1, verbose=0).fit(_Modified(lambda s: s))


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
    """Issue 24: a uint8 tensor is read like a uint8 array (it was told to "pass uint8 images");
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
    """Issue 24, C4: sample dicts holding numpy arrays (not tensors) failed with `.numpy`."""
    import copy

    from bayesrisk.stereo import SyntheticStereo

    ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=3)
    as_numpy = [{k: (v.permute(1, 2, 0).numpy() if k in ("left", "right") else v.numpy() if torch.is_tensor(v) else v)
                 for k, v in ds[i].items()} for i in range(2)]  # (H, W, 3) images, (H, W) maps
    ev = pipe.evaluate(as_numpy)
    ref = pipe.evaluate(ds)
    assert ev.summary()["epe"] == pytest.approx(ref.summary()["epe"])
    copy.copy(pipe).calibrate(as_numpy)
