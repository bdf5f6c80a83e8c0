"""StereoSGBM scored fairly (KITTI devkit hole filling) against the shipped model, same pixels.

Two stages, both printing what they measured:

- ``select``: on the *training* scenes of the shipped model (``pretrain.TRAIN_SCENES`` +
  ``BUNDLED_TRAIN_SCENES``, SGBM range ``TRAIN_SGBM_RANGE``, devkit fill) the AUSE of each SGBM
  uncertainty score: the left-right check, and the census cost / PKRN ratio at several windows,
  with and without SGBM's match mask. The tables' SGBM scores are chosen here, never on the
  evaluation scenes.
- ``compare``: on the evaluation groups of docs/pretrained.md (``pretrain.EVAL_GROUPS``: the
  val-real groups and the bundled test scenes), side by side on the same valid pixels: SGBM at
  ``--range`` (default 128, the model's range) with this project's former fill ("left": left
  neighbour, 0 at the left border) and with the devkit fill, SGBM devkit at the group's own range
  (``EVAL_GROUPS``), and the shipped model (``StereoUncertaintyPipeline.pretrained()``,
  calibrated). EPE, D1 and, for each uncertainty (ours: data part and calibrated total; SGBM:
  left-right check, PKRN), AUSE, AURC (px) and the non-normalised sparsification area (px).

- ``scenes``: per bundled test scene (cones, teddy, tsukuba, venus; range 64, as the runner's main
  table), SGBM's EPE and the AUSE of its scores, with the devkit fill and with the former fill.

Usage::

    nice -n 5 python benchmarks/sgbm_fair.py select --data-root ../shared/data
    nice -n 5 python benchmarks/sgbm_fair.py compare --data-root ../shared/data [--no-model] [--json out.json]
    nice -n 5 python benchmarks/sgbm_fair.py scenes
"""
from __future__ import annotations

import argparse
import json
import time


from bayesrisk.experiments.pretrain import (
    BUNDLED_TRAIN_SCENES, EVAL_GROUPS, TRAIN_SCENES, TRAIN_SGBM_RANGE, PretrainRecipe, group_dataset, real_sets)
from bayesrisk.stereo.evaluation import evaluate_predictor
from bayesrisk.stereo.sgbm import sgbm_predictor

#: score variants compared by ``select`` (name -> sgbm_predictor keyword arguments)
SCORES = {"lr": {"score": "lr"}}
for _measure in ("pkrn", "cost"):
    for _window in (5, 9, 15, 21):
        for _mask in (False, True):
            SCORES[f"{_measure} w{_window}{' + matched' if _mask else ''}"] = {
                "score": "pkrn", "measure": _measure, "window": _window, "matched": _mask}


def select(data_root):
    from torch.utils.data import ConcatDataset

    real, bundled = real_sets(data_root, PretrainRecipe())
    data = ConcatDataset([real, bundled])
    print(f"SGBM scores on the training scenes ({len(TRAIN_SCENES)} real + {len(BUNDLED_TRAIN_SCENES)} bundled), "
          f"range {TRAIN_SGBM_RANGE}, block 5, devkit fill; pixel-weighted AUSE / sparsification area (px) / "
          "AURC (px):\n")
    print("| score | AUSE | area (px) | AURC (px) |\n|---|---|---|---|")
    out = {}
    for name, kw in SCORES.items():
        s = evaluate_predictor(sgbm_predictor(TRAIN_SGBM_RANGE, **kw), data, curves=False).summary()
        out[name] = s
        print(f"| {name} | {s['ause_data']:.4f} | {s['area_data']:.4f} | {s['aurc_data']:.4f} |", flush=True)
    best = min(out, key=lambda k: out[k]["ause_data"])
    print(f"\nlowest AUSE: {best}")
    return out


#: the scores of the ``scenes`` stage (name -> sgbm_predictor keyword arguments)
SCENE_SCORES = {"LR-check": {"score": "lr"}, "pkrn (w 9)": {"score": "pkrn"},
                "pkrn (w 9) + matched": {"score": "pkrn", "matched": True},
                "cost (w 15) + matched": {"score": "pkrn", "measure": "cost", "window": 15, "matched": True}}


