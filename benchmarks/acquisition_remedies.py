"""Why tau^2 acquisition loses to random on friedman1, and the remedies tried (issue 14).

docs/uncertainty_tools.md section 3 reports these numbers. Same problems, splits, base model
and loop as ``uncertainty_tools_tabular.py --only acquisition`` (20 labels, 8 batches of 10,
5 seeds); every strategy below is a ranking of the pool by a fitted
``BayesRiskRegressor(RandomForestRegressor, nuq=NUQKernelRegressor(n_neighbors=50))``:

- ``random``, ``tau2 diverse``: the library's ``by="random"`` and ``by="model", batch="diverse"``.
- ``tau2 diverse, f=3`` / ``f=40``: other ``diversity_factor`` values (40 ~ k-means on the whole pool).
- ``tau2 diverse, NUQ metric``: the k-means of ``batch="diverse"`` in NUQ's bandwidth-scaled
  features instead of the standardised inputs.
- ``tau2 diverse, relevant 5 (oracle)``: friedman1 only; NUQ and the k-means on the 5 features
  friedman1's target depends on (an upper bound for any feature weighting).
- ``tau2 diverse, sqrt(importance) metric`` / ``permutation-importance metric``: NUQ's bandwidth
  of feature j divided by a relevance weight w_j (the forest's ``feature_importances_``, square
  root, or ``sklearn.inspection.permutation_importance`` on the labelled set; scaled to max 1,
  floored at 1e-3), k-means in that metric.
- ``tau2 x pool density (diverse)``: tau^2 times the pool's kernel mass at the candidate (NUQ's
  kernel and bandwidth; information density, Settles & Craven 2008), diverse batches as above.
- ``tree variance (diverse)``: a different statistic, the variance of the forest's trees
  (query by committee) instead of tau^2.
- ``variance reduction``: greedy batch maximising the expected reduction of the pool's summed
  NUQ variance, sum_i sigma_i^2 [1/(S_i + 1) - 1/(S_i + 1 + K(x_i, x_j))] with S_i the kernel
  mass of pool point i and K NUQ's kernel (a prior worth one label instead of NUQ's 1e-3, so
  that one far point cannot dominate); each pick adds its kernel column to S (Cohn 1996, IMSE).
  ``variance reduction (MAE)`` uses sigma_i / sqrt(S_i + 1) instead (expected absolute error);
  ``variance reduction, half bandwidth`` evaluates K (not S) with half NUQ's bandwidth.

Also prints where the picks lie on friedman1 (mean |x - 0.5| of relevant and irrelevant
coordinates; share of coordinates in the outer 20 % of [0, 1]).

    python benchmarks/acquisition_remedies.py                     # all, 5 seeds, ~14 min on one core
    python benchmarks/acquisition_remedies.py --problems friedman1,diabetes --seeds 10 --strategies tau2,vr,vr-mae
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from sklearn.base import clone
from sklearn.utils import check_random_state

sys.path.insert(0, str(Path(__file__).resolve().parent))
import uncertainty_tools_tabular as T  # noqa: E402

from bayesrisk.tools.acquisition import rank_for_labeling  # noqa: E402
from bayesrisk.meta import BayesRiskRegressor  # noqa: E402
from bayesrisk.nuq import NUQKernelRegressor  # noqa: E402


# --------------------------------------------------------------------------- estimators
class _WeightedNUQ(NUQKernelRegressor):
    """NUQ whose rule bandwidth of feature j is divided by ``weights_[j]`` (benchmark only:
    a weighting of the inputs themselves would be undone by the per-feature std of the rule)."""

    weights_ = None

    def _resolve_bandwidth(self, X, sw=None):
        h = super()._resolve_bandwidth(X, sw)
        return h if self.weights_ is None else h / np.maximum(self.weights_, 1e-3)


class _RelevanceWeighted(BayesRiskRegressor):
    """BayesRiskRegressor whose NUQ metric weights the inputs by the fitted forest's relevance."""

    def __init__(self, estimator=None, *, nuq=None, weights="sqrt_importance"):
        super().__init__(estimator, nuq=nuq)
        self.weights = weights

    def fit(self, X, y):
        self.keep_ = None
        super().fit(X, y)
        X, y = np.asarray(X, float), np.asarray(y, float)
        d = X.shape[1]
        if self.weights == "oracle":
            w = np.r_[np.ones(5), np.zeros(d - 5)] if d == 10 else np.ones(d)
        elif self.weights == "permutation":
            from sklearn.inspection import permutation_importance

            w = permutation_importance(self.estimator_, X, y, n_repeats=5, random_state=0).importances_mean
        else:
            w = np.sqrt(np.clip(self.estimator_.feature_importances_, 0, None))
        w = np.clip(w, 0, None)
        w = w / w.max() if w.max() > 0 else np.ones(d)
        nuq = _WeightedNUQ(**self.nuq_.get_params())
        self.keep_ = w > 0 if self.weights == "oracle" else np.ones(d, bool)
        nuq.weights_ = None if self.weights == "oracle" else w  # the oracle drops the others
        self.nuq_ = nuq.fit(X[:, self.keep_], y)
        return self

    def _embed(self, X):
        keep = getattr(self, "keep_", None)  # None inside BayesRiskRegressor.fit
        return np.asarray(X) if keep is None else np.asarray(X)[:, keep]


