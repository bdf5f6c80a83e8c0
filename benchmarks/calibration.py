"""Calibration benchmark: coverage, width, NLL and CRPS of CalibratedUncertaintyRegressor vs MAPIE.

Six regression problems x seeds, at 90 % and 95 %:

- diabetes (sklearn), california (a 2000-row subsample of California housing when it is in the
  scikit-learn data cache; otherwise the offline substitute named in the table), friedman1,
  hetero (a heteroscedastic synthetic), stereo (real Middlebury embeddings of a small stereo
  network, ``benchmarks/data/stereo_embeddings.npz``, see ``make_stereo_embeddings.py``):
  random train / test splits (exchangeable);
- extrapolation: Friedman1 trained on ``x0 < 0.7``, tested on ``x0 >= 0.7`` (and, for
  reference, on held-out points of the training range).

Methods, all on the same random forest (same seed, same training rows for the split methods):
``ours split`` = ``CalibratedUncertaintyRegressor(cv="split")`` around
``BayesRiskRegressor(RandomForestRegressor, NUQKernelRegressor())`` (the library's default NUQ:
adaptive ``bandwidth="knn"``, tau^2 = sigma^2/(S + p_N); ``--nuq-bandwidth scott`` compares
Scott's rule), ``ours CV+`` (``cv=5``), MAPIE 1.x
``SplitConformalRegressor`` (absolute residual score) and ``CrossConformalRegressor(method="plus")``,
the uncalibrated base (Gaussian ``mean -+ z sqrt(U_d + tau^2)``), ``ours, data only``
(``components="data"``, the model part switched off), ``ours, no LR test``
(``test_level=None``: every part kept at its likelihood optimum), ``ours, shift hold-out``
(``bayesrisk.experimental.ShiftHoldoutCalibratedRegressor(shift_holdout=5)``: the same split, the
scales also fitted on predictions of five k-means regions of the training part, each by a model
fitted without it), and ``ours split, residual``
/ ``ours CV+, residual``: the same two calibrations around
``BayesRiskRegressor(..., nuq_target="residual")`` (NUQ on the forest's out-of-fold residuals,
model part b^2 + tau^2, its neighbours chosen by held-out error; docs/algorithms.md section 3).

Run::

    OMP_NUM_THREADS=1 nice -n 19 python3 benchmarks/calibration.py --out docs/calibration_tables.md
    OMP_NUM_THREADS=1 nice -n 19 python3 benchmarks/calibration.py --quick     # < 2 min

On a busy machine, one process per problem (``--problems NAME --save-rows rows_NAME.json``)
and then ``--from-rows rows_a.json,rows_b.json,... --out FILE`` gives the same tables; one
problem's seeds can be split as well (``--seeds 1 --first-seed K``).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scipy.stats import norm  # noqa: E402
from sklearn.datasets import fetch_california_housing, load_diabetes, load_wine, make_friedman1  # noqa: E402
from sklearn.ensemble import RandomForestRegressor  # noqa: E402
from sklearn.frozen import FrozenEstimator  # noqa: E402
from sklearn.model_selection import train_test_split  # noqa: E402
from sklearn.pipeline import make_pipeline  # noqa: E402
from sklearn.preprocessing import StandardScaler  # noqa: E402

from bayesrisk.calibration import CalibratedUncertaintyRegressor  # noqa: E402
from bayesrisk.experimental import ShiftHoldoutCalibratedRegressor  # noqa: E402
from bayesrisk.meta import BayesRiskRegressor  # noqa: E402
from bayesrisk.metrics import coverage_score, crps_score, mean_interval_width, nll_score  # noqa: E402
from bayesrisk.nuq import NUQKernelRegressor  # noqa: E402

LEVELS = (0.9, 0.95)
#: k-means regions of ``ours, shift hold-out`` (``ShiftHoldoutCalibratedRegressor(shift_holdout=...)``)
SHIFT_REGIONS = 5
STEREO_TABLE = ROOT / "benchmarks" / "data" / "stereo_embeddings.npz"


# --------------------------------------------------------------------------- problems
def _california(rng, n):
    try:
        data = fetch_california_housing(download_if_missing=False)
    except (OSError, IOError):
        # not in the scikit-learn cache and no download here: a real offline substitute
        # (wine: alcohol content regressed on the 12 other chemical measurements)
        X = load_wine().data
        return X[:, 1:], X[:, 0], "wine-alcohol (California housing not cached)"
    idx = rng.choice(len(data.target), size=min(n, len(data.target)), replace=False)
    return data.data[idx], data.target[idx], f"california ({len(idx)}-row subsample)"


def _hetero(rng, n):
    X = rng.uniform(-3, 3, size=(n, 2))
    sd = 0.2 + 0.8 * np.abs(X[:, 0])
    return X, np.sin(X[:, 0]) + 0.5 * X[:, 1] + sd * rng.normal(size=n), "hetero (synthetic)"


def _stereo(rng, n):
    if not STEREO_TABLE.exists():
        raise FileNotFoundError(
            f"{STEREO_TABLE} is missing; build it with benchmarks/make_stereo_embeddings.py")
    t = np.load(STEREO_TABLE)
    idx = rng.choice(len(t["y"]), size=min(n, len(t["y"])), replace=False)
    return t["X"][idx].astype(np.float64), t["y"][idx].astype(np.float64), \
        f"stereo embeddings ({t['X'].shape[1]}-d, Middlebury)"


def load_problem(name, seed, quick):
    """``(X, y, label, split)``; split = (train_idx, test_idx) or None for a random split."""
    rng = np.random.default_rng(seed)
    n = 600 if quick else 1500
    if name == "diabetes":
        d = load_diabetes()
        return d.data, d.target, "diabetes", None
    if name == "california":
        X, y, label = _california(rng, 2000 if not quick else 800)
        return X, y, label, None
    if name == "friedman1":
        X, y = make_friedman1(n_samples=n, noise=1.0, random_state=seed)
        return X, y, "friedman1", None
    if name == "hetero":
        X, y, label = _hetero(rng, n)
        return X, y, label, None
    if name == "stereo":
        X, y, label = _stereo(rng, n)
        return X, y, label, None
    if name == "extrapolation":
        X, y = make_friedman1(n_samples=2 * n, noise=1.0, random_state=seed)
        inside = np.flatnonzero(X[:, 0] < 0.7)
        outside = np.flatnonzero(X[:, 0] >= 0.7)
        train, test_in = train_test_split(inside, test_size=0.2, random_state=seed)
        return X, y, "extrapolation (friedman1, train x0<0.7)", (train, test_in, outside)
    raise ValueError(f"unknown problem {name!r}")


def problem_split(name, seed, quick):
    """``(X, y, label, train_idx, {domain: test_idx})``: a random 75/25 split ("test") of an
    exchangeable problem, or the extrapolation problem's training rows and its "in range" and
    "outside" test rows."""
    X, y, label, split = load_problem(name, seed, quick)
    if split is None:
        train, test = train_test_split(np.arange(len(y)), test_size=0.25, random_state=seed)
        return X, y, label, train, {"test": test}
    train, test_in, outside = split
    return X, y, label, train, {"in range": test_in, "outside": outside}


# --------------------------------------------------------------------------- methods
def make_forest(seed, quick):
    return RandomForestRegressor(n_estimators=30 if quick else 100, min_samples_leaf=3,
                                 random_state=seed, n_jobs=1)


def make_base(seed, quick, bandwidth, nuq_target="target"):
    nuq = NUQKernelRegressor() if bandwidth == "default" else NUQKernelRegressor(
        bandwidth=float(bandwidth) if bandwidth not in ("scott", "silverman") else bandwidth)
    return make_pipeline(StandardScaler(), BayesRiskRegressor(make_forest(seed, quick), nuq=nuq,
                                                              nuq_target=nuq_target, random_state=seed))


def _gaussian_interval(mean, sd, level):
    z = norm.ppf(0.5 + level / 2)
    return mean - z * sd, mean + z * sd


def _record(rows, problem, seed, method, y, intervals, mean=None, sd=None, domain="test"):
    """intervals: dict level -> (lo, hi)."""
    for level, (lo, hi) in intervals.items():
        rows.append(dict(problem=problem, seed=seed, method=method, level=level, domain=domain,
                         coverage=coverage_score(y, lo, hi), width=mean_interval_width(lo, hi),
                         nll=np.nan if sd is None else nll_score(y, mean, np.maximum(sd, 1e-12)),
                         crps=np.nan if sd is None else crps_score(y, mean, sd)))


def _ours(est, X):
    lo, hi = est.predict_interval(X, confidence_level=list(LEVELS))
    mean, sd = est.predict(X, return_std=True)
    return {c: (lo[:, j], hi[:, j]) for j, c in enumerate(LEVELS)}, mean, sd


def _mapie(est, X):
    _, pis = est.predict_interval(X)
    return {c: (pis[:, 0, j], pis[:, 1, j]) for j, c in enumerate(LEVELS)}


def run_one(problem, seed, quick, bandwidth, rows, scales):
    from mapie.regression import CrossConformalRegressor, SplitConformalRegressor

    X, y, label, train, tests = problem_split(problem, seed, quick)
    Xtr, ytr = X[train], y[train]

    ours = CalibratedUncertaintyRegressor(make_base(seed, quick, bandwidth), cv="split",
                                          calibration_size=0.25, random_state=seed).fit(Xtr, ytr)
    cal = ours.calibration_indices_
    fit_rows = np.setdiff1d(np.arange(len(ytr)), cal)
    data_only = CalibratedUncertaintyRegressor(FrozenEstimator(ours.estimator_), components="data")
    data_only.fit(Xtr[cal], ytr[cal])
    no_test = CalibratedUncertaintyRegressor(FrozenEstimator(ours.estimator_), test_level=None)
    no_test.fit(Xtr[cal], ytr[cal])
    cvplus = CalibratedUncertaintyRegressor(make_base(seed, quick, bandwidth), cv=5, interval="cv+",
                                            random_state=seed).fit(Xtr, ytr)
    shifted = ShiftHoldoutCalibratedRegressor(make_base(seed, quick, bandwidth), cv="split",
                                              calibration_size=0.25, shift_holdout=SHIFT_REGIONS,
                                              random_state=seed).fit(Xtr, ytr)
    residual = CalibratedUncertaintyRegressor(make_base(seed, quick, bandwidth, "residual"), cv="split",
                                              calibration_size=0.25, random_state=seed).fit(Xtr, ytr)
    res_cvplus = CalibratedUncertaintyRegressor(make_base(seed, quick, bandwidth, "residual"), cv=5,
                                                interval="cv+", random_state=seed).fit(Xtr, ytr)
    scales.append(dict(problem=label, seed=seed, a=ours.data_scale_, b=ours.model_scale_,
                       kept=ours.model_part_informative_,
                       b_free=no_test.model_scale_, b_shift=shifted.model_scale_,
                       b_residual=residual.model_scale_, b_res_cvplus=res_cvplus.model_scale_,
                       k_residual=int(residual.estimator_[-1].nuq_.n_neighbors)))

    m_split = SplitConformalRegressor(make_pipeline(StandardScaler(), make_forest(seed, quick)),
                                      confidence_level=list(LEVELS), prefit=False)
    m_split.fit(Xtr[fit_rows], ytr[fit_rows]).conformalize(Xtr[cal], ytr[cal])
    m_cv = CrossConformalRegressor(make_pipeline(StandardScaler(), make_forest(seed, quick)),
                                   confidence_level=list(LEVELS), method="plus", cv=5,
                                   random_state=seed).fit_conformalize(Xtr, ytr)

    for domain, idx in tests.items():
        Xt, yt = X[idx], y[idx]
        for name, est in (("ours split", ours), ("ours CV+", cvplus), ("ours, data only", data_only),
                          ("ours, no LR test", no_test), ("ours, shift hold-out", shifted),
                          ("ours split, residual", residual), ("ours CV+, residual", res_cvplus)):
            iv, mean, sd = _ours(est, Xt)
            _record(rows, label, seed, name, yt, iv, mean, sd, domain)
        res = ours.estimator_[-1].predict_uncertainty(ours.estimator_[:-1].transform(Xt))
        sd0 = np.sqrt(res.total)
        _record(rows, label, seed, "base, uncalibrated", yt,
                {c: _gaussian_interval(res.mean, sd0, c) for c in LEVELS}, res.mean, sd0, domain)
        _record(rows, label, seed, "MAPIE split", yt, _mapie(m_split, Xt), domain=domain)
        _record(rows, label, seed, "MAPIE CV+", yt, _mapie(m_cv, Xt), domain=domain)


# --------------------------------------------------------------------------- tables
def _table(header, body):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def _group(rows, **match):
    return [r for r in rows if all(r[k] == v for k, v in match.items())]


INTERVAL_METHODS = ("ours split", "ours, shift hold-out", "ours CV+", "ours split, residual",
                    "ours CV+, residual", "MAPIE split", "MAPIE CV+", "base, uncalibrated")


def coverage_tables(rows, problems):
    out = []
    for level in LEVELS:
        body = []
        for p in problems:
            cells = [p]
            ref = _group(rows, problem=p, method="MAPIE split", level=level, domain="test")
            ref_w = np.mean([r["width"] for r in ref])
            for m in INTERVAL_METHODS:
                g = _group(rows, problem=p, method=m, level=level, domain="test")
                cov = np.array([r["coverage"] for r in g]) * 100
                w = np.mean([r["width"] for r in g])
                cells.append(f"{cov.mean():.1f} ({cov.min():.1f}) / {w:.3g} ({w / ref_w:.2f})")
            body.append(cells)
        out.append(f"**{level:.0%} intervals** — coverage % mean over seeds (min) / mean width "
                   f"(width relative to MAPIE split)\n\n" + _table(["problem", *INTERVAL_METHODS], body))
    return out


def target_table(rows, problems, extrapolation=None):
    """Issue 10 coverage target on the exchangeable test sets: mean within +-1 point of nominal,
    no seed below nominal - 2. Cells: mean - nominal / min - nominal (points), and the verdict."""
    sets = [(p, "test") for p in problems]
    if extrapolation is not None:
        sets.append((extrapolation, "in range"))
    methods = ("ours split", "ours, shift hold-out", "ours CV+", "ours split, residual",
               "ours CV+, residual", "MAPIE split", "MAPIE CV+")
    body = []
    for p, domain in sets:
        for level in LEVELS:
            cells = [p if domain == "test" else f"{p}, in range", f"{level:.0%}"]
            for m in methods:
                cov = np.array([r["coverage"] for r in _group(rows, problem=p, method=m, level=level,
                                                                domain=domain)]) * 100
                dm, dlo = cov.mean() - 100 * level, cov.min() - 100 * level
                ok = abs(dm) <= 1 and dlo >= -2
                cells.append(f"{dm:+.1f} / {dlo:+.1f} {'met' if ok else '**missed**'}")
            body.append(cells)
    return ("**Coverage target** (exchangeable test sets): mean − nominal / min over seeds − nominal, "
            "in points; met = mean within ±1 and no seed below −2\n\n"
            + _table(["problem", "level", *methods], body))


def proper_table(rows, problems):
    methods = ("base, uncalibrated", "ours split", "ours, shift hold-out", "ours CV+",
               "ours split, residual", "ours CV+, residual")
    body = []
    for p in problems:
        cells = [p]
        for score in ("nll", "crps"):
            for m in methods:
                g = _group(rows, problem=p, method=m, level=LEVELS[0], domain="test")
                cells.append(f"{np.mean([r[score] for r in g]):.3f}")
        body.append(cells)
    header = ["problem"] + [f"{s} {m}" for s in ("NLL", "CRPS") for m in methods]
    return "**Gaussian NLL (nats) and CRPS (target units)** of N(mean, total), mean over seeds " \
           "(lower is better)\n\n" + _table(header, body)


def scale_table(scales, problems):
    body = []
    for p in problems:
        g = [s for s in scales if s["problem"] == p]
        def kept(key, g=g):
            sub = [s for s in g if key in s]
            return f"{sum(s[key] > 0 for s in sub)}/{len(sub)}" if sub else "n/a"
        ks = sorted({s["k_residual"] for s in g if "k_residual" in s})
        body.append([p, f"{np.median([s['a'] for s in g]):.3g}", f"{np.median([s['b'] for s in g]):.3g}",
                     f"{sum(s['kept'] for s in g)}/{len(g)}", kept("b_free"), kept("b_shift"),
                     kept("b_residual"), kept("b_res_cvplus"), ", ".join(map(str, ks)) or "n/a"])
    return "**Risk scales** of `ours split` (median over seeds; b kept = model part significant at " \
           "the LR test, b > 0; then: b > 0 at the likelihood optimum, `test_level=None`, b kept by " \
           "`ours, shift hold-out`, by `ours split, residual` and by `ours CV+, residual`, and the " \
           "n_neighbors chosen for NUQ on the residuals)\n\n" + \
        _table(["problem", "a (data)", "b (model)", "b kept", "b > 0, no LR test",
                "b kept, shift hold-out", "b kept, residual", "b kept, CV+ residual",
                "residual n_neighbors"], body)


def extrapolation_table(rows, label):
    body = []
    for domain in ("in range", "outside"):
        for m in ("ours split", "ours, shift hold-out", "ours, no LR test", "ours, data only",
                  "ours CV+", "ours split, residual", "ours CV+, residual",
                  "base, uncalibrated", "MAPIE split", "MAPIE CV+"):
            cells = [domain, m]
            for level in LEVELS:
                g = _group(rows, problem=label, method=m, level=level, domain=domain)
                cov = np.array([r["coverage"] for r in g]) * 100
                cells.append(f"{cov.mean():.1f} ({cov.min():.1f}) / {np.mean([r['width'] for r in g]):.3g}")
            body.append(cells)
    return f"**{label}**: coverage % mean (min) / mean width, with and without the model part\n\n" + \
        _table(["test points", "method", "90 %", "95 %"], body)


def _bandwidth_label(bandwidth):
    if bandwidth == "default":
        nuq = NUQKernelRegressor()
        return (f"'default' (NUQKernelRegressor(): bandwidth={nuq.bandwidth!r}, "
                f"variance_scale={nuq.variance_scale!r})")
    return repr(bandwidth)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2 seeds, smaller data and forests (< 2 min)")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds (default 5; quick 2)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="run seeds first-seed .. first-seed + seeds - 1 (to split one problem's "
                        "seeds over processes with --save-rows)")
    p.add_argument("--problems", default="diabetes,california,friedman1,hetero,stereo,extrapolation")
    p.add_argument("--nuq-bandwidth", default="default",
                   help="NUQ bandwidth on standardised features: 'default' (NUQKernelRegressor's "
                        "own default, the library default of BayesRiskRegressor), 'scott', "
                        "'silverman' or a number (e.g. 'scott' to compare with the rule-of-thumb)")
    p.add_argument("--out", default=None, help="also write the markdown tables to this file")
    p.add_argument("--save-rows", default=None,
                   help="write the raw measurements (JSON) to this file, e.g. one file per problem "
                        "run as separate processes")
    p.add_argument("--from-rows", default=None,
                   help="comma-separated JSON files of --save-rows: print their tables, run nothing")
    args = p.parse_args(argv)
    seeds = args.seeds or (2 if args.quick else 5)
    names = [s for s in args.problems.split(",") if s]
    warnings.filterwarnings("ignore", category=UserWarning)
    t0 = time.time()
    rows, scales, labels = [], [], {}
    if args.from_rows:
        for path in args.from_rows.split(","):
            saved = json.loads(Path(path).read_text())
            rows += saved["rows"]
            scales += saved["scales"]
            labels.update(saved["labels"])
        names = [n for n in names if n in labels]
        seeds = len({r["seed"] for r in rows})
        per_problem = {lab: len({r["seed"] for r in rows if r["problem"] == lab})
                       for lab in labels.values()}
        if len(set(per_problem.values())) > 1:
            seeds = "seeds per problem " + ", ".join(f"{k}: {v}" for k, v in per_problem.items())
            print(seeds, file=sys.stderr)
    for name in names if not args.from_rows else ():
        t1 = time.time()
        for seed in range(args.first_seed, args.first_seed + seeds):
            try:
                run_one(name, seed, args.quick, args.nuq_bandwidth, rows, scales)
            except FileNotFoundError as exc:
                print(f"skipping {name}: {exc}", file=sys.stderr)
                break
        if rows and rows[-1]["problem"] not in labels.values():
            labels[name] = rows[-1]["problem"]
        print(f"{name}: {time.time() - t1:.0f} s", file=sys.stderr)
    if args.save_rows:
        clean = [{k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in r.items()}
                 for r in rows]
        sc = [{k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()} for r in scales]
        Path(args.save_rows).write_text(json.dumps({"rows": clean, "scales": sc, "labels": labels}))
    exch = [labels[n] for n in names if n in labels and n != "extrapolation"]
    parts = [
        f"Command: `python3 benchmarks/calibration.py {' '.join(argv if argv is not None else sys.argv[1:])}`; "
        f"{seeds if isinstance(seeds, str) else f'{seeds} seeds'}; machine: {platform.machine()} {platform.processor() or ''} "
        f"({platform.python_implementation()} {platform.python_version()}); "
        f"NUQ bandwidth {_bandwidth_label(args.nuq_bandwidth)}; wall time {time.time() - t0:.0f} s.",
        *coverage_tables(rows, exch),
        target_table(rows, exch, labels.get("extrapolation")),
        proper_table(rows, exch),
        scale_table(scales, [*exch, *([labels["extrapolation"]] if "extrapolation" in labels else [])]),
    ]
    if "extrapolation" in labels:
        parts.append(extrapolation_table(rows, labels["extrapolation"]))
    text = "\n\n".join(parts) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
