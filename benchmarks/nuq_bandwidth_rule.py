"""Which default bandwidth rule for NUQKernelRegressor: a measurement.

For each problem, NUQ (default kernel, ``n_neighbors=20``) is fitted with each
candidate bandwidth on a training split and evaluated on a held-out split, over
``--seeds`` random splits. Features are used as given (the rules scale each feature by
its standard deviation). Columns:

- ``nll``: mean held-out Gaussian NLL of ``y`` under ``N(mean, data + model)``
  (NUQ's own prediction and total variance; lower is better);
- ``ause``: AUSE of ``tau^2`` against the absolute error of NUQ's prediction
  (:func:`bayesrisk.metrics.ause_score`; lower is better, 0 = oracle ranking);
- ``rmse``: of NUQ's prediction;
- ``out/in``: median ``tau^2`` on test points outside the training range over median
  ``tau^2`` on test points inside it (extrapolation problems only; > 1 means the
  model part grows off the data);
- ``warn``: fraction of fits that raised the truncation warning.

Candidates: ``knn@r`` (the "knn" rule: the k-th neighbour's median kernel weight
relative to the nearest is ``r``; the library default is ``r = KNN_RULE_RATIO``),
``kth`` (``h_j = std_j * median distance to the k-th neighbour in standardised
units``), ``scott``, ``silverman`` and the former default ``1.0``.

Usage::

    python benchmarks/nuq_bandwidth_rule.py [--seeds 3]
"""
from __future__ import annotations

import argparse
import math
import warnings

import numpy as np
from sklearn.datasets import load_diabetes, make_friedman1
from sklearn.model_selection import train_test_split
from sklearn.neighbors import NearestNeighbors

from bayesrisk.metrics import ause_score
from bayesrisk.nuq import NUQKernelRegressor, TruncationWarning


# ------------------------------------------------------------------ problems
def diabetes(rng):
    X, y = load_diabetes(return_X_y=True)
    return _split(X, y, rng)


def california(rng):
    from sklearn.datasets import fetch_california_housing

    try:
        X, y = fetch_california_housing(return_X_y=True, download_if_missing=False)
    except (OSError, IOError):
        return None  # not cached and no download here
    rows = rng.choice(len(X), 3000, replace=False)
    return _split(X[rows], y[rows], rng)


def friedman1(rng):
    X, y = make_friedman1(2000, noise=1.0, random_state=int(rng.integers(1 << 31)))
    return _split(X, y, rng)


def heteroscedastic(rng):
    X = rng.uniform(-3, 3, size=(2000, 2))
    y = np.sin(X[:, 0]) + (0.1 + 0.5 * np.abs(X[:, 1])) * rng.normal(size=2000)
    return _split(X, y, rng)


def extrapolation(rng):
    """Friedman1 trained on x0 < 0.7; test on both sides."""
    X, y = make_friedman1(3000, noise=1.0, random_state=int(rng.integers(1 << 31)))
    inside = X[:, 0] < 0.7
    tr = np.flatnonzero(inside)
    rng.shuffle(tr)
    tr, te_in = tr[:1500], tr[1500:]
    te = np.r_[te_in, np.flatnonzero(~inside)]
    return X[tr], y[tr], X[te], y[te], ~inside[te]


def embedding(rng):
    """A 64-d embedding-like table: a 4-d latent seen through a random tanh layer."""
    n = 3000
    z = rng.normal(size=(n, 4))
    W = rng.normal(size=(4, 64)) / 2
    X = np.tanh(z @ W) + 0.05 * rng.normal(size=(n, 64))
    y = np.sin(z[:, 0]) + 0.5 * z[:, 1] ** 2 + 0.2 * rng.normal(size=n)
    shift = z[:, 2] > 1.0  # extrapolation in the latent: trained without z2 > 1
    tr = np.flatnonzero(~shift)
    rng.shuffle(tr)
    tr, te_in = tr[:1800], tr[1800:]
    te = np.r_[te_in, np.flatnonzero(shift)]
    return X[tr], y[tr], X[te], y[te], shift[te]


