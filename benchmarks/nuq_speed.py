"""NUQ speed: NUQKernelRegressor vs scikit-learn KNeighborsRegressor with RBF weights.

Both compute the same truncated Nadaraya--Watson prediction (k = 20 neighbours, RBF
weights ``exp(-d^2 / 2h^2)``, NUQ with ``prior_count=0``) on the same data in the
same run; NUQ also computes the local and model variances. Prints fit / predict
times, the speed ratio and the max abs difference of the predictions.

Two references are measured in the same run: the float32 GEMM of the same distance
products alone (the ``n_queries x (d + 1)`` by ``(d + 1) x N`` products of the torch
search's augmented rows, in 256-query blocks into a reused buffer) -- the floor of any
exact GEMM-based search -- once as before 2026-12-15 (16384-point index blocks, torch's own
threads in each ``mm``) and twice as ``TorchBruteForce`` runs (4096- and 1024-point index
blocks, the defaults of its torch and numba selections; query blocks over
``torch.get_num_threads()`` workers with one torch thread each); the fastest is the
reference. And, if faiss is installed, a raw faiss
``IndexFlatL2`` search plus the kernel sums. Printed ratios: KNN / NUQ (target >= 2) and
NUQ / GEMM (target <= 1.5).

NUQ runs as users get it (``NUQKernelRegressor`` defaults: ``TorchBruteForce`` with
``selection="auto"``, i.e. the numba selection where numba is installed and a search call
has at least ``AUTO_NUMBA_MIN_PAIRS`` pairs or the kernel is loaded; the warm-up loads it,
so every timed search takes it, as in a process that has searched once); the selection that
ran is printed, and the warm-up's first-call costs. ``--selection torch`` (or ``numba``)
times NUQ with ``algorithm=TorchBruteForce(selection=...)`` instead.

Before timing, one small warm-up run (2 000 points, 500 queries, same d) imports torch
and touches every code path; each size is then run ``--repeat`` times (default 3) and
the best time of each step is kept.

Usage::

    python benchmarks/nuq_speed.py --sizes small            # N=100k, d=64, 20k queries
    python benchmarks/nuq_speed.py --sizes large            # N=1M,  d=32, 100k queries
    python benchmarks/nuq_speed.py --sizes all --repeat 1   # one timed run per size
    python benchmarks/nuq_speed.py --sizes large --scale 0.1   # 10x fewer points/queries
    python benchmarks/nuq_speed.py --sizes small --selection torch  # the torch selection
"""
from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
from sklearn.neighbors import KNeighborsRegressor

from bayesrisk.scale.backends import run_one_thread_workers
from bayesrisk.neighbors import TorchBruteForce
from bayesrisk.nuq import NUQKernelRegressor, TruncationWarning

#: GEMM references (index block, per_worker): the one measured before 2026-12-15 (torch's
#: threads per ``mm``), and the way TorchBruteForce runs its default blocks (torch and numba)
GEMM_VARIANTS = ((16384, False), (4096, True), (1024, True))

SIZES = {
    "small": dict(n=100_000, d=64, n_queries=20_000, k=20),
    "large": dict(n=1_000_000, d=32, n_queries=100_000, k=20),
}


def make_data(n, d, n_queries, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d), dtype=np.float32).astype(np.float64)
    w = rng.standard_normal(d) / np.sqrt(d)
    y = np.sin(X @ w * 3) + 0.1 * rng.standard_normal(n)
    Q = rng.standard_normal((n_queries, d), dtype=np.float32).astype(np.float64)
    return X, y, Q


def rbf_weights(h):
    def weights(dist):
        # dist: Euclidean distances (not squared), shape (n_queries, k)
        return np.exp(-0.5 * (dist / h) ** 2)

    return weights


