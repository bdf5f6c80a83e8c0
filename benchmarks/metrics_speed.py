"""Speed of bayesrisk.metrics.ause_score (target: 10**7 pixels in under 2 s).

Run from the repository root::

    python benchmarks/metrics_speed.py            # full: 10**7 pixels, naive reference on 10**6
    python benchmarks/metrics_speed.py --quick    # 10**6 / 10**5 for a smoke test

Prints wall times of (a) one image of n pixels, (b) the same pixels as 50 images with
``groups`` (the paper's per-image protocol), (c) float32 inputs, and a naive per-step
reference (one boolean selection per sparsification step, ties removed in expectation)
on n/10 pixels, with its speed ratio and the largest disagreement of the two curves.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bayesrisk.metrics import ause_score, sparsification_curve

TARGET_S = 2.0


def naive_curves(err, unc, n_steps=100):
    """Reference: for each step, select the kept pixels with a comparison against the
    cut-off uncertainty (O(n) per step, O(n log n) for the single sort)."""
    n = err.size
    u_sorted = np.sort(unc)
    e_sorted = np.sort(err)
    curve, oracle = np.empty(n_steps), np.empty(n_steps)
    for i in range(n_steps):
        k = n - int(np.floor(round(i / n_steps * n, 9)))
        for key, key_sorted, out in ((unc, u_sorted, curve), (err, e_sorted, oracle)):
            v = key_sorted[k - 1]
            below = key < v
            tied = key == v
            n_below = np.count_nonzero(below)
            out[i] = (err[below].sum() + (k - n_below) / np.count_nonzero(tied)
                      * err[tied].sum()) / k
    scale = err.mean()
    return curve / scale, oracle / scale


def timed(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def make_data(n, seed=0):
    rng = np.random.default_rng(seed)
    y = rng.uniform(1, 192, n)
    scale = rng.gamma(2.0, 0.5, n)  # heteroscedastic error
    pred = y + rng.normal(size=n) * scale
    unc = scale ** 2 + rng.random(n)  # an informative but imperfect uncertainty (variance)
    return y, pred, unc


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10**6 pixels instead of 10**7")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = parser.parse_args()
    n = 10 ** 6 if args.quick else 10 ** 7
    n_images = 50
    y, pred, unc = make_data(n)
    groups = np.repeat(np.arange(n_images), n // n_images)

    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",) * 3
    print(f"cpus={os.cpu_count()}  load average={load}  numpy={np.__version__}")
    t1, a1 = timed(lambda: ause_score(y, pred, unc), args.repeat)
    print(f"ause_score, 1 image of {n:.0e} px (float64):     {t1:6.3f} s   AUSE={a1:.6f}")
    t2, a2 = timed(lambda: ause_score(y, pred, unc, groups=groups), args.repeat)
    label = f"{n_images} images x {n // n_images} px (groups):"
    print(f"ause_score, {label:<36}{t2:6.3f} s   AUSE={a2:.6f}")
    y32, p32, u32 = (v.astype(np.float32) for v in (y, pred, unc))
    t3, a3 = timed(lambda: ause_score(y32, p32, u32), args.repeat)
    print(f"ause_score, 1 image of {n:.0e} px (float32):     {t3:6.3f} s   AUSE={a3:.6f}")
    worst = max(t1, t2, t3)
    print(f"target < {TARGET_S:.1f} s: {'met' if worst < TARGET_S else 'MISSED'} "
          f"(slowest {worst:.3f} s)")

    m = n // 10
    ys, ps, us = y[:m], pred[:m], unc[:m]
    err = np.abs(ps - ys)
    tn, (c_ref, o_ref) = timed(lambda: naive_curves(err, us), 1)
    tf, res = timed(lambda: sparsification_curve(ys, ps, us), args.repeat)
    diff = max(np.max(np.abs(res.curve - c_ref)), np.max(np.abs(res.oracle - o_ref)))
    print(f"naive per-step reference on {m:.0e} px:           {tn:6.3f} s")
    print(f"vectorised sparsification_curve on {m:.0e} px:    {tf:6.3f} s   "
          f"speed-up x{tn / tf:.0f}, max |difference| {diff:.1e}")


if __name__ == "__main__":
    main()
