"""How the choice of calibration scenes moves a stereo model's coverage on other scenes.

Split conformal calibration guarantees coverage only on data exchangeable with the calibration
set. A stereo user calibrates on some held-out scenes and predicts on others; this benchmark
measures how far that carries. For a saved model it predicts every scene once (raw, not
calibrated), keeps per scene the errors e, U_d and tau**2 of up to ``--pixels`` valid pixels,
then for each candidate calibration set fits the risk scales and the conformal quantile exactly
as ``StereoUncertaintyPipeline.calibrate`` does (``fit_risk_scales``, ``conformal_rank``) and
prints the 95 % coverage it gives on the evaluation scenes (all their valid pixels).

It also prints each scene's own 95 % quantile of |e| / sqrt(U_d): a scene whose quantile is
above the evaluation scenes' makes their intervals too wide when calibrated on, and vice versa.

    python benchmarks/calibration_domain.py --model bayesrisk-report/model.bayesrisk \
        --data-root ../shared/data --downscale 2 --max-disp 64

Without ``--data-root`` only the bundled scenes are used. Numbers: docs/calibration.md.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from bayesrisk.calibration import conformal_rank, fit_risk_scales

EVAL = ("cones", "teddy", "tsukuba", "venus")
BUNDLED_HELD_OUT = ("Wood2",)
BUNDLED_TRAINED = ("Cloth3", "Reindeer")
REAL = ("Middlebury2006/Cloth4_half", "Middlebury2006/Midd1_half", "Middlebury2006/Rocks1_half",
        "Middlebury2006/Baby1_half", "Middlebury2006/Aloe_half", "Middlebury2005/Laundry_half",
        "Middlebury2006/Bowling1_half", "Middlebury2005/Art_half_v2")


def scene_parts(pipe, dataset, cap, seed=7):
    """{scene name: (n, 3) array of [error (px), U_d (px^2), tau^2 (px^2)]} on valid pixels."""
    out = {}
    for i in range(len(dataset)):
        s = dataset[i]
        p = pipe.predict(s["left"], s["right"], calibrated=False)
        idx = np.flatnonzero(s["valid"].numpy().ravel())
        if cap and len(idx) > cap:
            idx = np.sort(np.random.default_rng([seed, i]).choice(idx, cap, replace=False))
        err = p.disparity.ravel()[idx].astype(np.float64) - s["disparity"].numpy().ravel()[idx]
        tau2 = np.zeros(len(idx)) if p.model_uncertainty is None else p.model_uncertainty.ravel()[idx]
        out[str(s.get("name", i))] = np.column_stack([err, p.data_uncertainty.ravel()[idx], tau2])
    return out


def coverage_after(calib: np.ndarray, test: np.ndarray, level=0.95):
    """(a, b, quantile, 95 % coverage on ``test``) of a calibration on ``calib`` rows."""
    scales, _ = fit_risk_scales(calib[:, 1:], calib[:, 0] ** 2, test_level=0.05)
    scores = np.sort(np.abs(calib[:, 0]) / np.sqrt(np.maximum(calib[:, 1:] @ scales, 1e-12)))
    k = conformal_rank(len(scores), level)
    q = np.inf if k > len(scores) else scores[k - 1]
    half = q * np.sqrt(np.maximum(test[:, 1:] @ scales, 1e-12))
    return scales[0], scales[1], q, float(np.mean(np.abs(test[:, 0]) <= half))


def main(argv=None):
    from bayesrisk.stereo.datasets import BundledMiddlebury, RealScenes
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None, help="saved pipeline (default: the shipped pretrained model)")
    ap.add_argument("--data-root", default=None, help="folder holding real/ (more held-out Middlebury scenes)")
    ap.add_argument("--downscale", type=float, default=None,
                    help="downscale of the half-size calibration scenes (2 = the demo's quarter size)")
    ap.add_argument("--max-disp", type=float, default=1e4, help="ground truth at or above this is ignored")
    ap.add_argument("--pixels", type=int, default=20_000, help="pixels drawn per calibration scene")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    pipe = StereoUncertaintyPipeline.pretrained() if args.model is None else StereoUncertaintyPipeline.load(args.model)
    pipe.verbose = 0
    test = scene_parts(pipe, BundledMiddlebury(list(EVAL), max_disp=args.max_disp), cap=None)
    cands = scene_parts(pipe, BundledMiddlebury(list(BUNDLED_HELD_OUT + BUNDLED_TRAINED), max_disp=args.max_disp,
                                                downscale=args.downscale), cap=args.pixels)
    real = {}
    if args.data_root:
        real = scene_parts(pipe, RealScenes(f"{args.data_root}/real", scenes=list(REAL), max_disp=args.max_disp,
                                            downscale=args.downscale), cap=args.pixels)
    pooled_test = np.concatenate(list(test.values()))
    q95 = lambda rows: float(np.quantile(np.abs(rows[:, 0]) / np.sqrt(np.maximum(rows[:, 1], 1e-12)), 0.95))
    print(f"model: {args.model or 'shipped pretrained'}; evaluation scenes {', '.join(EVAL)}; "
          f"{time.perf_counter() - t0:.0f} s of predictions")
    print("\n| scene | role | 95 % quantile of abs(e)/sqrt(U_d) |\n|---|---|---|")
    print(f"| {', '.join(EVAL)} (pooled) | evaluation | {q95(pooled_test):.3f} |")
    roles = {**{n: "held out (bundled)" for n in BUNDLED_HELD_OUT}, **{n: "trained on (demo)" for n in BUNDLED_TRAINED}}
    for name, rows in {**cands, **real}.items():
        print(f"| {name} | {roles.get(name.split('/')[-1], 'held out (shared real)')} | {q95(rows):.3f} |")

    sets = {f"{n} only": [n] for n in list(cands) + list(real)}
    if real:
        sets["Cloth4 + Midd1 (the shipped model's calibration scenes)"] = [n for n in real if "Cloth4" in n or "Midd1" in n]
        sets["all shared held-out real scenes"] = list(real)
        sets["all shared held-out real scenes + Wood2"] = list(real) + [n for n in cands if "Wood2" in n]
    print("\n| calibration set | a | b | conformal q | 95 % coverage on the evaluation scenes |\n|---|---|---|---|---|")
    for label, names in sets.items():
        a, b, q, cov = coverage_after(np.concatenate([{**cands, **real}[n] for n in names]), pooled_test)
        print(f"| {label} | {a:.3g} | {b:.3g} | {q:.3f} | {100 * cov:.1f} % |")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
