"""Calibrated data + model uncertainty: risk scales and conformal intervals (docs/algorithms.md §3b).

:class:`CalibratedUncertaintyRegressor` wraps any estimator that reports its uncertainty
(``predict_uncertainty(X)`` returning an :class:`~bayesrisk.decomposition.UncertaintyDecomposition`,
or ``predict(X, return_std=True)``) and learns, on data the base model was not fitted on:

1. **risk scales** ``a, b >= 0`` such that ``total = a U_d + b tau^2`` is the variance of the
   prediction error ``e = y - y_hat`` (Gaussian maximum likelihood, see
   :func:`fit_risk_scales`);
2. a **conformal quantile** of the normalised score ``s = |e| / sqrt(total)``, so that
   ``y_hat -+ q sqrt(total)`` covers a new exchangeable sample with probability ``>= c``.

With ``cv="split"`` a calibration split is held out; with ``cv=K`` (or a scikit-learn
splitter) the K fold models give out-of-fold scores and the intervals are CV+ (Barber et
al., 2021) or the averaged model's (``interval``; by default the one of the two that covers
nearer to 95 % on inner halves of the training data), for small data sets; the default
``cv="auto"`` is ``cv=10`` (``AUTO_CV_FOLDS``) up to 5000 samples and "split" above. See
``docs/calibration.md``.

It stays one module (over 700 lines): the estimator's ``fit`` is one procedure (split or folds,
the risk-scale fit, the conformal scores, the CV+ intervals) and the helpers here serve only it;
:func:`fit_risk_scales` and :func:`conformal_rank` are its public building blocks.
"""
from __future__ import annotations

import inspect
import numbers
from collections.abc import Iterator
from functools import partial

import numpy as np
from sklearn.base import BaseEstimator, MetaEstimatorMixin, RegressorMixin, clone
from sklearn.frozen import FrozenEstimator
from sklearn.model_selection import train_test_split
from sklearn.pipeline import Pipeline
from sklearn.utils import _safe_indexing, check_random_state
from sklearn.utils.validation import _check_sample_weight, check_is_fitted

from ._crossfit import N_JOBS, check_cv_splits, fit_out_of_fold
from ._validation import (
    RANDOM_STATE,
    Constraint,
    Interval,
    StrOptions,
    check_confidence_level,
    check_meta_input,
    validate_params,
)
from .decomposition import UncertaintyDecomposition
from ._risk_scales import _REL_FLOOR, InfiniteIntervalWarning, _warn_infinite, conformal_rank, fit_risk_scales
from .meta import _REGRESSORS, BayesRiskRegressor, DefaultEstimatorParamsMixin, _accepts_return_std, is_frozen
from ._protocol import unwrap_pipeline

__all__ = ["CalibratedUncertaintyRegressor", "fit_risk_scales", "conformal_rank",
           "InfiniteIntervalWarning", "INTERVALS", "AUTO_INTERVAL_MIN_SAMPLES"]

_PARTS = ("data", "model")
_COMPONENTS = ("auto", "data", "model")
_CV_SPLITS = Constraint(lambda cv: not isinstance(cv, str) and (hasattr(cv, "split") or hasattr(cv, "__iter__")),
                        "a CV splitter (or an iterable of (train, test) index arrays)")
#: CV+ works on (n_calibration x n_queries) matrices; queries per block keep them this large
_CVPLUS_BLOCK = 1 << 22
#: ``cv="auto"``: cross-fitting with this many folds (CV+) up to AUTO_CV_MAX_SAMPLES samples,
#: a calibration split above (docs/uci_benchmark.md: on the small UCI sets CV+ beats the split
#: by 0.08-0.34 nats, and 10 folds beat 5 on all four sets by 0.01-0.08 nats with intervals
#: closer to nominal; above the limit the CV+ interval's n_calibration x n_queries cost grows)
AUTO_CV_FOLDS = 10
AUTO_CV_MAX_SAMPLES = 5000
#: the interval rules of a cross-fitted model (``interval``)
INTERVALS = ("cv+", "averaged", "auto")
#: ``interval="auto"`` chooses only from this many samples on (fewer: CV+; two halves of fewer
#: than 50 samples cannot tell two coverages near 95 % apart)
AUTO_INTERVAL_MIN_SAMPLES = 100
#: the level at which ``interval="auto"`` compares the two rules on the inner halves
AUTO_INTERVAL_LEVEL = 0.95
#: folds of the clones ``interval="auto"`` fits on the inner halves (at most the model's own; 3
#: folds cost 0.3-0.4 fits less on the UCI sets but left energy and concrete nearer 93 %:
#: docs/uci_benchmark.md)
AUTO_INTERVAL_FOLDS = 5


