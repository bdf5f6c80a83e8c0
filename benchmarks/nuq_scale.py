"""NUQ at scale: neighbour backends, recall, kernel-arithmetic share, memory, time vs N.

For each backend and training-set size N (d = 64, k = 20 by default) one fresh
subprocess fits ``NUQKernelRegressor(algorithm=...)`` and predicts the queries; it
reports fit and predict time, the time spent inside the neighbour search (the rest of
``predict`` is kernel arithmetic: log weights, moments, gathers), the peak RSS of the
process, and recall@k of the returned neighbour sets against the exact ones (exact torch
search on a subsample of ``--recall-queries`` queries). A final table fits
``time ~ N^a`` for every backend over the sizes run.

Data (``--data``): "clustered" (default; 64 Gaussian clusters on an 8-dimensional
subspace plus isotropic noise, like embeddings of a trained network, whose intrinsic
dimension is low) or "gaussian" (isotropic N(0, I_d), the hardest case for approximate
search). Bandwidth: the median 20-th-neighbour distance of 256 training points.

Usage::

    python benchmarks/nuq_scale.py                                 # N=1e6,1e7, 1e6 queries (hours on 2 cores)
    python benchmarks/nuq_scale.py --sizes 1e5,3e5,1e6 --queries 1e4
    python benchmarks/nuq_scale.py --backends torch,faiss-ivf --sizes 1e5 --queries 2e3
    python benchmarks/nuq_scale.py --memory-check 2e6             # peak RSS growth of predict
    python benchmarks/nuq_scale.py --memory-check 2e6 --legacy-compute   # the previous code path
    python benchmarks/nuq_scale.py --pca-study synthetic          # AUSE raw vs PCA(n) embeddings
    python benchmarks/nuq_scale.py --pca-study stereo             # same on a tiny GwcNet

sklearn trees ("kd_tree") are skipped above N = 1e6 (they degrade to brute force in 64
dimensions and are far slower than the torch search); pass ``--backends kd_tree`` to
include them at smaller N.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import warnings

import numpy as np

BACKENDS = ("torch", "faiss-flat", "faiss-ivf", "faiss-hnsw")
TREE_MAX_N = 1_000_000
NLIST = None  # IVF lists (None: FaissNeighbors default, round(4 sqrt(N)))


def make_data(n, d, n_queries, kind="clustered", seed=0):
    rng = np.random.default_rng(seed)
    if kind == "gaussian":
        X = rng.standard_normal((n, d), dtype=np.float32)
        Q = rng.standard_normal((n_queries, d), dtype=np.float32)
    else:
        basis = np.linalg.qr(rng.standard_normal((d, 8)))[0].T.astype(np.float32)  # (8, d)
        centres = 3.0 * rng.standard_normal((64, 8)).astype(np.float32)

        def draw(m):
            out = np.empty((m, d), dtype=np.float32)
            for s in range(0, m, 1 << 20):
                e = min(m, s + (1 << 20))
                z = centres[rng.integers(0, 64, e - s)] + rng.standard_normal((e - s, 8), dtype=np.float32)
                out[s:e] = z @ basis + 0.1 * rng.standard_normal((e - s, d), dtype=np.float32)
            return out

        X, Q = draw(n), draw(n_queries)
    w = rng.standard_normal(d).astype(np.float32) / np.sqrt(d)
    y = np.sin(3 * (X @ w)) + 0.1 * rng.standard_normal(n, dtype=np.float32)
    return X, y.astype(np.float64), Q


def _algorithm(name, n):
    from bayesrisk.neighbors import FaissNeighbors

    if name == "faiss-ivf":
        return FaissNeighbors("ivf", nprobe=16, nlist=NLIST, random_state=0)
    if name == "faiss-hnsw":
        return FaissNeighbors("hnsw", M=32, ef_search=64, ef_construction=80)
    return name


def worker(cfg):
    """One configuration in this process; prints one JSON line."""
    global NLIST
    NLIST = cfg.get("nlist")
    from bayesrisk.neighbors import TorchBruteForce
    from bayesrisk.nuq import NUQKernelRegressor, TruncationWarning

    warnings.simplefilter("ignore", TruncationWarning)
    n, d, nq, k = cfg["n"], cfg["d"], cfg["queries"], cfg["k"]
    X, y, Q = make_data(n, d, nq, cfg["data"])
    # bandwidth: median k-th neighbour distance of a few training points (exact)
    probe = TorchBruteForce().fit(X[: min(n, 200_000)])
    h = float(np.sqrt(np.median(probe.kneighbors(X[:256], k + 1)[0][:, -1])))
    del probe
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB
    est = NUQKernelRegressor(bandwidth=h, n_neighbors=k, prior_count=1e-3,
                             algorithm=_algorithm(cfg["backend"], n), batch_size=cfg["batch_size"],
                             device=cfg.get("device", "cpu"))
    t0 = time.perf_counter()
    est.fit(X, y)
    t_fit = time.perf_counter() - t0
    search_time = [0.0]
    inner = est.neighbors_.kneighbors

    def timed(Qs, kk):
        t = time.perf_counter()
        out = inner(Qs, kk)
        search_time[0] += time.perf_counter() - t
        return out

    est.neighbors_.kneighbors = timed
    t0 = time.perf_counter()
    res = est.predict_uncertainty(Q)
    t_pred = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    est.neighbors_.kneighbors = inner
    out = dict(cfg, bandwidth=h, fit_s=t_fit, predict_s=t_pred, search_s=search_time[0],
               outside_share=(t_pred - search_time[0]) / max(search_time[0], 1e-12),
               peak_rss_mib=rss1, rss_before_fit_mib=rss0,
               finite=bool(np.isfinite(res.model).all()))
    if cfg["backend"] not in ("torch", "brute"):
        m = min(nq, cfg["recall_queries"])
        _, got = est.neighbors_.kneighbors(Q[:m] / h, k)
        _, ref = TorchBruteForce().fit(est._X_scaled).kneighbors(Q[:m] / h, k)
        out["recall"] = float(np.mean([len(set(a) & set(b)) / k for a, b in zip(got, ref)]))
    else:
        out["recall"] = 1.0
    print("RESULT " + json.dumps(out), flush=True)


def _legacy_compute(self, X):
    """NUQ's previous ``_compute`` (for the memory comparison): float64 copy of all
    queries, a list of per-chunk results, then ``np.concatenate``."""
    from sklearn.utils.validation import check_is_fitted, validate_data

    check_is_fitted(self)
    X = validate_data(self, X, dtype=np.float64, reset=False)
    bs = self.batch_size
    parts = [self._chunk(X[s:s + bs]) for s in range(0, len(X), bs)]
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))


def memory_check(n_queries, n=2000, d=64, batch_size=10000, legacy=False):
    """Peak RSS growth of predict_uncertainty on n_queries float32 queries (this process)."""
    import types

    from bayesrisk.nuq import NUQKernelRegressor, TruncationWarning

    warnings.simplefilter("ignore", TruncationWarning)
    X, y, _ = make_data(n, d, 1)
    rng = np.random.default_rng(1)
    Q = np.empty((n_queries, d), dtype=np.float32)
    for s in range(0, n_queries, 1 << 18):
        Q[s:s + (1 << 18)] = X[rng.integers(0, n, min(1 << 18, n_queries - s))]
    est = NUQKernelRegressor(bandwidth=3.0, n_neighbors=20, batch_size=batch_size).fit(X, y)
    if legacy:
        est._compute = types.MethodType(_legacy_compute, est)
    est.predict_uncertainty(Q[:batch_size])  # warm-up (torch allocator, thread pools)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    res = est.predict_uncertainty(Q)
    dt = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    outputs = 4 * 8 * n_queries / 2**20
    old_style = (n_queries * d * 8 + 2 * 4 * 8 * n_queries) / 2**20  # float64 copy + parts + concat
    print(json.dumps({"legacy_compute": legacy, "n_queries": n_queries, "n_train": n, "d": d, "batch_size": batch_size,
                          "query_array_mib": Q.nbytes / 2**20, "peak_growth_mib": peak - before,
                          "outputs_mib": outputs, "full_float64_copy_plus_concat_mib": old_style,
                          "predict_s": dt, "finite": bool(np.isfinite(res.model).all())}))


def _median_knn_bandwidth(X, k=20):
    from bayesrisk.neighbors import TorchBruteForce

    sq = TorchBruteForce().fit(X).kneighbors(X[:256], k + 1)[0][:, -1]
    return float(np.sqrt(np.median(sq))) / 2.0


def _pca_rows(X, y, Q, yq, components, k, label):
    from sklearn.decomposition import PCA
    from sklearn.pipeline import make_pipeline

    from bayesrisk.metrics import ause_score
    from bayesrisk.nuq import NUQKernelRegressor

    rows = []
    for nc in components:
        t0 = time.perf_counter()
        if nc is None:
            h = _median_knn_bandwidth(X, k)
            est = NUQKernelRegressor(bandwidth=h, n_neighbors=k).fit(X, y)
            res = est.predict_uncertainty(Q)
            explained = None
        else:
            # bandwidth rule applied in the reduced space, then the sklearn pipeline
            h = _median_knn_bandwidth(PCA(nc, random_state=0).fit_transform(X), k)
            est = make_pipeline(PCA(nc, random_state=0),
                                NUQKernelRegressor(bandwidth=h, n_neighbors=k)).fit(X, y)
            res = est[-1].predict_uncertainty(est[:-1].transform(Q))
            explained = float(est[0].explained_variance_ratio_.sum())
        dt = time.perf_counter() - t0
        rows.append({"study": label, "n_components": nc or X.shape[1], "bandwidth": h,
                         "ause_model": ause_score(yq, res.mean, res.model),
                         "ause_total": ause_score(yq, res.mean, res.total),
                         "ause_data": ause_score(yq, res.mean, res.data),
                         "mae": float(np.mean(np.abs(yq - res.mean))), "seconds": dt,
                         "explained": explained})
    return rows


def pca_study(kind, components=(None, 64, 32, 16, 8), k=20, n_train=20000, n_query=4000):
    """AUSE of NUQ on raw vs PCA-reduced embeddings (synthetic high-d, or tiny GwcNet)."""
    from bayesrisk.nuq import TruncationWarning

    warnings.simplefilter("ignore", TruncationWarning)
    if kind == "synthetic":
        rng = np.random.default_rng(0)
        D = 256

        def embed(z, A, b, noise):
            return np.tanh(z @ A + b) + noise * rng.standard_normal((len(z), D))

        A = rng.standard_normal((4, D)) / 2.0
        b = rng.standard_normal(D) / 2.0
        z = rng.standard_normal((n_train, 4))
        zq = rng.standard_normal((n_query, 4))
        zq[: n_query // 2, 0] += 2.5  # half the queries out of the training distribution
        f = lambda z: np.sin(2 * z[:, 0]) + 0.5 * z[:, 1] ** 2
        y = f(z) + 0.1 * (1 + np.abs(z[:, 2])) * rng.standard_normal(n_train)
        yq = f(zq) + 0.1 * (1 + np.abs(zq[:, 2])) * rng.standard_normal(n_query)
        X, Q = embed(z, A, b, 0.1), embed(zq, A, b, 0.1)
        rows = _pca_rows(X, y, Q, yq, components, k, "synthetic d=256")
    else:
        import torch

        from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
        from bayesrisk.stereo.synthetic import SyntheticStereo

        torch.set_num_threads(2)
        train = SyntheticStereo(6, height=64, width=96, max_disp=32, seed=0)
        test = SyntheticStereo(3, height=64, width=96, max_disp=32, seed=100)
        pipe = StereoUncertaintyPipeline(max_disp=32, epochs=1, batch_size=2, crop_size=None,
                                         nuq_pixels_per_image=400, verbose=0).fit(train)
        X, y = pipe.nuq_train_embeddings_.astype(np.float64), pipe.nuq_train_targets_.astype(np.float64)
        Q, yq = pipe.extract_embeddings(test, pixels_per_image=400)
        comps = [c for c in components if c is None or c < X.shape[1]]
        rows = _pca_rows(X, y, Q.astype(np.float64), yq.astype(np.float64), comps, k,
                         f"GwcNet small, E={X.shape[1]}, {len(X)} train cells")
    for r in rows:
        print(json.dumps(r))
    return rows


def _num(s):
    return int(float(s))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1e6,1e7", help="comma-separated N (default 1e6,1e7)")
    p.add_argument("--queries", default="1e6")
    p.add_argument("--dim", type=int, default=64)
    p.add_argument("--k", type=int, default=20)
    p.add_argument("--backends", default=",".join(BACKENDS))
    p.add_argument("--data", choices=("clustered", "gaussian"), default="clustered")
    p.add_argument("--recall-queries", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=10000)
    p.add_argument("--device", default="cpu", help="torch device of the 'torch' search (e.g. cuda)")
    p.add_argument("--nlist", type=int, default=None, help="IVF lists (default round(4 sqrt(N)))")
    p.add_argument("--json", default=None, help="append every result as a JSON line here")
    p.add_argument("--memory-check", default=None, metavar="N_QUERIES")
    p.add_argument("--legacy-compute", action="store_true",
                   help="with --memory-check: measure NUQ's previous predict path")
    p.add_argument("--pca-study", choices=("synthetic", "stereo"), default=None,
                   help="AUSE of NUQ on raw vs PCA-reduced embeddings")
    p.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._worker:
        return worker(json.loads(args._worker))
    if args.pca_study:
        return pca_study(args.pca_study, k=args.k)
    if args.memory_check:
        return memory_check(_num(args.memory_check), batch_size=args.batch_size,
                            legacy=args.legacy_compute)
    sizes = [_num(s) for s in args.sizes.split(",")]
    results = []
    for backend in args.backends.split(","):
        for n in sizes:
            if backend in ("kd_tree", "ball_tree") and n > TREE_MAX_N:
                print(f"skip {backend} at N={n:.0e}: trees degrade to brute force in {args.dim} "
                      "dimensions and are far slower than the torch search")
                continue
            cfg = {"backend": backend, "n": n, "d": args.dim, "queries": _num(args.queries), "k": args.k,
                       "data": args.data, "recall_queries": args.recall_queries,
                       "batch_size": args.batch_size, "nlist": args.nlist, "device": args.device}
            proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--_worker",
                                   json.dumps(cfg)], capture_output=True, text=True, check=False)
            line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not line:
                print(f"{backend} N={n}: failed (rc {proc.returncode})\n{proc.stderr[-2000:]}")
                continue
            r = json.loads(line[0][7:])
            results.append(r)
            print(f"{backend:>11} N={n:>9,} fit {r['fit_s']:8.2f} s  predict {r['predict_s']:8.2f} s"
                  f"  (search {r['search_s']:8.2f} s, kernel arithmetic +{100 * r['outside_share']:4.1f} %)"
                  f"  recall@{args.k} {r['recall']:.3f}  peak RSS {r['peak_rss_mib']:7.0f} MiB", flush=True)
            if args.json:
                with open(args.json, "a") as fh:
                    fh.write(json.dumps(r) + "\n")
    print("\nscaling: predict time ~ N^a (fit over the sizes run)")
    for backend in args.backends.split(","):
        rs = [r for r in results if r["backend"] == backend]
        if len(rs) >= 2:
            a_pred = np.polyfit(np.log([r["n"] for r in rs]), np.log([r["predict_s"] for r in rs]), 1)[0]
            a_fit = np.polyfit(np.log([r["n"] for r in rs]), np.log([max(r["fit_s"], 1e-3) for r in rs]), 1)[0]
            print(f"{backend:>11}: predict a = {a_pred:.2f}, fit a = {a_fit:.2f}  "
                  + "  ".join(f"N={r['n']:.0e}: {r['predict_s']:.2f} s" for r in rs))
    return results


if __name__ == "__main__":
    main()