class _TreeVariance(BayesRiskRegressor):
    """The forest's between-tree variance as the model part (query by committee)."""

    def predict_uncertainty(self, X):
        res = super().predict_uncertainty(X)
        trees = np.stack([t.predict(np.asarray(X)) for t in self.estimator_.estimators_])
        res.model[:] = trees.var(axis=0)
        return res


def _forest():
    from sklearn.ensemble import RandomForestRegressor

    return RandomForestRegressor(n_estimators=50, min_samples_leaf=3, random_state=0, n_jobs=1)


def _nuq():
    return NUQKernelRegressor(n_neighbors=50)


# --------------------------------------------------------------------------- strategies
def _library(by, batch="top", factor=10):
    def pick(est, X_pool, n, rng):
        return rank_for_labeling(est, X_pool, by=by, n=n, batch=batch, diversity_factor=factor,
                                 random_state=rng)
    return pick


def _metric_diverse(est, X_pool, n, rng):
    """tau^2, k-means of the 10 n best in NUQ's bandwidth-scaled (and weighted) features."""
    score = est.predict_uncertainty(X_pool).model
    Z = np.asarray(est._embed(X_pool), float) / est.nuq_.bandwidth_
    return _diverse_top_raw(Z, score, n, 10, rng)


def _diverse_top_raw(Z, score, n, factor, rng):
    # as bayesrisk.tools.acquisition._diverse_top (best-scoring candidate per k-means cluster of
    # the factor * n best), but on the given features instead of standardised ones
    from sklearn.cluster import KMeans

    order = np.argsort(-score, kind="stable")
    m = min(len(order), max(n, int(factor * n)))
    cand = order[:m]
    if m <= n or n <= 1:
        return order[:n]
    labels = KMeans(n_clusters=n, n_init=3, random_state=rng.randint(2**31 - 1)).fit_predict(Z[cand])
    picks = [cand[labels == c][0] for c in np.unique(labels)]
    picks += [i for i in cand if i not in set(picks)][: n - len(picks)]
    return np.array(picks)


def _variance_reduction(mae=False, bandwidth_factor=1.0):
    def pick(est, X_pool, n, rng):
        nuq = est.nuq_
        Z = np.asarray(est._embed(np.asarray(X_pool)), float)
        sigma2 = nuq.predict_uncertainty(Z).data
        mass = np.exp(nuq.kernel_mass(Z)) + 1.0  # a prior worth one label
        Zs = Z / (nuq.bandwidth_ * bandwidth_factor)
        sq = ((Zs[:, None, :] - Zs[None, :, :]) ** 2).sum(-1)
        K = np.exp(nuq.kernel_.log_weight(sq))  # K[i, j]: weight at pool point i of a label at j
        free = np.ones(len(Z), bool)
        picks = []
        for _ in range(n):
            M = mass[:, None]
            if mae:
                gain = (np.sqrt(sigma2)[:, None] * (1 / np.sqrt(M) - 1 / np.sqrt(M + K))).sum(0)
            else:
                gain = (sigma2[:, None] * (1 / M - 1 / (M + K))).sum(0)
            gain[~free] = -np.inf
            j = int(np.argmax(gain))
            picks.append(j)
            free[j] = False
            mass = mass + K[:, j]
        return np.array(picks)
    return pick


def _density_weighted(est, X_pool, n, rng):
    """tau^2 times the pool's own kernel mass (information density, Settles & Craven 2008), diverse."""
    nuq = est.nuq_
    Z = np.asarray(est._embed(np.asarray(X_pool)), float)
    Zs = Z / nuq.bandwidth_
    sq = ((Zs[:, None, :] - Zs[None, :, :]) ** 2).sum(-1)
    density = np.exp(nuq.kernel_.log_weight(sq)).sum(1)
    score = nuq.predict_uncertainty(Z).model * density
    return _diverse_top_raw((Z - Z.mean(0)) / np.where(Z.std(0) > 0, Z.std(0), 1), score, n, 10, rng)


def _make(kind):
    if kind == "base":
        return BayesRiskRegressor(_forest(), nuq=_nuq())
    if kind == "trees":
        return _TreeVariance(_forest(), nuq=_nuq())
    return _RelevanceWeighted(_forest(), nuq=_nuq(), weights=kind)


