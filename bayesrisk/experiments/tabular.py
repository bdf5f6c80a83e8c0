"""Non-stereo tables: ODR + NUQ against standard uncertainty regressors, and the bins ablation.

Problems (seeded): ``diabetes`` (scikit-learn's load_diabetes, random 70/30 split),
``heteroscedastic`` (y = sin(3x) + x/2 + (0.05 + 0.3|x|) eps, x ~ U(-2, 2)) and ``ood`` (the
same law trained on x in [-2, 1] and tested on [-2, 2], so a third of the test set lies outside
the training range).
"""
from __future__ import annotations

import time

import numpy as np
from sklearn.preprocessing import StandardScaler

from ..decomposition import UncertaintyDecomposition, gaussian_interval
from ..metrics import ause_score, coverage_score, mean_interval_width

__all__ = ["make_problem", "tabular_table", "bins_table", "TABULAR_COLUMNS", "PROBLEMS"]

PROBLEMS = ("diabetes", "heteroscedastic", "ood")

TABULAR_COLUMNS = (
    ("problem", "problem", "{}"),
    ("mae", "MAE", "{:.3f}"),
    ("ause_total", "AUSE total", "{:.4f}"),
    ("ause_model", "AUSE model", "{:.4f}"),
    ("coverage", "coverage 95 (%)", "{:.1f}"),
    ("width", "mean width", "{:.3f}"),
    ("mean_data", "mean data", "{:.4f}"),
    ("mean_model", "mean model", "{:.4f}"),
    ("ood_model_ratio", "model OOD/ID", "{:.2f}"),
    ("fit_seconds", "fit (s)", "{:.2f}"),
    ("predict_seconds", "predict (s)", "{:.3f}"),
)