def _split(X, y, rng):
    Xtr, Xte, ytr, yte = train_test_split(X, y, test_size=0.3,
                                          random_state=int(rng.integers(1 << 31)))
    return Xtr, ytr, Xte, yte, None


PROBLEMS = {"diabetes": diabetes, "california": california, "friedman1": friedman1,
            "heterosc.": heteroscedastic, "extrapol.": extrapolation, "embed64": embedding}


# ------------------------------------------------------------------ candidates
def kth_distance_bandwidth(X, k=20):
    std = X.std(axis=0, ddof=1)
    std = np.where(std > 0, std, 1.0)
    Z = X / std
    dist, _ = NearestNeighbors(n_neighbors=k + 1).fit(Z).kneighbors(Z[:256])
    return std * float(np.median(dist[:, -1]))


CANDIDATES = ("knn@0.01", "knn@0.02", "knn@0.03", "kth", "scott", "silverman", 1.0)


def make(candidate, Xtr):
    if isinstance(candidate, str) and candidate.startswith("knn@"):
        import bayesrisk.nuq as nuq_module

        old = nuq_module.KNN_RULE_RATIO
        nuq_module.KNN_RULE_RATIO = float(candidate[4:])
        return NUQKernelRegressor(bandwidth="knn"), lambda: setattr(
            nuq_module, "KNN_RULE_RATIO", old)
    if candidate == "kth":
        return NUQKernelRegressor(bandwidth=kth_distance_bandwidth(Xtr)), lambda: None
    return NUQKernelRegressor(bandwidth=candidate), lambda: None


def evaluate(candidate, data):
    Xtr, ytr, Xte, yte, outside = data
    est, restore = make(candidate, Xtr)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncationWarning)
        try:
            est.fit(Xtr, ytr)
        finally:
            restore()
    warned = any(issubclass(w.category, TruncationWarning) for w in caught)
    res = est.predict_uncertainty(Xte)
    total = res.total
    nll = float(np.mean(0.5 * np.log(2 * math.pi * total) + 0.5 * (yte - res.mean) ** 2 / total))
    ause = float(ause_score(yte, res.mean, res.model))
    rmse = float(np.sqrt(np.mean((yte - res.mean) ** 2)))
    ratio = np.nan
    if outside is not None:
        ratio = float(np.median(res.model[outside]) / np.median(res.model[~outside]))
    return nll, ause, rmse, ratio, warned


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    print(f"{'problem':<11}{'bandwidth':>10}{'nll':>9}{'ause':>8}{'rmse':>9}{'out/in':>9}"
          f"{'warn':>6}")
    summary = {c: [] for c in CANDIDATES}
    for name, problem in PROBLEMS.items():
        rows = {c: [] for c in CANDIDATES}
        for seed in range(args.seeds):
            data = problem(np.random.default_rng(seed))
            if data is None:
                break
            for c in CANDIDATES:
                rows[c].append(evaluate(c, data))
        if not rows[CANDIDATES[0]]:
            print(f"{name:<11}  skipped (dataset not available offline)")
            continue
        nll_by = {c: np.mean([r[0] for r in rows[c]]) for c in CANDIDATES}
        best = min(nll_by.values())
        for c in CANDIDATES:
            r = np.array(rows[c], dtype=float)
            m = r.mean(axis=0)
            ratio = "" if np.isnan(m[3]) else f"{m[3]:.3g}"
            print(f"{name:<11}{str(c):>10}{m[0]:>9.3f}{m[1]:>8.3f}{m[2]:>9.3f}{ratio:>9}"
                  f"{m[4]:>6.2f}")
            summary[c].append((nll_by[c] - best, m[1]))
        print()
    print("mean over problems: NLL excess over the best candidate of each problem, AUSE")
    for c in CANDIDATES:
        s = np.array(summary[c])
        print(f"{str(c):>10}  nll excess {s[:, 0].mean():.3f}   ause {s[:, 1].mean():.3f}")


if __name__ == "__main__":
    main()