# --------------------------------------------------------------------------- helpers
def _uncertainty_method(estimator):
    """How ``estimator`` (fitted or not, possibly a Pipeline or a FrozenEstimator) reports uncertainty."""
    final = estimator
    while isinstance(final, (Pipeline, FrozenEstimator)):
        final = final.estimator if isinstance(final, FrozenEstimator) else final[-1]
    if hasattr(final, "predict_uncertainty"):
        return "predict_uncertainty"
    if _accepts_return_std(final):
        return "return_std"
    raise TypeError(
        f"{type(final).__name__} reports no uncertainty: CalibratedUncertaintyRegressor needs "
        "an estimator with predict_uncertainty(X) or predict(X, return_std=True)"
    )


def _fit_accepts_sample_weight(estimator):
    """``fit`` names ``sample_weight`` or takes ``**fit_params`` (a meta-estimator passing
    them on, like ``BayesRiskRegressor``)."""
    try:
        params = inspect.signature(estimator.fit).parameters
    except (TypeError, ValueError):
        return False
    return "sample_weight" in params or any(p.kind == p.VAR_KEYWORD for p in params.values())


def _base_parts(estimator, X, method):
    """Mean ``(n,)`` and the base's variance parts ``{"data": (n,), "model": (n,)}``
    (only those it provides; a ``return_std`` base gives ``std**2`` as "data")."""
    final, Xf = unwrap_pipeline(estimator, X)
    n = len(X)
    if method == "predict_uncertainty":
        res = final.predict_uncertainty(Xf)
        mean, parts = res.mean, {"data": res.data, "model": res.model}
    else:
        mean, std = final.predict(Xf, return_std=True)
        parts = {"data": np.square(np.asarray(std, dtype=np.float64))}
    out = {}
    for name, value in {"mean": mean, **parts}.items():
        if value is None:
            continue
        v = np.asarray(value, dtype=np.float64)
        if v.size != n:
            raise ValueError(
                f"{type(final).__name__} returned a {name} of {v.size} values (shape {v.shape}) for "
                f"{n} samples; expected one per sample")
        v = v.reshape(n)
        if name == "mean":
            mean = v
            continue
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            bad = int(np.sum(~(np.isfinite(v) & (v >= 0))))
            raise ValueError(
                f"{type(final).__name__} returned a {name} variance with {bad} negative, NaN "
                f"or infinite values of {n}; variances must be finite and >= 0"
            )
        out[name] = v
    if not out:
        raise ValueError(f"{type(final).__name__}.predict_uncertainty gave neither data nor model")
    return mean, out


def _kth_smallest(values, k, axis=0):
    """``k``-th smallest (1-based) along ``axis``; ``+inf`` when ``k`` exceeds the size."""
    size = values.shape[axis]
    if k > size:
        shape = list(values.shape)
        del shape[axis]
        return np.full(shape, np.inf)
    return np.take(np.partition(values, k - 1, axis=axis), k - 1, axis=axis)


