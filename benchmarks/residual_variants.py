"""Variant search for the tabular model part (issue 26): which model part makes the calibrated
intervals cover outside the training range?

A prototype of ``BayesRiskRegressor(nuq_target="residual")`` whose pieces can be switched off:
NUQ on the targets (the library default, model part tau^2) or on the forest's out-of-fold
residuals with the model part ``b^2 + tau_r^2``, ``b^2`` alone or ``tau_r^2`` alone; the data
part from the residuals' or the targets' NUQ; NUQ's prior count, "knn" ratio and neighbour
count; the neighbours chosen by the held-out squared error of ``b`` (what the library does);
and the calibration (split, no LR test, the experimental ``shift_holdout``, CV+). Everything else is
``benchmarks/calibration.py``'s ``ours split`` (same problems, seeds, forest, split and
calibration rows), so the "target" row reproduces its numbers. The library's own rows are in
``calibration.py`` (``ours split, residual`` / ``ours CV+, residual``).

Run (one problem, seeds, a named set of variants; full size unless ``--quick``)::

    OMP_NUM_THREADS=1 nice -n 19 python3 benchmarks/residual_variants.py extrapolation --set parts
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import calibration as bench  # noqa: E402
from sklearn.base import BaseEstimator, RegressorMixin, clone  # noqa: E402
from sklearn.model_selection import KFold, cross_val_predict  # noqa: E402
from sklearn.pipeline import make_pipeline  # noqa: E402
from sklearn.preprocessing import StandardScaler  # noqa: E402

import bayesrisk.nuq as nuq_module  # noqa: E402
from bayesrisk.calibration import CalibratedUncertaintyRegressor  # noqa: E402
from bayesrisk.decomposition import UncertaintyDecomposition  # noqa: E402
from bayesrisk.experimental import ShiftHoldoutCalibratedRegressor  # noqa: E402
from bayesrisk.metrics import coverage_score, nll_score  # noqa: E402
from bayesrisk.nuq import NUQKernelRegressor  # noqa: E402


class Variant(RegressorMixin, BaseEstimator):
    """The forest plus one model part. ``part``: "target" (NUQ on y, tau^2), "residual"
    (b^2 + tau_r^2), "bias" (b^2), "tau" (tau_r^2); ``data``: "y" or "r" (whose NUQ's local
    variance is the data part); ``k``: NUQ neighbours on the residuals, or "mse" to choose
    among 20/50/100/200 by held-out squared error of b; ``ratio``: the "knn" rule's ratio."""

    def __init__(self, estimator=None, *, part="target", data="r", prior_count=1e-3, ratio=0.03, k=20):
        self.estimator = estimator
        self.part = part
        self.data = data
        self.prior_count = prior_count
        self.ratio = ratio
        self.k = k

    def _nuq(self, k):
        return NUQKernelRegressor(prior_count=self.prior_count, n_neighbors=k)

    def fit(self, X, y):
        self.reg_ = clone(self.estimator).fit(X, y)
        self.nuq_y_ = NUQKernelRegressor(prior_count=self.prior_count).fit(X, y)
        if self.part != "target":
            r = cross_val_predict(clone(self.estimator), X, y, cv=KFold(5, shuffle=True, random_state=0)) - y
            k = self.k
            if k == "mse":
                folds = list(KFold(5, shuffle=True, random_state=1).split(X))
                err = {kk: sum(np.sum((r[b] - self._nuq(kk).fit(X[a], r[a]).predict(X[b])) ** 2) for a, b in folds)
                       for kk in (20, 50, 100, 200)}
                k = min(err, key=err.get)
            old, nuq_module.KNN_RULE_RATIO = nuq_module.KNN_RULE_RATIO, self.ratio
            try:
                self.nuq_r_ = self._nuq(k).fit(X, r)
            finally:
                nuq_module.KNN_RULE_RATIO = old
        return self

    def predict(self, X):
        return self.reg_.predict(X)

    def predict_uncertainty(self, X):
        mean, ry = self.reg_.predict(X), self.nuq_y_.predict_uncertainty(X)
        if self.part == "target":
            return UncertaintyDecomposition(mean=mean, data=ry.data, model=ry.model)
        rr = self.nuq_r_.predict_uncertainty(X)
        model = {"residual": rr.mean ** 2 + rr.model, "bias": rr.mean ** 2, "tau": rr.model}[self.part]
        return UncertaintyDecomposition(mean=mean, data=ry.data if self.data == "y" else rr.data, model=model)


