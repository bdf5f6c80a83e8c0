"""UCI regression benchmark: the 20 standard splits, the library side by side with NGBoost.

The protocol of Hernández-Lobato & Adams (2015), as the published tables use it
(``shared/data/uci/README.md``): for each split, X and y are standardised with the training
part's mean and std, every method is fitted on the training part only (its hyper-parameters,
if any are chosen, on inner splits of it), and the test part is scored in the original units
of y: Gaussian NLL (mean +- standard error over the splits), RMSE, Gaussian CRPS, coverage and
mean width of the 95 % interval, and the seconds of fit + predict.

Methods (one run, the same splits, all seeded by the split index; one thread each):

- ``default``: ``CalibratedUncertaintyRegressor()`` with no arguments (``cv="auto"``: 10-fold
  cross-fitting at these sizes; ``interval="auto"``: CV+ or the averaged model's interval, chosen
  on inner halves of the training part; around ``BayesRiskRegressor()``, i.e.
  ``HistGradientBoostingRegressor(min_samples_leaf=5)`` with NUQ on the inputs);
- ``default with interval=cv+`` / ``default with interval=averaged``: one interval rule fixed;
- ``default (no model part)``: the default refitted with the same seed (same folds, same
  deterministic base models) and the model part switched off (``components="data"``): what
  ``b tau^2`` adds (with CV+ intervals, as first measured; the interval changes no NLL);
- ``default with cv=split``: the same base with a 25 % calibration split instead of CV+;
- ``default with cv=5``: 5-fold instead of the default's 10-fold cross-fitting (CV+ intervals);
- ``Cal(BRR(HGB()))``: the default calibration around scikit-learn's
  ``HistGradientBoostingRegressor()`` defaults (``min_samples_leaf=20``; CV+ intervals);
- ``Cal(BRR(ODR())) split``: ``cv="split"`` around ``OrdinalDistributionRegressor()`` defaults
  (split, not CV+: five ordinal networks per split would cost five times as much);
- ``old default``: what ``CalibratedUncertaintyRegressor()`` was before issue 21
  (``cv="split"`` around ``BayesRiskRegressor(LinearRegression())``);
- ``HGB alone``: ``HistGradientBoostingRegressor()`` (RMSE reference only);
- ``NGBoost``: ``NGBRegressor()`` with its defaults (Normal, 500 stages, lr 0.01);
- ``deep ensemble`` / ``MC dropout``: the library's baselines (``bayesrisk.baselines``) with
  their defaults (5 ordinal members of 50 epochs; 20 passes of an ordinal MLP with dropout 0.1);
- ``MAPIE split`` / ``MAPIE CV+``: MAPIE's conformal intervals around
  ``HistGradientBoostingRegressor()`` (coverage and width only: MAPIE gives no density).

The published numbers (NGBoost paper, deep-ensembles paper, MC dropout) are quoted next to the
measured ones by ``docs/gen_uci.py``; they are not recomputed here.

Run::

    nice -n 5 python3 benchmarks/uci.py --splits 3 --out docs/results/uci.json   # quick
    nice -n 5 python3 benchmarks/uci.py --out docs/results/uci.json              # all 20 splits
    python3 docs/gen_uci.py                     # docs/uci_benchmark.md from the JSON

``--datasets yacht,energy`` restricts the datasets, ``--methods`` the methods (names as above,
comma-separated), ``--first-split K`` starts at split K; ``--merge a.json,b.json --out c.json``
(a row of b replaces a's row of the same dataset, split and method)
joins runs made in separate processes. ``--out`` with ``.csv`` writes the per-split rows.
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.stats import norm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayesrisk.metrics import coverage_score, crps_score, mean_interval_width, nll_score  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "uci"
DATASETS = ("yacht", "energy", "concrete", "wine-quality-red")
LEVEL = 0.95
#: smallest predictive std accepted (standardised units) so that the NLL stays finite
_STD_FLOOR = 1e-9


# --------------------------------------------------------------------------- data
def find_data(path=None):
    """The folder of the UCI datasets: ``path``, else ``../shared/data/uci`` next to the
    repository, else ``/work/shared/data/uci``."""
    for cand in ([Path(path)] if path else []) + [DATA, Path("/work/shared/data/uci")]:
        if cand.is_dir():
            return cand
    raise FileNotFoundError(f"no UCI data folder found (tried {path!r}, {DATA}); pass --data")


def load_dataset(name, root):
    """``X (n, d)``, ``y (n,)`` and the number of standard splits of dataset ``name``."""
    folder = Path(root) / name
    if not folder.is_dir():
        raise FileNotFoundError(f"dataset {name!r} not found in {root} (known: {', '.join(DATASETS)})")
    data = np.loadtxt(folder / "data.txt")
    features = np.loadtxt(folder / "index_features.txt", dtype=int, ndmin=1)
    target = int(np.loadtxt(folder / "index_target.txt"))
    n_splits = int(np.loadtxt(folder / "n_splits.txt"))
    return data[:, features], data[:, target], n_splits


def load_split(name, root, k):
    """0-based train and test row indices of split ``k``."""
    folder = Path(root) / name
    train = np.loadtxt(folder / f"index_train_{k}.txt", dtype=int)
    test = np.loadtxt(folder / f"index_test_{k}.txt", dtype=int)
    return train, test


# --------------------------------------------------------------------------- methods
def _hgb(seed, **kw):
    from sklearn.ensemble import HistGradientBoostingRegressor

    return HistGradientBoostingRegressor(random_state=seed, **kw)


def _cal(base, seed, **kw):
    from bayesrisk.calibration import CalibratedUncertaintyRegressor

    return CalibratedUncertaintyRegressor(base, random_state=seed, **kw)


def _brr(reg):
    from bayesrisk.meta import BayesRiskRegressor

    return BayesRiskRegressor(reg)


def _linear(seed):
    from sklearn.linear_model import LinearRegression

    return LinearRegression()


def _odr(seed, **kw):
    from bayesrisk.ordinal import OrdinalDistributionRegressor

    return OrdinalDistributionRegressor(random_state=seed, **kw)


def _default(seed):
    from bayesrisk.calibration import CalibratedUncertaintyRegressor

    est = CalibratedUncertaintyRegressor()
    # the split seed, set through the estimator's own random_state parameters only
    params = {k: seed for k in est.get_params(deep=True) if k.endswith("random_state")}
    return est.set_params(**params)


def _ngboost(seed):
    from ngboost import NGBRegressor

    return NGBRegressor(random_state=seed, verbose=False)


def _deep_ensemble(seed):
    from bayesrisk.baselines import DeepEnsembleRegressor

    return DeepEnsembleRegressor(random_state=seed)


def _mc_dropout(seed):
    from bayesrisk.baselines import MCDropoutRegressor

    return MCDropoutRegressor(_odr(seed, dropout=0.1), random_state=seed)


def _mapie(kind):
    def make(seed):
        from mapie.regression import CrossConformalRegressor, SplitConformalRegressor

        if kind == "split":
            return SplitConformalRegressor(_hgb(seed), confidence_level=LEVEL, prefit=False)
        return CrossConformalRegressor(_hgb(seed), confidence_level=LEVEL, method="plus", cv=5,
                                       random_state=seed)
    return make


#: name -> (factory(seed) -> estimator, kind); kinds: "ours" (predict(return_std) and a
#: conformal predict_interval), "gaussian" (mean +- z std), "point" (RMSE only), "ngboost",
#: "mapie-split", "mapie-cv" (interval only)
METHODS = {
    "default": (_default, "ours"),
    # the NLL ablations keep CV+ intervals, as measured before interval="auto" became the default
    # (the interval changes no NLL, only their coverage and width columns)
    "default (no model part)": (None, "ours"),  # derived from "default" in run_split, with CV+
    "default with cv=split": (lambda s: _cal(_brr(None), s, cv="split"), "ours"),
    "default with cv=5": (lambda s: _default(s).set_params(cv=5, interval="cv+"), "ours"),
    "default with interval=cv+": (lambda s: _default(s).set_params(interval="cv+"), "ours"),
    "default with interval=averaged": (lambda s: _default(s).set_params(interval="averaged"), "ours"),
    # measured with CV+, the default interval before issue 21's interval="auto"
    "Cal(BRR(HGB()))": (lambda s: _cal(_brr(_hgb(s)), s, interval="cv+"), "ours"),
    "Cal(BRR(ODR())) split": (lambda s: _cal(_brr(_odr(s)), s, cv="split"), "ours"),
    "old default": (lambda s: _cal(_brr(_linear(s)), s, cv="split"), "ours"),
    "HGB alone": (_hgb, "point"),
    "NGBoost": (_ngboost, "ngboost"),
    "deep ensemble": (_deep_ensemble, "gaussian"),
    "MC dropout": (_mc_dropout, "gaussian"),
    "MAPIE split": (_mapie("split"), "mapie-split"),
    "MAPIE CV+": (_mapie("cv"), "mapie-cv"),
}


def register(name, factory, kind="ours"):
    """Add a method (e.g. a candidate recipe) to :data:`METHODS`."""
    METHODS[name] = (factory, kind)


# --------------------------------------------------------------------------- one split
def _gaussian_interval(mean, std):
    z = norm.ppf(0.5 + LEVEL / 2)
    return mean - z * std, mean + z * std


def _fit_predict(name, est, kind, Xtr, ytr, Xte):
    """Fit on the standardised training part; mean, std (None if none) and the 95 % interval
    on the test part, standardised units."""
    if kind == "mapie-split":
        from sklearn.model_selection import train_test_split

        fit_rows, cal_rows = train_test_split(np.arange(len(ytr)), test_size=0.25,
                                              random_state=0)
        est.fit(Xtr[fit_rows], ytr[fit_rows]).conformalize(Xtr[cal_rows], ytr[cal_rows])
        mean, pis = est.predict_interval(Xte)
        return mean, None, (pis[:, 0, 0], pis[:, 1, 0])
    if kind == "mapie-cv":
        est.fit_conformalize(Xtr, ytr)
        mean, pis = est.predict_interval(Xte)
        return mean, None, (pis[:, 0, 0], pis[:, 1, 0])
    est.fit(Xtr, ytr)
    if kind == "point":
        return est.predict(Xte), None, None
    if kind == "ngboost":
        dist = est.pred_dist(Xte)
        mean, std = dist.params["loc"], dist.params["scale"]
        return mean, std, _gaussian_interval(mean, std)
    mean, std = est.predict(Xte, return_std=True)
    interval = est.predict_interval(Xte, confidence_level=LEVEL) if kind == "ours" \
        else _gaussian_interval(mean, std)
    return mean, std, interval


def _scores(y, mean, std, interval, y_scale, y_shift):
    """Test metrics in the original units of y."""
    mu = mean * y_scale + y_shift
    row = {"rmse": float(np.sqrt(np.mean((y - mu) ** 2)))}
    if std is not None:
        sd = np.maximum(np.asarray(std, dtype=np.float64), _STD_FLOOR) * y_scale
        row["nll"] = nll_score(y, mu, sd)
        row["crps"] = crps_score(y, mu, sd)
    if interval is not None:
        lo, hi = (np.asarray(v, dtype=np.float64) * y_scale + y_shift for v in interval)
        row["coverage"] = 100.0 * coverage_score(y, lo, hi)
        row["width"] = mean_interval_width(lo, hi)
    return row


def _calibration_info(est):
    """The model part of a fitted ``CalibratedUncertaintyRegressor``: kept, b, a, c."""
    return {"model_kept": bool(est.model_part_informative_), "model_scale": est.model_scale_,
            "data_scale": est.data_scale_, "variance_offset": est.variance_offset_}


def run_split(dataset, X, y, train, test, k, methods):
    """All ``methods`` on split ``k``; list of per-method rows."""
    from sklearn.base import clone

    from bayesrisk.calibration import CalibratedUncertaintyRegressor

    Xtr, ytr, Xte, yte = X[train], y[train], X[test], y[test]
    x_shift, x_scale = Xtr.mean(axis=0), Xtr.std(axis=0)
    x_scale = np.where(x_scale > 0, x_scale, 1.0)
    y_shift, y_scale = float(ytr.mean()), float(ytr.std())
    Xs, Xts = (Xtr - x_shift) / x_scale, (Xte - x_shift) / x_scale
    ys = (ytr - y_shift) / y_scale
    rows, fitted = [], {}
    for name in methods:
        factory, kind = METHODS[name]
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if name == "default (no model part)":
                if "default" not in fitted:
                    raise ValueError("'default (no model part)' needs 'default' earlier in --methods")
                # the same folds and (deterministic) base models, refitted with b = 0
                est = clone(fitted["default"]).set_params(components="data", interval="cv+").fit(Xs, ys)
                mean, std = est.predict(Xts, return_std=True)
                interval = est.predict_interval(Xts, confidence_level=LEVEL)
            else:
                est = factory(k)
                mean, std, interval = _fit_predict(name, est, kind, Xs, ys, Xts)
        seconds = time.perf_counter() - start
        fitted[name] = est
        row = {"dataset": dataset, "split": k, "method": name, "seconds": seconds,
               **_scores(yte, mean, std, interval, y_scale, y_shift)}
        if isinstance(est, CalibratedUncertaintyRegressor) and hasattr(est, "model_scale_"):
            row.update(_calibration_info(est))
        rows.append(row)
        print(f"  {dataset} split {k:2d} {name:24s} " + " ".join(
            f"{key}={row[key]:.3f}" for key in ("nll", "rmse", "coverage", "seconds") if key in row),
            flush=True)
    return rows


# --------------------------------------------------------------------------- summary
def summarise(rows):
    """Per (dataset, method): mean and standard error over splits of every metric, and how
    often the model part was kept."""
    out = {}
    for r in rows:
        out.setdefault((r["dataset"], r["method"]), []).append(r)
    summary = []
    for (dataset, method), group in out.items():
        entry = {"dataset": dataset, "method": method, "n_splits": len(group)}
        for key in ("nll", "rmse", "crps", "coverage", "width", "seconds", "model_scale"):
            vals = np.array([g[key] for g in group if key in g], dtype=np.float64)
            if vals.size:
                entry[key] = float(vals.mean())
                entry[key + "_se"] = float(vals.std(ddof=1) / np.sqrt(vals.size)) if vals.size > 1 else 0.0
        kept = [g["model_kept"] for g in group if "model_kept" in g]
        if kept:
            entry["model_kept"] = int(sum(kept))
        summary.append(entry)
    return summary


def _write(rows, meta, out):
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".csv":
        keys = sorted({k for r in rows for k in r})
        with out.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
    else:
        out.write_text(json.dumps({"meta": meta, "rows": rows, "summary": summarise(rows)},
                                  indent=1) + "\n")
    print(f"wrote {out}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default=",".join(DATASETS))
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--splits", type=int, default=None, help="number of splits (default: all)")
    parser.add_argument("--first-split", type=int, default=0)
    parser.add_argument("--data", default=None, help="folder of the UCI datasets")
    parser.add_argument("--out", default=None, help="JSON (summary + rows) or CSV (rows) file")
    parser.add_argument("--merge", default=None, help="comma-separated JSON files to join")
    args = parser.parse_args(argv)

    if args.merge:
        parts = [json.loads(Path(p).read_text()) for p in args.merge.split(",")]
        # a later file's row replaces an earlier one of the same dataset, split and method
        by_key = {(r["dataset"], r["split"], r["method"]): r for p in parts for r in p["rows"]}
        rows = list(by_key.values())
        meta = {**parts[0]["meta"], "command": "python3 benchmarks/uci.py " + " ".join(argv or sys.argv[1:]),
                "merged": [p["meta"]["command"] for p in parts],
                "wall_seconds": sum(p["meta"]["wall_seconds"] for p in parts)}
        if args.out:
            _write(rows, meta, args.out)
        return 0

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(f"unknown method(s) {unknown}; known: {list(METHODS)}")
    root = find_data(args.data)
    import torch
    from threadpoolctl import threadpool_limits

    rows, start = [], time.perf_counter()
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread per method: the seconds compare like with like
    try:
        with threadpool_limits(1):
            for dataset in [d.strip() for d in args.datasets.split(",") if d.strip()]:
                X, y, n_splits = load_dataset(dataset, root)
                last = n_splits if args.splits is None else min(n_splits, args.first_split + args.splits)
                for k in range(args.first_split, last):
                    train, test = load_split(dataset, root, k)
                    rows.extend(run_split(dataset, X, y, train, test, k, methods))
    finally:
        torch.set_num_threads(torch_threads)
    import sklearn

    meta = {"command": "python3 benchmarks/uci.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": f"{platform.machine()} ({platform.python_implementation()} {platform.python_version()})",
            "versions": {"sklearn": sklearn.__version__, "torch": torch.__version__,
                         **_versions()},
            "wall_seconds": time.perf_counter() - start, "level": LEVEL}
    for s in summarise(rows):
        print(f"{s['dataset']:18s} {s['method']:24s} n={s['n_splits']:2d} "
              + " ".join(f"{k}={s[k]:.3f}" for k in ("nll", "rmse", "crps", "coverage", "width", "seconds")
                         if k in s))
    if args.out:
        _write(rows, meta, args.out)
    return 0


def _versions():
    out = {}
    for mod in ("ngboost", "mapie"):
        try:
            out[mod] = __import__(mod).__version__
        except ImportError:  # pragma: no cover - the baselines extra is optional
            out[mod] = None
    return out


if __name__ == "__main__":
    sys.exit(main())
