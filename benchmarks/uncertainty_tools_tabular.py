"""What the decomposition is for, measured on tabular problems (docs/uncertainty_tools.md).

1. Selective prediction: AURC (mean |error| over the risk-coverage curve) when rejecting by
   total, data or model uncertainty, against random rejection and the oracle.
2. Label-noise curation: 5 % of the training labels shifted by 1.5-3 std(y); precision (=
   recall) of the top 5 % of the out-of-fold ranking by |r|/sqrt(U_d), |r|/sqrt(U_t), and
   plain |r|.
3. Active learning: from 20 labelled samples, add batches of 10 chosen by tau^2, by total
   uncertainty, or at random; test MAE against the labelled-set size over seeds.

Base model: ``BayesRiskRegressor(RandomForestRegressor(50, min_samples_leaf=3),
nuq=NUQKernelRegressor(n_neighbors=50))`` (data and model uncertainty from NUQ on the input
features), with the library's default NUQ: adaptive ``bandwidth="knn"`` and
``tau^2 = sigma^2/(S + p_N)`` (docs/algorithms.md). ``--bandwidth scott`` reruns with Scott's rule
for comparison (what the benchmark used before the NUQ change).

    python benchmarks/uncertainty_tools_tabular.py --quick      # ~2 min on one core
    python benchmarks/uncertainty_tools_tabular.py              # full: 5 seeds, writes the plots
    python benchmarks/uncertainty_tools_tabular.py --bandwidth scott --no-plots   # Scott's rule

Plots go to ``docs/figures/`` (``--no-plots`` to skip).
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ("diabetes", "friedman1", "heteroscedastic", "extrapolation")
BANDWIDTH = None  # None: the library's default ("knn"); set by --bandwidth


def make_data(name, seed):
    """All samples ``(X, y)`` of a problem plus a boolean ``region`` used by the splits."""
    rng = np.random.default_rng([seed, PROBLEMS.index(name)])
    if name == "diabetes":
        from sklearn.datasets import load_diabetes

        X, y = load_diabetes(return_X_y=True)
        return X, (y - y.mean()) / y.std(), np.zeros(len(y), bool)
    if name == "friedman1":
        from sklearn.datasets import make_friedman1

        X, y = make_friedman1(n_samples=600, noise=1.0, random_state=int(rng.integers(2**31 - 1)))
        return X, y, np.zeros(len(y), bool)
    x = rng.uniform(-2, 2, size=(600, 1))
    y = np.sin(3 * x[:, 0]) + 0.5 * x[:, 0] + (0.05 + 0.3 * np.abs(x[:, 0])) * rng.standard_normal(600)
    return x, y, x[:, 0] > 1.0  # the extrapolation problem trains only on x <= 1


def split(name, X, y, region, seed):
    """Train/test split; "extrapolation" trains on x <= 1 and tests on all of [-2, 2]."""
    rng = np.random.default_rng([seed, 99])
    perm = rng.permutation(len(y))
    test = perm[: int(0.3 * len(y))]
    train = perm[int(0.3 * len(y)):]
    if name == "extrapolation":
        train = train[~region[train]]
    return train, test


def estimator():
    # no scaler needed: the random forest is scale-free and every bandwidth rule is per feature
    from sklearn.ensemble import RandomForestRegressor

    from bayesrisk.meta import BayesRiskRegressor
    from bayesrisk.nuq import NUQKernelRegressor

    return BayesRiskRegressor(
        RandomForestRegressor(n_estimators=50, min_samples_leaf=3, random_state=0, n_jobs=1),
        nuq=NUQKernelRegressor(n_neighbors=50, **({} if BANDWIDTH is None else {"bandwidth": BANDWIDTH})))


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------- 1. selection
def bench_selection(seeds, plots):
    from bayesrisk.metrics import risk_coverage_curve

    kinds = ("total", "data", "model")
    rows, curves = [], {}
    for name in PROBLEMS:
        acc = {k: [] for k in (*kinds, "random", "oracle")}
        for seed in seeds:
            X, y, region = make_data(name, seed)
            tr, te = split(name, X, y, region, seed)
            est = estimator().fit(X[tr], y[tr])
            res = est.predict_uncertainty(X[te])
            for k in kinds:
                c = risk_coverage_curve(y[te], res.mean, res.get(k))
                acc[k].append(c.aurc)
                if seed == seeds[0]:
                    curves.setdefault(name, {})[k] = c
            acc["random"].append(float(np.mean(np.abs(res.mean - y[te]))))
            acc["oracle"].append(float(np.mean(c.oracle)))
        best = min(kinds, key=lambda k: np.mean(acc[k]))
        rows.append([name] + [f"{np.mean(acc[k]):.4f}" + (" **best**" if k == best else "")
                              for k in (*kinds, "random", "oracle")])
    print("\n## Selective prediction: AURC (mean |error| over coverage; lower is better), "
          f"mean over {len(seeds)} seed(s)\n")
    print(table(["problem", "total", "data", "model (tau^2)", "random", "oracle"], rows))
    if plots:
        plt = _pyplot()
        fig, axes = plt.subplots(1, len(PROBLEMS), figsize=(4 * len(PROBLEMS), 3.3))
        for ax, name in zip(axes, PROBLEMS):
            for k, c in curves[name].items():
                ax.plot(c.coverage, c.risk, label=k)
            ax.plot(c.coverage, c.oracle, "k:", label="oracle")
            ax.axhline(c.risk[-1], color="grey", ls="--", lw=1, label="random")
            ax.set_title(name)
            ax.set_xlabel("coverage")
        axes[0].set_ylabel("mean |error| of accepted")
        axes[0].legend(fontsize=8)
        _save(fig, "risk_coverage_tabular.png")


# --------------------------------------------------------------------------- 2. curation
def bench_curation(seeds, plots, share=0.05):
    from bayesrisk.tools.curation import label_noise_report, out_of_fold_uncertainty

    normalizers = ("data", "total", "none")
    rows, means = [], {}
    for name in PROBLEMS:
        prec = {k: [] for k in normalizers}
        for seed in seeds:
            X, y, region = make_data(name, seed)
            tr, _ = split(name, X, y, region, seed)
            Xtr, ytr = X[tr], y[tr].copy()
            rng = np.random.default_rng([seed, 7])
            bad = rng.choice(len(ytr), int(round(share * len(ytr))), replace=False)
            ytr[bad] += rng.choice([-1.0, 1.0], len(bad)) * rng.uniform(1.5, 3.0, len(bad)) * ytr.std()
            is_bad = np.zeros(len(ytr), bool)
            is_bad[bad] = True
            oof = out_of_fold_uncertainty(estimator(), Xtr, ytr, cv=5, random_state=seed)
            for k in normalizers:
                prec[k].append(label_noise_report(ytr, oof, normalize=k, floor=1e-6).precision_recall(is_bad)[0])
        means[name] = {k: float(np.mean(v)) for k, v in prec.items()}
        rows.append([name] + [f"{means[name][k]:.3f}" for k in normalizers])
    print(f"\n## Label-noise curation: precision (= recall) of the top {share:.0%} of the ranking, "
          f"{share:.0%} of the training labels corrupted, mean over {len(seeds)} seed(s)\n")
    print(table(["problem", "|r| / sqrt(U_d)", "|r| / sqrt(U_d + tau^2)", "|r| (plain)"], rows))
    if plots:
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(7, 3.3))
        width = 0.27
        for j, (k, label) in enumerate(zip(normalizers, ("|r|/sqrt(U_d)", "|r|/sqrt(U_t)", "|r|"))):
            ax.bar(np.arange(len(PROBLEMS)) + (j - 1) * width, [means[p][k] for p in PROBLEMS], width,
                   label=label)
        ax.set_xticks(np.arange(len(PROBLEMS)), PROBLEMS)
        ax.set_ylabel("precision at the corrupted share")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
        _save(fig, "curation_precision_tabular.png")


# --------------------------------------------------------------------------- 3. acquisition
STRATEGIES = (("model", "diverse"), ("total", "diverse"), ("model", "top"), ("random", "top"))


def bench_acquisition(seeds, plots, n_start=20, batch_size=10, n_rounds=8):
    from bayesrisk.tools.acquisition import active_learning_curve

    results = {}
    for name in PROBLEMS:
        for seed in seeds:
            X, y, region = make_data(name, seed)
            rng = np.random.default_rng([seed, 11])
            perm = rng.permutation(len(y))
            test, rest = perm[: int(0.3 * len(y))], perm[int(0.3 * len(y)):]
            # extrapolation: the first labels come from x <= 1 only
            start_from = rest[~region[rest]]
            start = start_from[:n_start]
            pool = np.setdiff1d(rest, start)
            for by, batch in STRATEGIES:
                hist = active_learning_curve(estimator(), X[start], y[start], X[pool], y[pool],
                                             X[test], y[test], by=by, batch=batch, batch_size=batch_size,
                                             n_rounds=n_rounds, random_state=seed)
                results.setdefault((name, by, batch), []).append(hist.test_error)
                sizes = hist.n_labeled
    print(f"\n## Active learning: test MAE after adding {n_rounds} batches of {batch_size} to {n_start} "
          f"labels (mean +- s.e. over {len(seeds)} seeds; area = mean MAE over all rounds)\n")
    rows = []
    for name in PROBLEMS:
        rnd = np.array(results[(name, "random", "top")])
        for by, batch in STRATEGIES:
            e = np.array(results[(name, by, batch)])
            se = e[:, -1].std(ddof=1) / np.sqrt(len(e)) if len(e) > 1 else float("nan")
            wins = np.mean(e.mean(axis=1) <= rnd.mean(axis=1))
            rows.append([name, f"{by} ({batch})", f"{e[:, -1].mean():.4f} +- {se:.4f}",
                         f"{e.mean():.4f}", f"{wins:.0%}"])
    print(table(["problem", "acquisition", f"MAE at {sizes[-1]} labels", "area (mean MAE)",
                 "seeds with area <= random"], rows))
    if plots:
        plt = _pyplot()
        fig, axes = plt.subplots(1, len(PROBLEMS), figsize=(4 * len(PROBLEMS), 3.3))
        for ax, name in zip(axes, PROBLEMS):
            for by, batch in STRATEGIES:
                e = np.array(results[(name, by, batch)])
                ax.errorbar(sizes, e.mean(0), yerr=e.std(0, ddof=1) / np.sqrt(len(e)) if len(e) > 1 else None,
                            label=f"{by} ({batch})", capsize=2)
            ax.set_title(name)
            ax.set_xlabel("labelled samples")
        axes[0].set_ylabel("test MAE")
        axes[0].legend(fontsize=8)
        _save(fig, "acquisition_tabular.png")


# --------------------------------------------------------------------------- helpers
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, name):
    out = ROOT / "docs" / "figures"
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    print(f"\nwrote docs/figures/{name}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1-2 seeds, fewer rounds (~2 min)")
    parser.add_argument("--only", choices=["selection", "curation", "acquisition"], action="append")
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--bandwidth", default=None,
                        help="NUQ bandwidth rule (default: the library's default, 'knn'); e.g. scott")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds (default 5; --quick 1-2)")
    args = parser.parse_args(argv)
    global BANDWIDTH
    BANDWIDTH = args.bandwidth
    print(f"NUQ bandwidth: {args.bandwidth or 'library default (knn)'}")
    warnings.filterwarnings("ignore", message=".*neighbour still has.*")
    warnings.filterwarnings("ignore", message=".*is larger than n_samples.*")
    plots = not args.no_plots
    parts = args.only or ["selection", "curation", "acquisition"]
    t0 = time.perf_counter()
    full = list(range(args.seeds or 5))
    if "selection" in parts:
        bench_selection([0] if args.quick else full, plots)
    if "curation" in parts:
        bench_curation([0] if args.quick else full, plots)
    if "acquisition" in parts:
        if args.quick:
            bench_acquisition([0, 1], plots, n_rounds=4)
        else:
            bench_acquisition(full, plots)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s wall, {time.process_time():.0f} s CPU ({'quick' if args.quick else 'full'})")


if __name__ == "__main__":
    main()