SETS = {
    "parts": {
        "NUQ on targets (default)": dict(part="target"),
        "residual, b^2 + tau^2": dict(part="residual"),
        "residual, data part from the targets' NUQ": dict(part="residual", data="y"),
        "residual, b^2 only": dict(part="bias"),
        "residual, tau^2 only": dict(part="tau"),
    },
    "nuq": {
        "residual, prior_count 1e-2": dict(part="residual", prior_count=1e-2),
        "residual, prior_count 1e-1": dict(part="residual", prior_count=1e-1),
        "residual, knn ratio 1 %": dict(part="residual", ratio=0.01),
        "residual, knn ratio 0.3 %": dict(part="residual", ratio=0.003),
        "residual, k = 50": dict(part="residual", k=50),
        "residual, k = 100": dict(part="residual", k=100),
        "residual, k = 200": dict(part="residual", k=200),
        "residual, k by held-out error": dict(part="residual", k="mse"),
    },
    "calibration": {
        "targets, no LR test": dict(part="target", cal=dict(test_level=None)),
        "residual, no LR test": dict(part="residual", cal=dict(test_level=None)),
        "residual, shift_holdout=5": dict(part="residual", cal=dict(shift_holdout=5)),
        "targets, CV+": dict(part="target", cal=dict(cv=5)),
        "residual, CV+": dict(part="residual", cal=dict(cv=5)),
    },
}


def run(problem, seed, variants, quick):
    X, y, _, train, tests = bench.problem_split(problem, seed, quick)
    rows = []
    for name, kw in variants.items():
        kw = dict(kw)
        cal = dict(cv="split", calibration_size=0.25, **kw.pop("cal", {}))
        base = make_pipeline(StandardScaler(), Variant(bench.make_forest(seed, quick), **kw))
        kind = ShiftHoldoutCalibratedRegressor if "shift_holdout" in cal else CalibratedUncertaintyRegressor
        est = kind(base, random_state=seed, **cal).fit(X[train], y[train])
        row = dict(variant=name, seed=seed, b_kept=est.model_scale_ > 0)
        for domain, idx in tests.items():
            lo, hi = est.predict_interval(X[idx], confidence_level=[0.9, 0.95])
            mean, sd = est.predict(X[idx], return_std=True)
            for j, level in enumerate((90, 95)):
                row[f"{domain} {level}"] = 100 * coverage_score(y[idx], lo[:, j], hi[:, j])
            row[f"{domain} NLL"] = nll_score(y[idx], mean, sd)
        rows.append(row)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("problem")
    p.add_argument("--set", default="parts", choices=sorted(SETS))
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore")
    rows, t0 = [], time.time()
    for seed in range(args.seeds):
        rows += run(args.problem, seed, SETS[args.set], args.quick)
    keys = [k for k in rows[0] if k not in ("variant", "seed", "b_kept")]
    print(f"`python3 benchmarks/residual_variants.py {' '.join(argv if argv is not None else sys.argv[1:])}`: "
          f"{args.seeds} seeds, mean coverage % and NLL, "
          f"{time.time() - t0:.0f} s\n")
    print("| variant | " + " | ".join(keys) + " | b kept |\n|" + "---|" * (len(keys) + 2))
    for name in SETS[args.set]:
        g = [r for r in rows if r["variant"] == name]
        print(f"| {name} | " + " | ".join(f"{np.mean([r[k] for r in g]):.{3 if 'NLL' in k else 1}f}" for k in keys)
              + f" | {sum(r['b_kept'] for r in g)}/{len(g)} |")


if __name__ == "__main__":
    main()