# --------------------------------------------------------------------------- estimator
class CalibratedUncertaintyRegressor(DefaultEstimatorParamsMixin, MetaEstimatorMixin, RegressorMixin,
                                     BaseEstimator):
    """Calibrate a regressor's data and model uncertainty and give conformal intervals.

    On samples the base estimator was not fitted on, the estimator learns non-negative
    risk scales ``a`` (data) and ``b`` (model) and an optional constant ``c`` with

        total(x) = c + a U_d(x) + b tau^2(x)  ~=  E[(y - y_hat)^2 | x]

    (Gaussian maximum likelihood of the errors, :func:`fit_risk_scales`), and the
    split-conformal quantile ``q_c`` of the normalised score ``|y - y_hat| / sqrt(total)``.
    ``predict_interval(X, c)`` is ``y_hat -+ q_c sqrt(total)``: on exchangeable data it
    covers a new sample with probability at least ``c``. Under distribution shift there is
    no such guarantee; there the model part ``b tau^2`` (large far from the training data)
    is what widens the interval.

    Parameters
    ----------
    estimator : estimator or None, default=None
        A regressor with ``predict_uncertainty(X)`` (``OrdinalDistributionRegressor``,
        ``NUQKernelRegressor``, ``BayesRiskRegressor``, the baselines) or with
        ``predict(X, return_std=True)`` (``GaussianProcessRegressor``, ``BayesianRidge``),
        possibly as the last step of a ``Pipeline``. A ``return_std`` base has one variance,
        ``std**2``, calibrated as the data part (one scale). ``None`` means
        ``BayesRiskRegressor()`` (a ``HistGradientBoostingRegressor(min_samples_leaf=5)`` with
        NUQ on the input features: the recipe with the best NLL on the UCI benchmark,
        docs/uci_benchmark.md). Cloned at fit. An already fitted estimator is passed as
        ``sklearn.frozen.FrozenEstimator(fitted)`` (scikit-learn's way to say "already
        fitted", used by every estimator of the library): nothing is fitted and all of the
        data passed to ``fit`` calibrate it (``cv`` must then be left at "auto").
    cv : "auto", "split", int >= 2, CV splitter or iterable of splits, default="auto"
        "auto": 10-fold cross-fitting (CV+, as ``cv=10``) up to 5000 samples, "split" above
        (``AUTO_CV_FOLDS``, ``AUTO_CV_MAX_SAMPLES``; docs/uci_benchmark.md measures why).
        "split": fit a clone on a random ``1 - calibration_size`` part of the data and
        calibrate on the rest. An int ``K`` or a splitter (``KFold``, ...):
        cross-fitting; K clones are fitted, each sample is scored by the clone that did not
        see it, and intervals are CV+ (coverage ``>= 1 - 2(1 - c)`` in theory, about ``c``
        in practice; Barber et al., 2021). An int uses a shuffled ``KFold`` seeded by
        ``random_state``; an iterable of ``(train, test)`` index arrays is used as given
        (the test folds must be disjoint).
    calibration_size : float in (0, 1) or int >= 2, default=0.25
        Size of the calibration split for ``cv="split"`` (fraction or count).
    interval : {"auto", "cv+", "averaged"}, default="auto"
        The intervals of a cross-fitted model (ignored with "split" and a frozen estimator,
        which have one). "cv+": CV+ over the K fold models (the coverage guarantee above;
        it over-covers where the fold models disagree much, e.g. 98.9 % at 95 % on the UCI
        yacht set). "averaged": the average of the fold models ``-/+ q_c sd``, with
        ``sd**2 = max(total - (1 - 1/K) D, total / K)``, D the fold models' sample variance
        of their predictions at x (``mean_k (y - f_k)**2 = (y - f_bar)**2 + (1 - 1/K) D``, so
        this estimates the averaged model's error variance; docs/calibration.md): tighter, no
        finite-sample guarantee (it under-covers a little on the UCI sets). "auto" (the
        default): the one of the two whose coverage at 95 % is closer to 95 % on two halves
        of the training data (each half fits a clone with ``AUTO_INTERVAL_FOLDS`` = 5 folds,
        the other half scores it; a tie keeps CV+); CV+ below ``AUTO_INTERVAL_MIN_SAMPLES``
        samples, with ``groups`` or fit parameters, or with an explicit list of splits. The
        choice costs 0.6-1.2 fits of "cv+" on the UCI sets, where it brings the coverage of
        every set into 93-97 % (docs/uci_benchmark.md measures all three).
    components : {"auto", "data", "model"}, default="auto"
        Parts of the base's uncertainty used: every part it gives ("auto"), or only the data
        part (``b = 0``) or only the model part (``a = 0``), e.g. for ablations.
    fit_offset : bool, default=True
        Also fit a constant variance ``c >= 0``: ``total = c + a U_d + b tau^2``, with ``c``
        counted in the data part (a homoscedastic noise the base did not report). With
        ``a = b = 0`` the intervals are MAPIE's constant-width split-conformal ones, so
        adaptive widths are used only when the base's variances explain the errors.
    test_level : float in (0, 0.5) or None, default=0.05
        A part is kept only if it improves the likelihood significantly at this level
        (likelihood-ratio test, :func:`fit_risk_scales`); otherwise its scale is exactly 0
        and ``calibration_report_`` says so. ``None`` keeps the likelihood optimum.
    n_jobs : int or None, default=None
        Cross-fitting: the K base models fitted in parallel (joblib, threads preferred;
        ``joblib.parallel_config`` chooses another backend). ``None``: one at a time unless
        a ``parallel_config`` says otherwise. Results do not depend on it.
    random_state : int, RandomState instance or None, default=None
        Seeds the calibration split (``cv="split"``) and the fold shuffling (int ``cv``).
        The base estimator's own randomness is controlled by its parameters.

    Attributes
    ----------
    estimators_ : list of estimators
        The fitted base models: one for "split" and a ``FrozenEstimator``, K for cross-fitting.
    cv_ : "split", "frozen", int or splitter
        The ``cv`` used (``"auto"`` resolved for the number of training samples; "frozen" for
        a ``FrozenEstimator``).
    estimator_ : estimator
        ``estimators_[0]`` for "split" and "frozen" (absent with cross-fitting).
    uncertainty_method_ : {"predict_uncertainty", "return_std"}
    components_ : tuple of str
        The parts calibrated, a subset of ``("data", "model")``.
    data_scale_, model_scale_ : float
        The risk scales ``a`` and ``b`` (dimensionless, ``>= 0``; 0 for a part that is
        absent or dropped).
    variance_offset_ : float
        The constant ``c`` (target units squared; 0 when ``fit_offset=False`` or dropped).
    model_part_informative_ : bool
        Whether the model part was kept (``model_scale_ > 0``).
    calibration_indices_ : ndarray of int
        Rows of the training data used as calibration samples (all rows for "frozen" and
        cross-fitting).
    calibration_folds_ : ndarray of int of shape (n_calibration,)
        Which of ``estimators_`` scored each calibration sample.
    calibration_scores_ : ndarray of shape (n_calibration,)
        Normalised scores ``|y - y_hat| / sqrt(total)`` (dimensionless).
    variance_floor_ : float
        ``1e-12`` times the mean calibrated total; variances below it are raised to it when
        scoring and in the intervals (never in ``predict_uncertainty``).
    interval_ : {"cv+", "averaged", "split"}
        The interval rule in use ("split" for "split" and frozen models).
    interval_coverage_ : dict or None
        ``interval="auto"`` with a choice made: the two rules' coverage at 95 % on the inner
        halves; None otherwise.
    calibration_report_ : dict
        ``n_calibration``, ``components``, ``data_scale``, ``model_scale``,
        ``variance_offset``, ``model_part_informative``, ``nll`` (per-sample Gaussian NLL
        of the fit, nats), ``nll_without`` (per part, "offset" included: the NLL refitted
        without it), ``cv`` and ``message`` (a sentence for the user).
    n_features_in_ : int
    feature_names_in_ : ndarray of str
        Only when X has string column names.

    Notes
    -----
    The scales and the quantile are learned on the same calibration samples. Only the
    ratios ``a : b : c`` affect the intervals (the overall scale cancels between
    ``sqrt(total)`` and ``q``), so the calibration data "spend" one or two parameters on
    the shape of the interval. The split-conformal argument holds exactly when the shape is
    fixed in advance (a single part: ``fit_offset=False`` with ``components="data"`` or
    ``"model"``, or a one-part base) and approximately otherwise; the tests and
    ``benchmarks/calibration.py`` measure it. ``sample_weight`` is passed to the base's ``fit``; the
    calibration itself is unweighted (conformal validity needs exchangeable,
    equally weighted scores).

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.linear_model import BayesianRidge
    >>> from bayesrisk.calibration import CalibratedUncertaintyRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(400, 3)); y = X @ [1.0, 2.0, 0.0] + rng.normal(size=400)
    >>> cal = CalibratedUncertaintyRegressor(BayesianRidge(), cv="split", random_state=0).fit(X, y)
    >>> lo, hi = cal.predict_interval(X[:5], confidence_level=0.9)
    >>> lo.shape, bool(np.all(lo < hi))
    ((5,), True)
    >>> lo2, hi2 = cal.predict_interval(X[:5], confidence_level=[0.9, 0.95])
    >>> lo2.shape
    (5, 2)
    >>> res = cal.predict_uncertainty(X[:5])
    >>> std0 = cal.estimator_.predict(X[:5], return_std=True)[1]
    >>> bool(np.allclose(res.total, cal.variance_offset_ + cal.data_scale_ * std0 ** 2))
    True
    """

    def __init__(self, estimator=None, *, cv="auto", calibration_size=0.25, interval="auto", components="auto",
                 fit_offset=True, test_level=0.05, n_jobs=None, random_state=None):
        self.estimator = estimator
        self.cv = cv
        self.calibration_size = calibration_size
        self.interval = interval
        self.components = components
        self.fit_offset = fit_offset
        self.test_level = test_level
        self.n_jobs = n_jobs
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.input_tags.sparse = False
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        tags.non_deterministic = self.random_state is None
        return tags

    # ------------------------------------------------------------------ validation
    #: what ``estimator=None`` stands for (``estimator__*`` parameters work with it, GridSearchCV)
    _default_estimators = {"estimator": BayesRiskRegressor}
    _param_constraints = {
        "estimator": [None, _REGRESSORS],
        "components": [StrOptions(_COMPONENTS)],
        "fit_offset": ["boolean"],
        "test_level": [None, Interval("real", 0, 0.5, closed="neither")],
        "cv": [StrOptions(("auto", "split")), Interval("int"), _CV_SPLITS],
        "calibration_size": [Interval("real", 0, 1, closed="neither"), Interval("int")],
        "interval": [StrOptions(INTERVALS)],
        "n_jobs": N_JOBS,
        "random_state": RANDOM_STATE,
    }

    def _resolve_cv(self, n_samples):
        """``cv`` with "auto" resolved: "frozen" for a ``FrozenEstimator``, else
        ``AUTO_CV_FOLDS`` folds (at most one per sample) up to ``AUTO_CV_MAX_SAMPLES``
        samples, "split" above."""
        if is_frozen(self.estimator):
            if not (isinstance(self.cv, str) and self.cv == "auto"):
                raise ValueError(
                    f"the estimator is a FrozenEstimator (already fitted): all the data passed to fit "
                    f"calibrate it and nothing is split, so cv must be left at 'auto', got cv={self.cv!r}")
            return "frozen"
        if isinstance(self.cv, str) and self.cv == "auto":
            return min(AUTO_CV_FOLDS, n_samples) if n_samples <= AUTO_CV_MAX_SAMPLES else "split"
        return self.cv

    def _check_sizes(self, n_samples):
        """The checks of ``cv`` and ``calibration_size`` against the number of samples."""
        cv, cs = self._resolve_cv(n_samples), self.calibration_size
        if isinstance(cv, numbers.Integral):
            if cv < 2:
                raise ValueError(f"cv must be >= 2 folds for cross-fitting, got {cv}")
            if cv > n_samples:
                raise ValueError(f"cv={cv} folds but only {n_samples} samples")
        if not (isinstance(cv, str) and cv == "split"):
            return
        if isinstance(cs, numbers.Integral):
            if not 2 <= cs <= n_samples - 1:
                raise ValueError(
                    f"calibration_size={cs} samples: needs 2 <= calibration_size < "
                    f"n_samples = {n_samples}")
            return
        n_cal = int(np.ceil(cs * n_samples))
        if n_cal < 2 or n_samples - n_cal < 1:
            raise ValueError(
                f"calibration_size={cs} of {n_samples} samples leaves {n_cal} "
                f"calibration and {n_samples - n_cal} training samples; needs >= 2 "
                "and >= 1")

    # ------------------------------------------------------------------ fit
    @staticmethod
    def _route_sample_weight(base, fit_params, sample_weight):
        """``fit_params`` with ``sample_weight`` where the base's ``fit`` takes it (the last
        step of a Pipeline), or a ``TypeError``."""
        if sample_weight is None:
            return fit_params
        if isinstance(base, Pipeline):
            key = f"{base.steps[-1][0]}__sample_weight"
        elif _fit_accepts_sample_weight(base):
            key = "sample_weight"
        else:
            raise TypeError(f"{type(base).__name__}.fit does not accept sample_weight")
        return {**fit_params, key: sample_weight}

    def _select(self, parts):
        if self.components == "auto":
            return parts
        if self.components not in parts:
            raise ValueError(
                f"components={self.components!r} but the base estimator gives only "
                f"{sorted(parts)} (a return_std base gives its std**2 as 'data')")
        return {self.components: parts[self.components]}

    def fit(self, X, y, sample_weight=None, groups=None, **fit_params):
        """Fit the base model(s), the risk scales and the conformal scores.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features) or DataFrame
            A DataFrame reaches the base estimator untouched (columns by name).
        y : array-like of shape (n_samples,)
            Targets (target units).
        sample_weight : array-like of shape (n_samples,) or None
            Non-negative; passed to the base's ``fit`` (to the last step of a Pipeline);
            the calibration is unweighted.
        groups : array-like of shape (n_samples,) or None
            Group labels for a group-aware ``cv`` splitter (``GroupKFold``, ...), passed to
            its ``split``; refused with the other ``cv`` values, which would ignore them.
        **fit_params : dict
            Other arguments of the base's ``fit`` (arrays of one value per sample subset to
            the rows each base model is fitted on).

        Returns
        -------
        self : CalibratedUncertaintyRegressor
        """
        validate_params(self)
        X, y = check_meta_input(self, X, y, reset=True)
        n = len(y)
        if n < 3:
            raise ValueError(f"CalibratedUncertaintyRegressor needs at least 3 samples, got {n} sample(s)")
        self._check_sizes(n)
        if isinstance(self.cv, Iterator):
            raise ValueError(
                "cv is an iterator (a generator), which one fit uses up and clone() cannot copy: pass a "
                "list of (train, test) pairs, e.g. list(KFold(5).split(X)), or the splitter itself")
        if groups is not None and isinstance(self.cv, str):
            raise ValueError(f"groups are used by a group-aware cv splitter only; cv={self.cv!r} would "
                             "ignore them (pass e.g. cv=GroupKFold(5))")
        cv = self.cv_ = self._resolve_cv(n)
        if sample_weight is not None:
            sample_weight = _check_sample_weight(sample_weight, X, ensure_non_negative=True)
        base = BayesRiskRegressor() if self.estimator is None else self.estimator
        self.uncertainty_method_ = _uncertainty_method(base)
        rs = check_random_state(self.random_state)
        if isinstance(cv, str) and cv == "frozen":
            fitted_rows, cal, folds, mean, parts = self._fit_frozen(base, X, sample_weight, fit_params)
        else:
            fit_params = self._route_sample_weight(base, fit_params, sample_weight)
            if isinstance(cv, str):
                fitted_rows, cal, folds, mean, parts = self._fit_split(base, X, y, fit_params, rs)
            else:
                fitted_rows, cal, folds, mean, parts = self._fit_cross(base, X, y, cv, groups, fit_params, rs)
        parts = self._select(parts)
        self.components_ = tuple(p for p in _PARTS if p in parts)
        self.calibration_indices_ = cal
        self.calibration_folds_ = folds
        extra = self._scale_fit_extra(base, X, y, fitted_rows, fit_params, rs)
        self._calibrate(y[cal] - mean, parts, extra)
        self.interval_, self.interval_coverage_ = self._choose_interval(X, y, sample_weight, groups, fit_params, rs)
        return self

    def _choose_interval(self, X, y, sample_weight, groups, fit_params, rs):
        """``(interval_, interval_coverage_)``: the rule of ``interval``, with "auto" decided on
        two halves of the training data (class doc)."""
        if len(self.estimators_) == 1:
            return "split", None
        if self.interval != "auto":
            return self.interval, None
        explicit_splits = not isinstance(self.cv, (str, numbers.Integral)) and not hasattr(self.cv, "split")
        if len(y) < AUTO_INTERVAL_MIN_SAMPLES or groups is not None or fit_params or explicit_splits:
            return "cv+", None
        perm = rs.permutation(len(y))
        halves = (perm[: len(y) // 2], perm[len(y) // 2:])
        # a splitter is kept; an int or "auto" (a str, which has a .split method too) gives the inner folds
        splitter = not isinstance(self.cv, str) and hasattr(self.cv, "split")
        folds = self.cv if splitter else min(AUTO_INTERVAL_FOLDS, len(self.estimators_))
        inner = clone(self).set_params(interval="cv+", cv=folds)
        hits = {"cv+": [], "averaged": []}
        for fit_rows, score_rows in (halves, halves[::-1]):
            weight = None if sample_weight is None else sample_weight[fit_rows]
            est = clone(inner).fit(_safe_indexing(X, fit_rows), y[fit_rows], sample_weight=weight)
            X_score = _safe_indexing(X, score_rows)
            for rule in hits:
                lo, hi = est._interval(X_score, [AUTO_INTERVAL_LEVEL], rule)
                hits[rule].append((lo[:, 0] <= y[score_rows]) & (y[score_rows] <= hi[:, 0]))
        coverage = {rule: float(np.mean(np.concatenate(v))) for rule, v in hits.items()}
        # the closer to nominal; a tie keeps CV+ (its guarantee)
        return min(coverage, key=lambda rule: abs(coverage[rule] - AUTO_INTERVAL_LEVEL)), coverage

    def _predict_parts(self):
        """``predict`` of :func:`~bayesrisk._crossfit.fit_out_of_fold`: the base's mean and parts."""
        return partial(_base_parts, method=self.uncertainty_method_)

    def _fit_frozen(self, base, X, sample_weight, fit_params):
        """A ``FrozenEstimator``: the fitted model scores all rows. Returns ``(fitted_rows,
        calibration rows, their fold, mean, parts)`` as the other modes (no fitted rows)."""
        check_is_fitted(base)
        if sample_weight is not None or fit_params:
            raise ValueError(
                "a FrozenEstimator fits nothing: sample_weight and fit parameters cannot be "
                "used (the calibration is unweighted)")
        self.estimators_ = [base]
        self.estimator_ = base
        cal = np.arange(len(X))
        mean, parts = _base_parts(base, X, self.uncertainty_method_)
        return None, cal, np.zeros(len(cal), dtype=np.int64), mean, parts

    def _fit_split(self, base, X, y, fit_params, rs):
        """``cv="split"``: a clone fitted on a random ``1 - calibration_size`` part (the fitted
        rows), the rest scored by it."""
        train, cal = train_test_split(np.arange(len(y)), test_size=self.calibration_size, random_state=rs)
        self.estimators_, ((mean, parts),) = fit_out_of_fold(
            base, X, y, [(train, cal)], predict=self._predict_parts(), fit_params=fit_params, n_jobs=1)
        self.estimator_ = self.estimators_[0]
        return train, cal, np.zeros(len(cal), dtype=np.int64), mean, parts

    def _fit_cross(self, base, X, y, cv, groups, fit_params, rs):
        """Cross-fitting (an int or splitter ``cv``, CV+): a clone per fold, each row scored by
        the clone whose test fold holds it (calibration rows in fold order)."""
        splits = check_cv_splits(cv, X, y, groups, random_state=rs)
        self.estimators_, outputs = fit_out_of_fold(
            base, X, y, splits, predict=self._predict_parts(), fit_params=fit_params, n_jobs=self.n_jobs)
        cal = np.concatenate([test for _, test in splits])
        folds = np.concatenate([np.full(len(test), k) for k, (_, test) in enumerate(splits)])
        mean = np.concatenate([m for m, _ in outputs])
        names = [p for p in _PARTS if all(p in prt for _, prt in outputs)]
        parts = {p: np.concatenate([prt[p] for _, prt in outputs]) for p in names}
        return np.arange(len(y)), cal, folds, mean, parts

    def _scale_fit_extra(self, base, X, y, fitted_rows, fit_params, rs):
        """Samples that join the calibration samples in the fit of the risk scales only (not
        in the conformal scores): ``(errors (m,), {part: (m,)})``, or ``None`` (none here;
        :class:`bayesrisk.experimental.ShiftHoldoutCalibratedRegressor` adds out-of-region
        predictions of the ``fitted_rows``)."""

    def _design(self, parts, m):
        """The columns of :func:`fit_risk_scales`: the parts calibrated, then the offset's ones."""
        return np.column_stack([parts[p] for p in self.components_] + [np.ones(m)] * self.fit_offset)

    def _calibrate(self, err, parts, extra):
        """Risk scales from the calibration errors ``err`` (and the ``extra`` samples), the
        variance floor, the normalised scores and the report."""
        names = self.components_ + (("offset",) if self.fit_offset else ())
        P = self._design(parts, len(err))
        P_fit, e2_fit = P, err**2
        if extra is not None:
            e_extra, p_extra = extra
            P_fit = np.vstack([P, self._design(p_extra, len(e_extra))])
            e2_fit = np.concatenate([e2_fit, e_extra**2])
        scales, info = fit_risk_scales(P_fit, e2_fit, test_level=self.test_level)
        by_name = dict(zip(names, scales))
        self.data_scale_ = float(by_name.get("data", 0.0))
        self.model_scale_ = float(by_name.get("model", 0.0))
        self.variance_offset_ = float(by_name.get("offset", 0.0))
        info["nll_without"] = dict(zip(names, info["nll_without"]))
        self.model_part_informative_ = bool(self.model_scale_ > 0)
        total = P @ scales
        self.variance_floor_ = float(max(_REL_FLOOR * np.mean(total), np.finfo(float).tiny))
        self.calibration_scores_ = np.abs(err) / np.sqrt(np.maximum(total, self.variance_floor_))
        self._sorted_scores = np.sort(self.calibration_scores_)
        self.calibration_report_ = self._report(info)

    def _report(self, info):
        if "model" not in self.components_:
            msg = ("the base gives no model part" if self.components == "auto"
                   else "the model part was excluded (components='data')")
        elif self.model_part_informative_:
            msg = "the model part improved the fit of the squared errors and was kept"
        else:
            msg = ("b = 0: the model part carried no information on this calibration data "
                   "(no significant likelihood gain)")
        return {
            "n_calibration": int(self.calibration_scores_.size),
            "cv": self.cv_ if isinstance(self.cv_, (str, numbers.Integral)) else type(self.cv_).__name__,
            "components": self.components_,
            "data_scale": self.data_scale_,
            "model_scale": self.model_scale_,
            "variance_offset": self.variance_offset_,
            "model_part_informative": self.model_part_informative_,
            "nll": info["nll"],
            "nll_without": info["nll_without"],
            "message": msg,
        }

    # ------------------------------------------------------------------ predict
    def _fold_outputs(self, X):
        """Per fitted model: mean and calibrated data / model variances, each (K, n)."""
        means, datas, models = [], [], []
        has_data = "data" in self.components_ or self.variance_offset_ > 0
        for est in self.estimators_:
            m, parts = _base_parts(est, X, self.uncertainty_method_)
            means.append(m)
            data = self.data_scale_ * parts["data"] if "data" in self.components_ else 0.0
            datas.append(data + self.variance_offset_ + np.zeros(len(m)) if has_data else None)
            models.append(self.model_scale_ * parts["model"] if "model" in self.components_ else None)
        stack = (lambda v: None if v[0] is None else np.stack(v))
        return np.stack(means), stack(datas), stack(models)

    def _validated(self, X):
        check_is_fitted(self)
        return check_meta_input(self, X, reset=False)

    def predict_uncertainty(self, X):
        """Prediction with the calibrated data and model variances.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        UncertaintyDecomposition
            ``mean`` (n_samples,) target units; ``data = c + a U_d`` and
            ``model = b tau^2``, (n_samples,) target units squared (``None`` for a part the
            base does not give or ``components`` excludes, unless ``c > 0``); ``total``
            their sum. With cross-fitting: the
            averages over the K fold models.
        """
        X = self._validated(X)
        means, datas, models = self._fold_outputs(X)
        avg = (lambda v: None if v is None else v.mean(axis=0))
        return UncertaintyDecomposition(mean=means.mean(axis=0), data=avg(datas), model=avg(models))

    def predict(self, X, return_std=False):
        """Point prediction (and the calibrated std ``sqrt(total)``).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        return_std : bool, default=False

        Returns
        -------
        y_pred : ndarray of shape (n_samples,), target units
        y_std : ndarray of shape (n_samples,), only if ``return_std``; ``sqrt(a U_d + b tau^2)``
        """
        res = self.predict_uncertainty(X)
        if return_std:
            return res.mean, res.std
        return res.mean

    def predict_interval(self, X, confidence_level=0.95):
        """Conformal prediction intervals.

        Split / frozen: ``y_hat -+ q_c sqrt(total)`` with ``q_c`` the ``ceil((n + 1) c)``-th
        smallest calibration score. Cross-fitting: CV+ bounds, the ``ceil((n + 1) c)``-th
        largest of ``y_hat_{-k(i)}(x) - s_i sd_{-k(i)}(x)`` and smallest of
        ``y_hat_{-k(i)}(x) + s_i sd_{-k(i)}(x)`` over the calibration samples ``i``
        (``k(i)`` the fold of ``i``). At low levels (below about 0.5) those two CV+ bounds
        can cross, where the CV+ set is empty: the interval is then the point midway
        between them (``lower == upper``), never ``lower > upper``. When ``n`` is too small
        for the level (``ceil((n + 1) c) > n``) the bounds are infinite and an
        :class:`InfiniteIntervalWarning` is issued.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        confidence_level : float or list of floats in (0, 1), default=0.95

        Returns
        -------
        lower, upper : ndarrays of shape (n_samples,) for one level (float or numpy scalar),
            (n_samples, n_levels) for a list of levels (column ``j`` for level ``j``; the
            library's layout, docs/api.md); target units.
        """
        levels = check_confidence_level(confidence_level)
        single = np.ndim(levels) == 0
        X = self._validated(X)
        lo, hi = self._interval(X, np.atleast_1d(levels), getattr(self, "interval_", "cv+"))
        if single:
            return lo[:, 0], hi[:, 0]
        return lo, hi

    def _interval(self, X, levels, rule):
        """(n, n_levels) lower and upper bounds of validated ``X`` by ``rule`` ("cv+" or
        "averaged"; a one-model fit has its one rule)."""
        n_cal = self._sorted_scores.size
        ranks = [conformal_rank(n_cal, c) for c in levels]
        for c, k in zip(levels, ranks):
            if k > n_cal:
                _warn_infinite(n_cal, c)
        quantiles = [self._sorted_scores[k - 1] if k <= n_cal else np.inf for k in ranks]
        means, datas, models = self._fold_outputs(X)
        total = sum(v for v in (datas, models) if v is not None)
        out = np.empty((means.shape[1], 2, len(ranks)))
        if len(self.estimators_) == 1 or rule == "averaged":
            if len(self.estimators_) == 1:
                center, var = means[0], total[0]
            else:  # the averaged model's error variance (class doc)
                k_models = len(means)
                center, total = means.mean(axis=0), total.mean(axis=0)
                var = np.maximum(total - (1 - 1 / k_models) * means.var(axis=0, ddof=1), total / k_models)
            sd = np.sqrt(np.maximum(var, self.variance_floor_))
            for j, q in enumerate(quantiles):
                out[:, 0, j] = center - q * sd
                out[:, 1, j] = center + q * sd
        else:
            self._cv_plus(means, np.sqrt(np.maximum(total, self.variance_floor_)), ranks, out)
            crossed = out[:, 0] > out[:, 1]  # an empty CV+ set (low levels): its midpoint
            mid = 0.5 * (out[:, 0] + out[:, 1])
            out[:, 0][crossed] = out[:, 1][crossed] = mid[crossed]
        return out[:, 0], out[:, 1]

    def _cv_plus(self, means, sd, ranks, out):
        s = self.calibration_scores_[:, None]
        f = self.calibration_folds_
        block = max(1, _CVPLUS_BLOCK // max(1, s.size))
        for lo in range(0, means.shape[1], block):
            sl = slice(lo, lo + block)
            mu, half = means[f, sl], s * sd[f, sl]  # (n_cal, block)
            upper, neg_lower = mu + half, -(mu - half)
            for j, k in enumerate(ranks):
                out[sl, 1, j] = _kth_smallest(upper, k)
                out[sl, 0, j] = -_kth_smallest(neg_lower, k)