def scenes(max_disp=64):
    from bayesrisk.stereo.datasets import BundledMiddlebury

    from bayesrisk.experiments.pretrain import TEST_SCENES

    lines = ["| scene | fill | SGBM EPE (px) | " + " | ".join(SCENE_SCORES) + " |", "|---|---|---|" + "---|" * len(SCENE_SCORES)]
    out = {}
    for scene in TEST_SCENES:
        ds = BundledMiddlebury([scene], max_disp=max_disp)
        for fill in ("devkit", "left"):
            res = {name: evaluate_predictor(sgbm_predictor(max_disp, fill=fill, **kw), ds, curves=False).summary()
                   for name, kw in SCENE_SCORES.items()}
            out[f"{scene} {fill}"] = res
            first = next(iter(res.values()))
            lines.append(f"| {scene} | {fill} | {first['epe']:.3f} | "
                         + " | ".join(f"{r['ause_data']:.3f}" for r in res.values()) + " |")
    print("\n".join(lines))
    return out


def _cells(s, kind):
    return f"{s[f'ause_{kind}']:.3f} / {s[f'area_{kind}']:.3f} / {s[f'aurc_{kind}']:.3f}"


def compare(data_root, max_disp=128, with_model=True):
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    pipe = None
    if with_model:
        pipe = StereoUncertaintyPipeline.pretrained()
        pipe.verbose = 0
    results = {}
    for group, (source, scenes, group_range) in EVAL_GROUPS.items():
        ds = group_dataset(data_root, source, scenes)
        r = {"n_valid": None}
        for key, rng, fill in (("sgbm_left", max_disp, "left"), ("sgbm_devkit", max_disp, "devkit"),
                               ("sgbm_devkit_group", group_range, "devkit")):
            r[key] = evaluate_predictor(sgbm_predictor(rng, fill=fill), ds, curves=False).summary()
        r["pkrn_devkit"] = evaluate_predictor(sgbm_predictor(max_disp, fill="devkit", score="pkrn"), ds,
                                              curves=False).summary()
        if pipe is not None:
            t0 = time.perf_counter()
            r["ours"] = pipe.evaluate(ds, calibrated=True).summary()
            r["ours"]["seconds_total"] = time.perf_counter() - t0
        r["n_valid"] = r["sgbm_devkit"]["n_valid"]
        results[group] = r
        print(f"done {group} ({r['n_valid']} valid pixels)", flush=True)
    print(markdown(results, max_disp))
    return results


def markdown(results, max_disp=128) -> str:
    """The two tables of ``compare`` (accuracy; uncertainty ranking) from its result dict."""
    lines = [f"| group | valid px | shipped model EPE / D1 | SGBM {max_disp}, former fill | SGBM {max_disp}, devkit fill | "
             "SGBM devkit, group range |", "|---|---|---|---|---|---|"]

    def acc(s):
        return f"{s['epe']:.2f} / {100 * s['d1']:.1f} %"

    for group, r in results.items():
        ours = acc(r["ours"]) if "ours" in r else "–"
        rng = EVAL_GROUPS[group][2]
        lines.append(f"| {group} | {r['n_valid']} | {ours} | {acc(r['sgbm_left'])} | {acc(r['sgbm_devkit'])} | "
                     f"{acc(r['sgbm_devkit_group'])} (range {rng}) |")
    lines += ["", "Uncertainty ranking on the same pixels, AUSE / sparsification area (px) / AURC (px), lower is better "
              f"(SGBM at {max_disp}, devkit fill):", "",
              "| group | ours: data part | ours: calibrated total | SGBM: left-right check | SGBM: census PKRN | "
              "SGBM at the group range: left-right check |", "|---|---|---|---|---|---|"]
    for group, r in results.items():
        ours = [_cells(r["ours"], k) if "ours" in r else "–" for k in ("data", "total")]
        lines.append(f"| {group} | {ours[0]} | {ours[1]} | {_cells(r['sgbm_devkit'], 'data')} | "
                     f"{_cells(r['pkrn_devkit'], 'data')} | {_cells(r['sgbm_devkit_group'], 'data')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", choices=("select", "compare", "scenes"))
    parser.add_argument("--data-root", default=None, help="folder holding real/ (select, compare)")
    parser.add_argument("--range", type=int, default=128, help="compare: SGBM search range (px) of the fill columns")
    parser.add_argument("--no-model", action="store_true", help="compare: SGBM only (no shipped model)")
    parser.add_argument("--json", default=None, help="also write the measured numbers here")
    parser.add_argument("--render", default=None, metavar="JSON",
                        help="compare: print the tables of a --json file written before instead of measuring")
    args = parser.parse_args(argv)
    if args.stage == "scenes":
        out = scenes()
    elif args.data_root is None:
        parser.error(f"{args.stage} needs --data-root")
    elif args.stage == "compare" and args.render:
        from pathlib import Path

        print(markdown(json.loads(Path(args.render).read_text()), args.range))
        return 0
    elif args.stage == "select":
        out = select(args.data_root)
    else:
        out = compare(args.data_root, args.range, with_model=not args.no_model)
    if args.json:
        from pathlib import Path

        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