#: key -> (label, estimator kind, pick function)
STRATEGIES = {
    "random": ("random", "base", _library("random")),
    "tau2": ("tau2 diverse", "base", _library("model", "diverse")),
    "tau2-f3": ("tau2 diverse, f=3", "base", _library("model", "diverse", 3)),
    "tau2-f40": ("tau2 diverse, f=40", "base", _library("model", "diverse", 40)),
    "tau2-metric": ("tau2 diverse, NUQ metric", "base", _metric_diverse),
    "oracle": ("tau2 diverse, relevant 5 only (oracle)", "oracle", _metric_diverse),
    "importance": ("tau2 diverse, sqrt(importance) metric", "sqrt_importance", _metric_diverse),
    "permutation": ("tau2 diverse, permutation-importance metric", "permutation", _metric_diverse),
    "density": ("tau2 x pool density (diverse)", "base", _density_weighted),
    "trees": ("tree variance (diverse)", "trees", _library("model", "diverse")),
    "vr": ("variance reduction", "base", _variance_reduction()),
    "vr-mae": ("variance reduction (MAE)", "base", _variance_reduction(mae=True)),
    "vr-half": ("variance reduction, half bandwidth", "base", _variance_reduction(bandwidth_factor=0.5)),
}


def curve(kind, pick, X_lab, y_lab, X_pool, y_pool, X_test, y_test, seed, batch_size=10, n_rounds=8):
    """The loop of ``active_learning_curve`` with any pick function; test MAE per round and
    the chosen pool indices."""
    rng = check_random_state(seed)
    remaining, added, errors = np.arange(len(X_pool)), np.empty(0, int), []
    for round_ in range(n_rounds + 1):
        est = clone(_make(kind)).fit(np.concatenate([X_lab, X_pool[added]]),
                                     np.concatenate([y_lab, y_pool[added]]))
        errors.append(float(np.mean(np.abs(est.predict(X_test) - y_test))))
        if round_ == n_rounds:
            break
        chosen = remaining[pick(est, X_pool[remaining], batch_size, rng)]
        added = np.concatenate([added, chosen])
        remaining = np.setdiff1d(remaining, chosen, assume_unique=True)
    return np.array(errors), added


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", default=",".join(T.PROBLEMS))
    parser.add_argument("--strategies", default=",".join(STRATEGIES),
                        help="comma-separated keys of STRATEGIES")
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*neighbour still has.*")
    warnings.filterwarnings("ignore", message=".*is larger than n_samples.*")
    names = args.strategies.split(",")
    if "random" not in names:
        names.insert(0, "random")
    t0 = time.perf_counter()
    rows, where = [], {}
    for name in args.problems.split(","):
        errs = {}
        for seed in range(args.seeds):
            X, y, region = T.make_data(name, seed)
            rng = np.random.default_rng([seed, 11])
            perm = rng.permutation(len(y))
            test, rest = perm[: int(0.3 * len(y))], perm[int(0.3 * len(y)):]
            start = rest[~region[rest]][:20]
            pool = np.setdiff1d(rest, start)
            for s in names:
                _, kind, pick = STRATEGIES[s]
                if kind == "oracle" and name != "friedman1":
                    continue
                e, added = curve(kind, pick, X[start], y[start], X[pool], y[pool], X[test], y[test], seed)
                errs.setdefault(s, []).append(e)
                if name == "friedman1":
                    P = X[pool][added]
                    where.setdefault(s, []).append([np.abs(P[:, :5] - 0.5).mean(), np.abs(P[:, 5:] - 0.5).mean(),
                                                    np.mean(np.abs(P - 0.5) > 0.4)])
        rnd = np.array(errs["random"])
        for s in names:
            if s not in errs:
                continue
            e = np.array(errs[s])
            se = e[:, -1].std(ddof=1) / np.sqrt(len(e)) if len(e) > 1 else float("nan")
            rows.append([name, STRATEGIES[s][0], f"{e[:, -1].mean():.4f} ± {se:.4f}", f"{e.mean():.4f}",
                         "—" if s == "random" else f"{int(np.sum(e.mean(1) <= rnd.mean(1)))}/{len(e)}",
                         "—" if s == "random" else f"{int(np.sum(e[:, -1] <= rnd[:, -1]))}/{len(e)}"])
        print(T.table(["problem", "acquisition", "MAE at 100 labels", "area (mean MAE)",
                       "seeds area ≤ random", "seeds final ≤ random"], rows[-len(errs):]), flush=True)
    if where:
        print("\nfriedman1, all picks (uniform: mean distance from 0.5 = 0.25, outer share 0.20):\n")
        print(T.table(["acquisition", "mean distance from 0.5, relevant", "irrelevant",
                       "share in outer 20 %"],
                      [[STRATEGIES[s][0]] + [f"{v:.3f}" for v in np.mean(w, 0)] for s, w in where.items()]))
    print(f"\n{time.perf_counter() - t0:.0f} s wall")


if __name__ == "__main__":
    main()
