"""The network's left-right disagreement as a model part, end to end on a finalized model (issue 26).

``StereoUncertaintyPipeline(left_right=True)`` adds to NUQ's model map a second estimate of the
excess risk: half the squared disagreement of the network with itself on the mirrored pair,
averaged over a box (:mod:`bayesrisk.stereo.left_right`). This script measures it the way a user
runs it: the model file (default: the shipped one) as it is (NUQ's map only, its own
calibration), then with ``left_right=True`` calibrated (the shipped score exponent) for every box
side of ``--windows`` on the left-right calibration set (``--calibration real+street``, the
default: ``pretrain.CALIBRATION_SCENES`` and the procedural street scenes
``pretrain.CALIBRATION_STREET``; ``real``: the two real calibration scenes alone). The side is
chosen by the Gaussian NLL of a calibration (its ``calibration_["nll"]``), never by the
evaluation groups: on the real calibration scenes (``--window-set real``, the default: the box
is a property of the map on real images; the street scenes, smooth and large, prefer ever
larger boxes) or on the ``--calibration`` set itself (``--window-set calibration``). The
chosen side is then evaluated with NUQ's map and the left-right map (``nuq + left-right``), with
the left-right map alone (``model_uncertainty=None``) and with NUQ's map and the left-right map
calibrated on the other calibration set, beside the file as it is, on every evaluation group
of ``pretrain.EVAL_GROUPS`` (val-real groups and the bundled test scenes).

Per group: EPE; AUSE of a random ranking, of the data part, of the raw model part (the mean of
the parts, before calibration) and of the calibrated model part and total; total / data; the
scales; the 95 % coverage of the calibrated interval; the mean calibrated parts (px**2); seconds
per pair (predict with its uncertainty; the left-right map costs a second network pass).

Run (about 25 min on 2 cores)::

    OMP_NUM_THREADS=2 python3 benchmarks/stereo_left_right.py --data-root ../shared/data \\
        --windows 9,15,25,41 --out docs/left_right_tables.md
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayesrisk.metrics import ause_score  # noqa: E402

WINDOWS = (1, 5, 9, 15, 25, 41)


def group_rows(pipe, data_root, label):
    """One row per evaluation group of a calibrated ``pipe`` (module doc)."""
    from bayesrisk.experiments.pretrain import EVAL_GROUPS, group_dataset

    cal = pipe.calibration_
    rows = []
    for group, (source, scenes, _) in EVAL_GROUPS.items():
        ds = group_dataset(data_root, source, scenes)
        acc, weights, seconds = {k: [] for k in ("random", "data", "raw", "model", "total", "cov", "ud", "um")}, [], []
        epe = []
        for i in range(len(ds)):
            s = ds[i]
            t0 = time.perf_counter()
            pred = pipe.predict(s["left"], s["right"])
            seconds.append(time.perf_counter() - t0)
            v = np.asarray(s["valid"], bool)
            gt, disp = np.asarray(s["disparity"], np.float64)[v], pred.disparity[v].astype(np.float64)
            ud, um = pred.data_uncertainty[v], pred.model_uncertainty[v]
            raw = (pred.raw_model_uncertainty if pred.raw_model_uncertainty is not None else pred.model_uncertainty)[v]
            acc["random"].append(ause_score(gt, disp, np.random.default_rng(0).random(v.sum())))
            acc["data"].append(ause_score(gt, disp, ud))
            acc["raw"].append(ause_score(gt, disp, raw))
            acc["model"].append(ause_score(gt, disp, um) if np.any(um > 0) else float("nan"))
            acc["total"].append(ause_score(gt, disp, ud + um))
            acc["cov"].append(float(np.mean((pred.lower[v] <= gt) & (gt <= pred.upper[v]))))
            acc["ud"].append(float(np.mean(ud)))
            acc["um"].append(float(np.mean(um)))
            epe.append(float(np.mean(np.abs(disp - gt))))
            weights.append(int(v.sum()))
        w = np.asarray(weights, float) / np.sum(weights)
        row = {k: float(np.dot(w, vals)) for k, vals in acc.items()}
        rows.append(dict(row, epe=float(np.dot(w, epe)), seconds=float(np.median(seconds)), group=group, variant=label,
                         a=cal["data_scale"], b=cal.get("model_scales") or [cal["model_scale"]]))
    return rows


def markdown(rows) -> str:
    lines = ["| variant | group | EPE (px) | AUSE random | AUSE data | AUSE model (raw) | AUSE model (calibrated) | "
             "AUSE total | total / data | raw model / random | a | b (per model part) | 95 % coverage | "
             "mean a·U_d (px²) | mean b·U_m (px²) | s per pair |", "|" + "---|" * 16]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['group']} | {r['epe']:.3f} | {r['random']:.3f} | {r['data']:.3f} | "
                     f"{r['raw']:.3f} | {r['model']:.3f} | {r['total']:.3f} | {r['total'] / r['data']:.3f} | "
                     f"{r['raw'] / r['random']:.2f} | {r['a']:.3g} | {' / '.join(f'{b:.3g}' for b in r['b'])} | "
                     f"{100 * r['cov']:.1f} | {r['ud']:.3g} | {r['um']:.3g} | {r['seconds']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="pretrained", help="'pretrained' or a model file")
    parser.add_argument("--data-root", default=str(ROOT.parent / "shared" / "data"))
    parser.add_argument("--windows", default=",".join(map(str, WINDOWS)), help="box sides to choose among (odd px)")
    parser.add_argument("--calibration", default="real+street", choices=("real+street", "real"),
                        help="calibration set of the left-right variants (module doc)")
    parser.add_argument("--window-set", default="real", choices=("real", "calibration"),
                        help="the set whose calibration NLL chooses the box side: the real calibration scenes "
                             "(default) or the --calibration set (module doc)")
    parser.add_argument("--out", default=None, help="write the markdown report here")
    args = parser.parse_args(argv)
    from bayesrisk.experiments.pretrain import (SHIPPED_SCORE_EXPONENT, PretrainRecipe, calibration_set,
                                                left_right_calibration_set)
    from bayesrisk.stereo import StereoUncertaintyPipeline

    base = (StereoUncertaintyPipeline.pretrained() if args.model == "pretrained"
            else StereoUncertaintyPipeline.load(args.model))
    base.set_params(verbose=0)
    sets = {"real+street": left_right_calibration_set(args.data_root, PretrainRecipe()),
            "real": calibration_set(args.data_root, PretrainRecipe())}
    cal_set = sets[args.calibration]
    other = next(k for k in sets if k != args.calibration)
    window_set = sets["real"] if args.window_set == "real" else cal_set
    choice = ["| box side (px) | calibration NLL (nats per pixel) | a | b (NUQ / left-right) |", "|---|---|---|---|"]
    fitted = {}
    for w in (int(v) for v in args.windows.split(",")):
        t0 = time.perf_counter()
        pipe = copy.deepcopy(base).set_params(left_right=True, left_right_window=w)
        pipe.calibrate(window_set, score_exponent=SHIPPED_SCORE_EXPONENT)
        fitted[w] = pipe
        cal = pipe.calibration_
        choice.append(f"| {w} | {cal['nll']:.4f} | {cal['data_scale']:.3g} | "
                      f"{' / '.join(f'{b:.3g}' for b in cal['model_scales'])} |")
        print(f"  window {w}: NLL {cal['nll']:.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    best = min(fitted, key=lambda w: fitted[w].calibration_["nll"])

    def calibrated(dataset, **params):
        if dataset is window_set and not params:
            return fitted[best]
        pipe = copy.deepcopy(base).set_params(left_right=True, left_right_window=best, **params)
        return pipe.calibrate(dataset, score_exponent=SHIPPED_SCORE_EXPONENT)

    rows = []
    for label, pipe in (("as shipped (NUQ's map)", base), (f"nuq + left-right (box {best})", calibrated(cal_set)),
                        (f"left-right alone (box {best})", calibrated(cal_set, model_uncertainty=None)),
                        (f"nuq + left-right (box {best}), calibrated on the {other} set", calibrated(sets[other]))):
        t0 = time.perf_counter()
        rows += group_rows(pipe, args.data_root, label)
        print(f"  {label}: {time.perf_counter() - t0:.0f} s", flush=True)
    report = (f"Box side chosen by the calibration NLL on the {args.window_set} set: **{best} px** (the table below; "
              f"calibration set {args.calibration}: "
              f"{', '.join(cal_set.names)}; the {other} set: {', '.join(sets[other].names)}; score exponent "
              f"{SHIPPED_SCORE_EXPONENT}).\n\n" + "\n".join(choice)
              + "\n\n" + markdown(rows) + "\n")
    print(report)
    if args.out:
        header = (f"Generated by `benchmarks/stereo_left_right.py --windows {args.windows} --calibration "
                  f"{args.calibration} --window-set {args.window_set}` on model `{args.model}`.\n\n")
        Path(args.out).write_text(header + report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