def gemm_baseline(X, Q, index_block, per_worker=False, query_block=256):
    """Time (s) of the float32 GEMM of the distance products alone (blocked, no selection).

    ``per_worker=False``: one loop over the blocks, torch's own threads in each ``mm``;
    ``True``: as ``TorchBruteForce`` runs, query blocks spread over ``torch.get_num_threads()``
    joblib threads with one torch thread each (its own helper), a reused buffer per worker.
    """
    import torch

    A = torch.from_numpy(np.ascontiguousarray(Q, dtype=np.float32))
    A = torch.cat([A, torch.ones(len(A), 1)], 1)
    B = torch.from_numpy(np.ascontiguousarray(X, dtype=np.float32))
    B = torch.cat([B, torch.ones(len(B), 1)], 1)
    starts = list(range(0, len(A), query_block))

    def work(my_starts):
        C = torch.empty(query_block, index_block)
        for s in my_starts:
            a = A[s:s + query_block]
            for j in range(0, len(B), index_block):
                b = B[j:j + index_block]
                torch.mm(a, b.T, out=C[:len(a), :len(b)])

    def run():
        if not per_worker:
            return work(starts)
        run_one_thread_workers(work, starts, torch.get_num_threads())

    return timed(run)[0]


def faiss_baseline(X, y, Q, k, h):
    """Time of a raw faiss flat (exact L2) search plus the RBF kernel sums, or None."""
    try:
        import faiss
    except ImportError:
        return None

    def run():
        index = faiss.IndexFlatL2(X.shape[1])
        index.add(np.ascontiguousarray(X, dtype=np.float32))
        sq, idx = index.search(np.ascontiguousarray(Q, dtype=np.float32), k)
        w = np.exp(-0.5 * np.maximum(sq, 0.0) / h ** 2)
        return (w * y[idx]).sum(1) / w.sum(1)

    return timed(run)[0]


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def make_nuq(h, k, selection):
    """NUQ as users get it (``selection="auto"``), or on a TorchBruteForce with ``selection``."""
    algorithm = "auto" if selection == "auto" else TorchBruteForce(selection=selection)
    return NUQKernelRegressor(bandwidth=h, n_neighbors=k, prior_count=0.0, algorithm=algorithm)


def run(name, n, d, n_queries, k, repeat, selection="auto"):
    X, y, Q = make_data(n, d, n_queries)
    # bandwidth ~ typical k-NN distance so the weights are neither all 1 nor all 0
    h = float(np.sqrt(d))
    print(f"\n[{name}] N={n} d={d} queries={n_queries} k={k} h={h:.3g}")
    best = {}
    for r in range(repeat):
        nuq = make_nuq(h, k, selection)
        knn = KNeighborsRegressor(n_neighbors=k, weights=rbf_weights(h))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncationWarning)
            t_fit_nuq, _ = timed(lambda: nuq.fit(X, y))
        t_pred_nuq, res = timed(lambda: nuq.predict_uncertainty(Q))
        t_fit_knn, _ = timed(lambda: knn.fit(X, y))
        t_pred_knn, pred_knn = timed(lambda: knn.predict(Q))
        diff = float(np.max(np.abs(res.mean - pred_knn)))
        times = dict(nuq_fit=t_fit_nuq, nuq_predict=t_pred_nuq,
                     knn_fit=t_fit_knn, knn_predict=t_pred_knn)
        for key, val in times.items():
            best[key] = min(best.get(key, np.inf), val)
        print(f"  run {r + 1}: NUQ fit {t_fit_nuq:.2f}s predict {t_pred_nuq:.2f}s | "
              f"KNN fit {t_fit_knn:.2f}s predict {t_pred_knn:.2f}s | max|diff| {diff:.2e}")
        assert np.all(np.isfinite(res.model)), "non-finite model uncertainty"
        t_gemm = {v: gemm_baseline(X, Q, *v) for v in GEMM_VARIANTS}
        best["gemm"] = min(best.get("gemm", np.inf), *t_gemm.values())
        t_faiss = faiss_baseline(X, y, Q, k, h)
        if t_faiss is not None:
            best["faiss"] = min(best.get("faiss", np.inf), t_faiss)
        gemm_txt = ", ".join(
            f"{t:.2f}s ({blk}-point blocks, {'1 thread per worker' if pw else 'torch threads'})"
            for (blk, pw), t in t_gemm.items())
        print(f"  run {r + 1}: float32 GEMM of the distance products {gemm_txt}"
              + ("" if t_faiss is None else f" | faiss flat + kernel sums {t_faiss:.2f}s"))
    nuq_total = best["nuq_fit"] + best["nuq_predict"]
    knn_total = best["knn_fit"] + best["knn_predict"]
    print(f"  best: NUQ {nuq_total:.2f}s (fit {best['nuq_fit']:.2f} + predict "
          f"{best['nuq_predict']:.2f}), KNeighborsRegressor {knn_total:.2f}s "
          f"(fit {best['knn_fit']:.2f} + predict {best['knn_predict']:.2f}); "
          f"speed-up x{knn_total / nuq_total:.2f}; NUQ truncation_ratio_ "
          f"{nuq.truncation_ratio_:.3g}; max|diff| {diff:.2e}; "
          f"search {type(nuq.neighbors_).__name__}"
          f"(selection_={getattr(nuq.neighbors_, 'selection_', '-')!r})")
    faiss_txt = "not installed" if "faiss" not in best else f"{best['faiss']:.2f}s"
    print(f"  best: float32 GEMM {best['gemm']:.2f}s, faiss flat + kernel sums {faiss_txt}; "
          f"KNN/NUQ x{knn_total / nuq_total:.2f} (target >= 2), "
          f"NUQ/GEMM x{nuq_total / best['gemm']:.2f} (target <= 1.5)")
    return dict(name=name, nuq=nuq_total, knn=knn_total, ratio=knn_total / nuq_total, diff=diff,
                gemm=best["gemm"], faiss=best.get("faiss"))


