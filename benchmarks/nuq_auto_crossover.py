"""Where NUQ's ``algorithm="auto"`` switches from the torch brute force to a KD-tree.

Times ``fit`` + ``kneighbors(k=20)`` of :class:`bayesrisk.neighbors.TorchBruteForce`
and of scikit-learn's KD-tree (:class:`bayesrisk.neighbors.SklearnNeighbors`) on
Gaussian data for a grid of (N, d), 2 000 queries from the same distribution, best of
``--repeat`` runs, and prints the ratio tree / brute (< 1: the tree is faster) and what
"auto" picks. The threshold ``AUTO_TREE_MAX_FEATURES`` in :mod:`bayesrisk.neighbors`
was set from this table (docs/algorithms.md).

Usage::

    python benchmarks/nuq_auto_crossover.py [--repeat 3] [--threads 2]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from bayesrisk.neighbors import SklearnNeighbors, TorchBruteForce, make_neighbors


def best_time(make, X, Q, k, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        make().fit(X).kneighbors(Q, k)
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 2000, 20000, 100000])
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 4, 6, 8, 16, 32, 64])
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    k = 20
    print(f"{'N':>7} {'d':>4} {'torch s':>9} {'kd_tree s':>9} {'tree/torch':>10}  auto")
    for n in args.sizes:
        for d in args.dims:
            X = rng.standard_normal((n, d))
            Q = rng.standard_normal((2000, d))
            t_b = best_time(lambda: TorchBruteForce(n_jobs=args.threads), X, Q, k, args.repeat)
            t_t = best_time(lambda: SklearnNeighbors("kd_tree", n_jobs=args.threads), X, Q, k,
                            args.repeat)
            auto = type(make_neighbors("auto", n_features=d)).__name__
            print(f"{n:>7} {d:>4} {t_b:>9.4f} {t_t:>9.4f} {t_t / t_b:>10.2f}  {auto}")


if __name__ == "__main__":
    main()
