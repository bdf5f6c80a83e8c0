"""Latency of the shipped model's ``predict`` on one KITTI-size pair, stage by stage (issue 23).

Loads ``StereoUncertaintyPipeline.pretrained()`` (or ``--model PATH``) and times, as medians of
``--repeats`` runs in this process:

- **model load**: the whole ``load``, split into the checked file read (``torch.load`` + checksum),
  the payload schema check, building the network, the NUQ stage (``NUQKernelRegressor.fit``:
  the bandwidth rule and the neighbour-index build, or the restore of a stored index) and the
  rest; ``--resave`` also loads the same model after ``save`` to a temporary file (a file written
  by this version: with a stored NUQ index where the version stores one), so the old and the new
  file format are timed in the same run;
- **predict** (``calibrated=True``, the default) split into: image to tensor (``image_pair``),
  the ``inference_scale="auto"`` probe (a coarse forward at ``AUTO_PROBE_SCALE`` of the size + PMF mean
  + a quantile; timed apart
  from the final forward), the network forward at the chosen scale, the data map (the data
  strategy: PMF point estimate + its expected squared error), the NUQ model map
  (``NUQMaps.tau2``: projection, NUQ search, upsampling; of which ``predict_uncertainty``, the
  NUQ search and kernel sums), the calibrated interval (``calibrated_maps``), the conversion to
  numpy (``StereoPrediction.from_tensors``) and the rest;
- **predict_disparity** (network + point estimate);
- peak resident memory of this process (``resource.getrusage``, after all runs);
- with ``--cli``: ``python -m bayesrisk predict LEFT RIGHT --out TMP`` end to end (wall time of
  the subprocess, median of ``--cli-repeats``; peak RSS of the children), and ``python -c "import
  bayesrisk.stereo.pipeline"`` (interpreter start + imports) for reference.

Measuring only: the stages are timed by wrapping attributes of the library's modules and classes
in this process (``time.perf_counter`` around the original callable; the wrappers are installed
after the load and removed before exit). The benchmark imports public names, plus those internal
attributes for wrapping; an attribute that does not exist in the checked-out version is skipped
(its time stays in "rest"), so the same script times an older checkout (``PYTHONPATH=...``) for a
before/after comparison on the same machine state.

``--inference-path fast`` times the pipeline with ``inference_path="fast"``; ``both`` times it and
the reference alternately in one process (each repeat: predict of each, then predict_disparity of
each), prints the per-repeat ratios fast / reference and the largest differences between the two
paths' maps on the pair and the bundled ``cones`` (the tolerance of the fast path).

``--maps OUT.npz`` writes the prediction maps (KITTI pair and the bundled Middlebury ``cones``)
for a tolerance check; ``--compare REF.npz`` prints the largest differences to such a file.

Usage::

    python benchmarks/predict_latency.py --repeats 5 --cli --resave
    PYTHONPATH=/path/to/other/checkout python benchmarks/predict_latency.py --repeats 5   # same script, older code
    python benchmarks/predict_latency.py --repeats 1 --maps after.npz --compare before.npz
    python benchmarks/predict_latency.py --threads 1 --repeats 5 --load-repeats 1 --inference-path both

Targets (issue 23, 2-core CPU, quiet machine): predict <= 1.2 s, predict_disparity <= 1.0 s,
CLI end to end <= 3 s, model load <= 0.5 s, peak memory <= 800 MB.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

KITTI = ("real/KITTI2012/000070_10/colored_0/000070_10.png", "real/KITTI2012/000070_10/colored_1/000070_10.png")


def _find_data_root():
    here = Path(__file__).resolve().parent
    for cand in (here.parent.parent / "shared" / "data", here.parent / "shared" / "data",
                 Path("/work/shared/data")):
        if (cand / KITTI[0]).is_file():
            return cand
    return None


def _load_pair(args):
    from bayesrisk.stereo.io import read_image

    if args.left:
        return read_image(args.left), read_image(args.right), f"{args.left}"
    root = _find_data_root()
    if root is not None:
        return read_image(root / KITTI[0]), read_image(root / KITTI[1]), "KITTI 2012 000070_10"
    # no shared data: a 1242x375 crop of a bundled scene, tiled horizontally
    import bayesrisk.stereo as st
    folder = Path(st.__file__).parent / "data" / "middlebury" / "cones"
    left, right = read_image(folder / "im2.png"), read_image(folder / "im6.png")
    reps = -(-1242 // left.shape[1])
    return (np.tile(left, (1, reps, 1))[:375, :1242], np.tile(right, (1, reps, 1))[:375, :1242],
            "bundled cones tiled to 1242x375")


def _cones():
    import bayesrisk.stereo as st
    from bayesrisk.stereo.io import read_image
    folder = Path(st.__file__).parent / "data" / "middlebury" / "cones"
    return read_image(folder / "im2.png"), read_image(folder / "im6.png")


class Timers:
    """Named accumulators of wall time; ``wrap`` puts a timing wrapper on an attribute."""

    def __init__(self):
        self.acc, self.active, self._undo, self.depth = {}, True, [], {}

    def reset(self):
        self.acc = {}

    def wrap(self, owner, attr, name, *, skip_if=None):
        """Time ``owner.attr`` (module, class or instance attribute) as ``name``; False if absent."""
        if not hasattr(owner, attr):
            return False
        original = getattr(owner, attr)                      # bound, for instances and classmethods
        own = vars(owner)
        had_own, raw = attr in own, own.get(attr)
        timers = self

        def timed(*a, **k):
            if not timers.active or (skip_if is not None and skip_if()):
                return original(*a, **k)
            timers.depth[name] = timers.depth.get(name, 0) + 1
            t0 = time.perf_counter()
            try:
                return original(*a, **k)
            finally:
                timers.depth[name] -= 1
                if timers.depth[name] == 0:
                    timers.acc[name] = timers.acc.get(name, 0.0) + time.perf_counter() - t0

        if isinstance(owner, type) and isinstance(raw, (classmethod, staticmethod)):
            wrapped = staticmethod(timed)                    # `original` is already bound
        else:
            wrapped = timed                                  # a function binds as a method on a class
        setattr(owner, attr, wrapped)
        self._undo.append((owner, attr, had_own, raw))
        return True

    def inside(self, name):
        return self.depth.get(name, 0) > 0

    def restore(self):
        for owner, attr, had_own, raw in reversed(self._undo):
            if had_own:
                setattr(owner, attr, raw)
            else:
                delattr(owner, attr)
        self._undo = []


def time_load(model, repeats, label):
    """Median seconds of load and of its parts (wrappers on bayesrisk.stereo.model_file)."""
    import bayesrisk.stereo.model_file as mf
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.stereo import StereoUncertaintyPipeline

    t = Timers()
    t.wrap(mf, "load_checked", "file read")
    t.wrap(mf, "check_payload", "schema check")
    t.wrap(mf, "_network", "network build")
    # the NUQ stage: model_file._restore_nuq where it exists (a stored fit state restored, or a
    # refit for files without one), else NUQKernelRegressor.fit (older versions: always a refit)
    if not t.wrap(mf, "_restore_nuq", "NUQ stage (stored state restored, else refit)"):
        t.wrap(NUQKernelRegressor, "fit", "NUQ stage (refit: bandwidth search + index build)")
    rows = []
    pipe = None
    for _ in range(repeats):
        t.reset()
        t0 = time.perf_counter()
        pipe = (StereoUncertaintyPipeline.pretrained() if model == "pretrained"
                else StereoUncertaintyPipeline.load(model))
        total = time.perf_counter() - t0
        rows.append(dict(t.acc, total=total))
    t.restore()
    return pipe, _medians(rows, label)


def _medians(rows, label):
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    med = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in keys}
    med["rest"] = float(np.median([r["total"] - sum(v for k, v in r.items() if k != "total") for r in rows]))
    med["_label"] = label
    return med


def time_predict(pipes, left, right, repeats):
    """Medians of predict's stages and of predict_disparity, per pipeline of ``pipes`` (label ->
    pipeline): the pipelines alternate within each repeat, so each is timed on the same machine
    state as the others. Returns ({label: (predict medians, predict_disparity medians, scale)},
    torch threads)."""
    import torch

    import bayesrisk.stereo.pipeline as pipe_mod
    import bayesrisk.stereo.uncertainty as unc
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.stereo.prediction import StereoPrediction

    t = Timers()
    t.wrap(pipe_mod, "image_pair", "image to tensor")
    for pipe in pipes.values():
        t.wrap(pipe, "_resolve_scale", "auto-scale probe")
        t.wrap(pipe, "_forward", "network forward", skip_if=lambda: t.inside("auto-scale probe"))
    t.wrap(unc.DataUncertainty, "__call__", "data map (point + variance)")
    t.wrap(unc.DataUncertainty, "point", "point estimate (predict_disparity)")
    t.wrap(unc.NUQMaps, "tau2", "NUQ model map")
    t.wrap(NUQKernelRegressor, "predict_uncertainty", "  of which NUQ search + kernel sums")
    t.wrap(pipe_mod, "pmf_interval", "PMF interval (uncalibrated only)")
    t.wrap(pipe_mod, "calibrated_maps", "calibrated interval")
    t.wrap(pipe_mod, "maps_to_input", "maps back to input size")
    t.wrap(StereoPrediction, "from_tensors", "to numpy (from_tensors)")
    for pipe in pipes.values():                                     # warm-up (and the fast path's copy)
        pipe.predict(left, right)
        pipe.predict_disparity(left, right)
    rows = {label: ([], [], None) for label in pipes}
    for _ in range(repeats):
        for label, pipe in pipes.items():
            pred_rows, disp_rows, _ = rows[label]
            t.reset()
            t0 = time.perf_counter()
            pred = pipe.predict(left, right)
            pred_rows.append(dict(t.acc, total=time.perf_counter() - t0))
            rows[label] = (pred_rows, disp_rows, pred.inference_scale)
        for label, pipe in pipes.items():
            t.reset()
            t0 = time.perf_counter()
            pipe.predict_disparity(left, right)
            rows[label][1].append(dict(t.acc, total=time.perf_counter() - t0))
    t.restore()
    sub = "  of which NUQ search + kernel sums"
    out = {}
    for label, (pred_rows, disp_rows, scale) in rows.items():
        for r in pred_rows:  # nested: not part of the sum of the stages
            r["_nested"] = r.pop(sub, 0.0)
        med = _medians(pred_rows, "predict")
        med[sub] = med.pop("_nested")
        med["rest"] = float(np.median([r["total"] - sum(v for k, v in r.items() if k not in ("total", "_nested"))
                                       for r in pred_rows]))
        med["_runs"] = [r["total"] for r in pred_rows]
        disp = _medians(disp_rows, "predict_disparity")
        disp["_runs"] = [r["total"] for r in disp_rows]
        out[label] = (med, disp, scale)
    return out, torch.get_num_threads()


def _pipelines(pipe, path):
    """label -> pipeline for ``--inference-path``: the loaded one, or it and a copy sharing its
    network with the other ``inference_path`` (older versions without the parameter: the loaded one)."""
    import copy

    if "inference_path" not in pipe.get_params(deep=False):
        if path != "reference":
            raise SystemExit(f"--inference-path {path}: this bayesrisk has no inference_path parameter")
        return {"reference": pipe}
    out = {}
    for label in (("reference", "fast") if path == "both" else (path,)):
        p = copy.copy(pipe)
        p.set_params(inference_path=label)
        out[label] = p
    return out


def time_cli(left_path, right_path, repeats, env):
    """Median wall time of the CLI predict on a pair (and of the bare imports)."""
    walls, imports = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import bayesrisk.stereo.pipeline"], check=True, env=env)
            imports.append(time.perf_counter() - t0)
            out = Path(tmp) / f"run{i}"
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "bayesrisk", "predict", str(left_path), str(right_path),
                                   "--out", str(out)], capture_output=True, text=True, env=env)
            walls.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"CLI failed (rc {proc.returncode})")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return float(np.median(walls)), float(np.median(imports)), peak, walls


def _maps(pred):
    return {"disparity": pred.disparity, "data": pred.data_uncertainty, "model": pred.model_uncertainty,
            "raw_model": pred.tau2, "lower": pred.lower, "upper": pred.upper}


def _print_table(title, med, order=None):
    print(f"\n{title}")
    print(f"| {'stage':<44} | {'median s':>9} |")
    print(f"|{'-' * 46}|{'-' * 11}|")
    keys = [k for k in (order or med) if k in med and not k.startswith("_") and k not in ("total", "rest")]
    keys += [k for k in med if k not in keys and not k.startswith("_") and k not in ("total", "rest")]
    for k in keys:
        print(f"| {k:<44} | {med[k]:>9.3f} |")
    print(f"| {'rest':<44} | {med['rest']:>9.3f} |")
    print(f"| {'**total**':<44} | {med['total']:>9.3f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="pretrained", help="'pretrained' or a model file")
    p.add_argument("--left", default=None)
    p.add_argument("--right", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--load-repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's own)")
    p.add_argument("--inference-path", default="reference", choices=("reference", "fast", "both"),
                   help="the pipeline's inference_path; 'both' times the two alternately in one run and "
                        "prints their ratios and the differences of their maps")
    p.add_argument("--resave", action="store_true",
                   help="also time loading the model re-saved by this version (new file format)")
    p.add_argument("--cli", action="store_true", help="also time `python -m bayesrisk predict` end to end")
    p.add_argument("--cli-repeats", type=int, default=3)
    p.add_argument("--maps", default=None, help="write the maps (pair + bundled cones) to this .npz")
    p.add_argument("--compare", default=None, help="print the largest differences to the maps in this .npz")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    import torch
    import bayesrisk
    from bayesrisk.stereo import StereoUncertaintyPipeline  # noqa: F401
    import bayesrisk.stereo.pipeline  # noqa: F401
    import_s = time.perf_counter() - t0
    if args.threads:
        torch.set_num_threads(args.threads)
    load1 = os.getloadavg()
    print(f"bayesrisk {bayesrisk.__version__} from {Path(bayesrisk.__file__).parent}; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; {os.cpu_count()} CPUs; load average {load1[0]:.2f} "
          f"{load1[1]:.2f} {load1[2]:.2f}; imports in this process {import_s:.2f} s")

    pipe, load_med = time_load(args.model, args.load_repeats, "load")
    pipe.verbose = 0
    loads = [("model load (" + ("shipped file" if args.model == "pretrained" else args.model) + ")", load_med)]
    if args.resave:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "resaved.bayesrisk"
            pipe.save(path)
            _, med2 = time_load(str(path), args.load_repeats, "load (re-saved)")
            loads.append(("model load (re-saved by this version)", med2))
    left, right, what = _load_pair(args)
    print(f"pair: {what}, {left.shape[1]}x{left.shape[0]}")
    pipes = _pipelines(pipe, args.inference_path)
    timed, threads = time_predict(pipes, left, right, args.repeats)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    for title, med in loads:
        _print_table(f"{title}, median of {args.load_repeats}", med)
    for label, (pred_med, disp_med, scale) in timed.items():
        _print_table(f"[{label}] predict (calibrated), median of {args.repeats}; inference scale chosen {scale:.3g}",
                     pred_med)
        _print_table(f"[{label}] predict_disparity, median of {args.repeats}", disp_med)
    if len(timed) == 2:
        (la, (pa, da, _)), (lb, (pb, db, _)) = timed.items()
        for call, a, b in (("predict", pa, pb), ("predict_disparity", da, db)):
            ratios = np.array(b["_runs"]) / np.array(a["_runs"])
            print(f"\n{call}: {lb} / {la} per repeat (alternating runs): {', '.join(f'{r:.3f}' for r in ratios)}; "
                  f"median {np.median(ratios):.3f}")
        for stage in ("auto-scale probe", "network forward", "data map (point + variance)"):
            if stage in pa and stage in pb:
                print(f"  {stage}: {pa[stage]:.3f} -> {pb[stage]:.3f} s (ratio of medians {pb[stage] / pa[stage]:.3f})")
        print("\nmaps of the two paths (max abs | max abs / max |reference| | mean abs | pixels > 0.5 px):")
        for tag, (lft, rgt) in (("pair", (left, right)), ("cones", _cones())):
            ma, mb = _maps(pipes[la].predict(lft, rgt)), _maps(pipes[lb].predict(lft, rgt))
            ma["predict_disparity"] = pipes[la].predict_disparity(lft, rgt)
            mb["predict_disparity"] = pipes[lb].predict_disparity(lft, rgt)
            for k in ma:
                if ma[k] is None:
                    continue
                x, y = ma[k].astype(np.float64), mb[k].astype(np.float64)
                d = np.abs(x - y)
                print(f"  {tag + '/' + k:<28} {d.max():.3g} | {d.max() / max(np.abs(x).max(), 1e-300):.3g} | "
                      f"{d.mean():.3g} | {int((d > 0.5).sum())}")
    print(f"\npeak RSS of this process: {peak:.0f} MiB")
    first = next(iter(timed.values()))
    result = {"load": [m for _, m in loads], "predict": first[0], "predict_disparity": first[1],
              "inference_scale": first[2], "threads": threads, "peak_rss_mib": peak, "pair": what,
              "paths": {label: {"predict": v[0], "predict_disparity": v[1], "inference_scale": v[2]}
                        for label, v in timed.items()}}
    pipe = next(iter(pipes.values()))

    if args.cli:
        root = _find_data_root()
        if args.left:
            lp, rp = args.left, args.right
        elif root is not None:
            lp, rp = root / KITTI[0], root / KITTI[1]
        else:
            import bayesrisk.stereo as st
            folder = Path(st.__file__).parent / "data" / "middlebury" / "cones"
            lp, rp = folder / "im2.png", folder / "im6.png"
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(Path(bayesrisk.__file__).parent.parent)]
                                            + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        wall, imp, cpeak, walls = time_cli(lp, rp, args.cli_repeats, env)
        print(f"\nCLI `python -m bayesrisk predict LEFT RIGHT --out TMP` end to end: median {wall:.2f} s "
              f"(runs: {', '.join(f'{w:.2f}' for w in walls)}); `python -c 'import bayesrisk.stereo.pipeline'`: "
              f"{imp:.2f} s; peak RSS of the children {cpeak:.0f} MiB")
        result["cli"] = {"wall_s": wall, "walls": walls, "import_s": imp, "peak_rss_mib": cpeak}

    if args.maps or args.compare:
        maps = {}
        for tag, (lft, rgt) in (("pair", (left, right)), ("cones", _cones())):
            pred = pipe.predict(lft, rgt)
            for k, v in _maps(pred).items():
                if v is not None:
                    maps[f"{tag}/{k}"] = v
            maps[f"{tag}/predict_disparity"] = pipe.predict_disparity(lft, rgt)
        if args.maps:
            np.savez_compressed(args.maps, **maps)
            print(f"maps written to {args.maps}")
        if args.compare:
            ref = np.load(args.compare)
            print(f"\ndifferences to {args.compare} (max abs | max abs / max |ref| | mean abs):")
            for k in sorted(maps):
                a, b = maps[k].astype(np.float64), ref[k].astype(np.float64)
                d = np.abs(a - b)
                print(f"  {k:<28} {d.max():.3g} | {d.max() / max(np.abs(b).max(), 1e-300):.3g} | {d.mean():.3g}")
    load2 = os.getloadavg()
    print(f"\nmachine load average at the end: {load2[0]:.2f} {load2[1]:.2f} {load2[2]:.2f}")
    result["loadavg"] = [load1, load2]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1, default=str)
    return result


if __name__ == "__main__":
    main()