def warm_up(d, k, selection="auto"):
    """One small run of every measured step (torch import, thread pools, caches, the numba
    kernel's compilation or cache load); prints the time of its NUQ part."""
    X, y, Q = make_data(2000, d, 500, seed=1)
    h = float(np.sqrt(d))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncationWarning)
        t, nuq = timed(lambda: make_nuq(h, k, selection).fit(X, y))
        t += timed(lambda: nuq.predict_uncertainty(Q))[0]
    print(f"warm-up: first NUQ fit + predict in this process {t:.2f}s (2 000 points, 500 "
          f"queries; selection_={getattr(nuq.neighbors_, 'selection_', '-')!r})")
    if selection != "torch":  # too small for "auto" to pick numba: load its kernel here
        try:
            t = timed(lambda: TorchBruteForce(selection="numba").fit(X).kneighbors(Q, k))[0]
        except ImportError:
            print("warm-up: numba not installed")
        else:
            print(f"warm-up: first numba search in this process {t:.2f}s (import, kernel load "
                  "or compilation)")
    KNeighborsRegressor(n_neighbors=k, weights=rbf_weights(h)).fit(X, y).predict(Q)
    for v in GEMM_VARIANTS:
        gemm_baseline(X, Q, *v)
    faiss_baseline(X, y, Q, k, h)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", choices=["small", "large", "all"], default="small")
    parser.add_argument("--repeat", type=int, default=3, help="runs per size (best is kept)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="multiply N and the number of queries (e.g. 0.1 on a busy machine)")
    parser.add_argument("--selection", choices=["auto", "torch", "numba"], default="auto",
                        help="TorchBruteForce selection of NUQ's search (auto: the default)")
    args = parser.parse_args(argv)
    names = ["small", "large"] if args.sizes == "all" else [args.sizes]
    import torch

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"best of {args.repeat} run(s) per size after one small warm-up run")
    results = []
    for name in names:
        cfg = dict(SIZES[name])
        warm_up(cfg["d"], cfg["k"], args.selection)
        cfg["n"] = max(cfg["k"], int(cfg["n"] * args.scale))
        cfg["n_queries"] = max(1, int(cfg["n_queries"] * args.scale))
        results.append(run(name, repeat=args.repeat, selection=args.selection, **cfg))
    print("\nsize   NUQ[s]  KNN[s]  GEMM[s] faiss[s]  KNN/NUQ  NUQ/GEMM  max|diff|")
    for r in results:
        fa = "    -   " if r["faiss"] is None else f"{r['faiss']:8.2f}"
        print(f"{r['name']:<6} {r['nuq']:7.2f} {r['knn']:7.2f} {r['gemm']:7.2f} {fa}  "
              f"x{r['ratio']:6.2f}  x{r['nuq'] / r['gemm']:6.2f}   {r['diff']:.1e}")


if __name__ == "__main__":
    main()