def make_problem(name, n=600, seed=0):
    """``(X_train, y_train, X_test, y_test, is_ood_test)``; features standardised on the train set."""
    rng = np.random.default_rng([seed, PROBLEMS.index(name)])
    if name == "diabetes":
        from sklearn.datasets import load_diabetes

        X, y = load_diabetes(return_X_y=True)
        y = (y - y.mean()) / y.std()
        perm = rng.permutation(len(y))
        cut = int(0.7 * len(y))
        tr, te = perm[:cut], perm[cut:]
        Xtr, ytr, Xte, yte, ood = X[tr], y[tr], X[te], y[te], np.zeros(len(te), bool)
    else:
        def draw(m, low, high):
            x = rng.uniform(low, high, size=(m, 1))
            y = np.sin(3 * x[:, 0]) + 0.5 * x[:, 0] + (0.05 + 0.3 * np.abs(x[:, 0])) * rng.standard_normal(m)
            return x, y

        high = 1.0 if name == "ood" else 2.0
        Xtr, ytr = draw(n, -2.0, high)
        Xte, yte = draw(max(n // 2, 30), -2.0, 2.0)
        ood = Xte[:, 0] > high
    scaler = StandardScaler().fit(Xtr)
    return scaler.transform(Xtr), ytr, scaler.transform(Xte), yte, ood


def _methods(prof):
    """(name, factory) pairs; each factory returns an object with fit and predict_uncertainty."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from ..baselines import BootstrapRegressor, MCDropoutRegressor
    from ..meta import BayesRiskRegressor
    from ..nuq import NUQKernelRegressor
    from ..ordinal import OrdinalDistributionRegressor

    seed, epochs = prof.seed, prof.tabular_epochs

    def odr(**kw):
        return OrdinalDistributionRegressor(n_bins=32, max_epochs=epochs, hidden_layer_sizes=(64, 64),
                                            random_state=seed, **kw)

    methods = [
        ("ODR + NUQ (ours, BayesRiskRegressor)",
         lambda: BayesRiskRegressor(odr(), nuq=NUQKernelRegressor(bandwidth="scott", n_neighbors=50))),
        ("ODR + wild bootstrap (M=%d)" % prof.n_members,
         lambda: BootstrapRegressor(odr(), n_estimators=prof.n_members, kind="wild", random_state=seed)),
        ("ODR + MC dropout (p=0.2, T=%d)" % max(prof.mc_samples, 2),
         lambda: MCDropoutRegressor(odr(dropout=0.2), n_samples=max(prof.mc_samples, 2), random_state=seed)),
        ("GaussianProcessRegressor (RBF + White)",
         lambda: _GPR(GaussianProcessRegressor(ConstantKernel() * RBF() + WhiteKernel(), normalize_y=True,
                                               random_state=seed))),
    ]
    try:
        import ngboost  # noqa: F401

        methods.append(("NGBoost (Normal)", lambda: _NGBoost(seed, 100 if not prof.quick else 20)))
    except ImportError:
        pass
    try:
        import mapie  # noqa: F401

        methods.append(("MAPIE split conformal (ODR mean)", lambda: _SplitConformal(odr(), seed)))
    except ImportError:
        pass
    return methods


class _GPR:
    """GPR: data = fitted WhiteKernel noise level, model = latent posterior variance."""

    def __init__(self, gpr):
        self.gpr = gpr

    def fit(self, X, y):
        self.gpr.fit(X, y)
        self.noise_ = float(self.gpr.kernel_.k2.noise_level) * float(self.gpr._y_train_std) ** 2
        return self

    def predict_uncertainty(self, X):
        mean, std = self.gpr.predict(X, return_std=True)
        model = np.clip(std**2 - self.noise_, 0, None)
        return UncertaintyDecomposition(mean=mean, data=np.full_like(mean, self.noise_), model=model)


class _NGBoost:
    """NGBoost with a Normal law: data = its variance; no model part."""

    def __init__(self, seed, n_estimators):
        self.seed, self.n_estimators = seed, n_estimators

    def fit(self, X, y):
        from ngboost import NGBRegressor

        self.model_ = NGBRegressor(n_estimators=self.n_estimators, verbose=False, random_state=self.seed).fit(X, y)
        return self

    def predict_uncertainty(self, X):
        params = self.model_.pred_dist(X).params
        return UncertaintyDecomposition(mean=params["loc"], data=params["scale"] ** 2, model=None)


class _SplitConformal:
    """MAPIE split conformal around an ODR mean: an interval of constant width, no ranking."""

    def __init__(self, estimator, seed):
        self.estimator, self.seed = estimator, seed

    def fit(self, X, y):
        from mapie.regression import SplitConformalRegressor
        from sklearn.model_selection import train_test_split

        Xf, Xc, yf, yc = train_test_split(X, y, test_size=0.3, random_state=self.seed)
        self.mapie_ = SplitConformalRegressor(self.estimator, confidence_level=0.95, prefit=False)
        self.mapie_.fit(Xf, yf)
        self.mapie_.conformalize(Xc, yc)
        return self

    def predict_interval(self, X):
        mean, intervals = self.mapie_.predict_interval(X)
        return mean, intervals[:, 0, 0], intervals[:, 1, 0]


def _evaluate(method, Xte, yte, ood):
    t0 = time.perf_counter()
    row = {}
    if hasattr(method, "predict_uncertainty"):
        res = method.predict_uncertainty(Xte)
        t = time.perf_counter() - t0
        mean, total = np.asarray(res.mean, float), np.asarray(res.total, float)
        lo, hi = gaussian_interval(mean, np.sqrt(total), 0.95)
        row["ause_total"] = ause_score(yte, mean, total)
        row["mean_data"] = float(np.mean(res.data)) if res.data is not None else float("nan")
        if res.model is not None:
            model = np.asarray(res.model, float)
            row["ause_model"] = ause_score(yte, mean, model)
            row["mean_model"] = float(np.mean(model))
            if ood.any() and (~ood).any():
                row["ood_model_ratio"] = float(np.mean(model[ood]) / max(np.mean(model[~ood]), 1e-300))
    else:
        mean, lo, hi = method.predict_interval(Xte)
        t = time.perf_counter() - t0
    row.update(mae=float(np.mean(np.abs(mean - yte))), coverage=coverage_score(yte, lo, hi),
               width=mean_interval_width(lo, hi), predict_seconds=t)
    return row


def tabular_table(prof):
    rows = []
    methods = _methods(prof)
    for problem in PROBLEMS:
        Xtr, ytr, Xte, yte, ood = make_problem(problem, prof.tabular_samples, prof.seed)
        for name, factory in methods:
            method = factory()
            t0 = time.perf_counter()
            method.fit(Xtr, ytr)
            fit_s = time.perf_counter() - t0
            rows.append(dict(_evaluate(method, Xte, yte, ood), name=name, problem=problem, fit_seconds=fit_s))
    notes = ["Intervals: Gaussian mean ± 1.96·√(data + model) for the decomposing methods, MAPIE's conformal "
             "interval (target level 95 %) for split conformal, which gives no per-sample ranking (no AUSE).",
             "GPR: data = fitted WhiteKernel noise (constant), model = latent posterior variance; NGBoost: data only.",
             "'model OOD/ID' = mean model variance on test points outside the training range over inside (ood only).",
             "Targets of diabetes standardised; AUSE normalised by MAE, 100 steps."]
    return rows, notes


BINS_COLUMNS = (
    ("problem", "problem", "{}"),
    ("n_bins", "K", "{:d}"),
    ("spacing", "spacing", "{}"),
    ("mae", "MAE", "{:.3f}"),
    ("ause_total", "AUSE total", "{:.4f}"),
    ("ause_model", "AUSE model", "{:.4f}"),
    ("coverage", "coverage 95 (%)", "{:.1f}"),
    ("width", "mean width", "{:.3f}"),
    ("fit_seconds", "fit (s)", "{:.2f}"),
)


def bins_table(prof):
    """ODR + NUQ with K in {8, 16, 32, 64} uniform / log bins on the tabular problems."""
    from ..meta import BayesRiskRegressor
    from ..nuq import NUQKernelRegressor
    from ..ordinal import OrdinalDistributionRegressor

    ks = (8, 32) if prof.quick else (8, 16, 32, 64)
    rows = []
    for problem in ("heteroscedastic", "diabetes"):
        Xtr, ytr, Xte, yte, ood = make_problem(problem, prof.tabular_samples, prof.seed)
        for spacing in ("uniform", "log"):
            for k in ks:
                odr = OrdinalDistributionRegressor(n_bins=k, spacing=spacing, max_epochs=prof.tabular_epochs,
                                                   random_state=prof.seed)
                est = BayesRiskRegressor(odr, nuq=NUQKernelRegressor(bandwidth="scott", n_neighbors=50))
                t0 = time.perf_counter()
                est.fit(Xtr, ytr)
                fit_s = time.perf_counter() - t0
                rows.append(dict(_evaluate(est, Xte, yte, ood), name=f"ODR + NUQ, K={k}, {spacing}",
                                 problem=problem, n_bins=k, spacing=spacing, fit_seconds=fit_s))
    notes = ["The same ablation as the stereo 'bins' table on the ordinal regressor of the tabular problems "
             "(log bins with the default offset 1 − min y)."]
    return rows, notes
