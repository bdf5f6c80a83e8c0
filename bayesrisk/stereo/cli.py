"""Command line: ``bayesrisk demo | train | predict | evaluate`` (also ``python -m bayesrisk``)."""
from __future__ import annotations

import argparse
import math
import sys
import traceback
from pathlib import Path

__all__ = ["main", "build_parser"]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff"}
DATASETS = ["kitti2012", "kitti2015", "sceneflow", "vkitti2", "drivingstereo", "middlebury", "bundled"]
#: datasets whose items can be chosen by scene name (``--scenes``)
SCENE_DATASETS = ("bundled", "middlebury", "vkitti2")
FORMATS = ("npy", "pfm", "png", "kitti")
#: maps drawn as PNG: (colour map, colour by log1p?, unit on the colour bar)
PNG_MAPS = {"disparity": ("turbo", False, "px"), "data_uncertainty": ("magma", True, "px^2"),
            "model_uncertainty": ("magma", True, "px^2"), "total_uncertainty": ("magma", True, "px^2")}


def _cmd_demo(args) -> int:
    from ..experiments.demo import run_demo

    run_demo(args.out, quick=args.quick, overwrite=args.overwrite, verbose=0 if args.quiet else 1)
    return 0


def _dataset_kwargs(args, *, train: bool) -> dict:
    kw = {"max_disp": args.max_disp}
    if getattr(args, "subset", None) is not None:
        kw["subset"] = args.subset
    if getattr(args, "downscale", None) is not None:
        kw["downscale"] = args.downscale
    if getattr(args, "seed", None) is not None:
        kw["seed"] = args.seed
    if getattr(args, "scenes", None):
        if args.dataset not in SCENE_DATASETS:
            raise ValueError(f"--scenes applies to --dataset {', '.join(SCENE_DATASETS)}, not {args.dataset}")
        kw["scenes"] = [x.strip() for x in args.scenes.split(",") if x.strip()]
        if not kw["scenes"]:
            raise ValueError("--scenes is empty; give a comma list of scene names")
    return kw


def _check_out_folder(out: Path) -> None:
    """``--out`` must be a folder (or not exist yet); checked before anything is read or written."""
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file, expected a folder (it is created if missing)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(f"--out {out}: {parent} is a file, not a folder")
            break


def _check_root(args) -> None:
    """``--root`` is required for every dataset but the bundled one, which takes none."""
    if args.dataset == "bundled":
        if args.root is not None:
            raise ValueError("--root does not apply to --dataset bundled (the data ships with the package)")
    elif args.root is None:
        raise ValueError(f"--dataset {args.dataset} needs --root: the folder of the dataset in its official "
                         "layout (see docs/datasets.md)")


def _cmd_train(args) -> int:
    from .datasets import make_dataset
    from .pipeline import StereoUncertaintyPipeline

    out = Path(args.out)
    model_path = out / "model.bayesrisk"
    checkpoint = out / "checkpoint.bayesrisk"
    _check_out_folder(out)
    _check_root(args)
    if model_path.exists() and not args.overwrite:
        print(f"error: {model_path} exists; pass --overwrite to replace it or choose another --out", file=sys.stderr)
        return 2
    if checkpoint.exists() and not args.resume and not args.overwrite:
        print(f"error: {checkpoint} exists from an earlier run; pass --resume to continue it or --overwrite "
              "to start again", file=sys.stderr)
        return 2
    dataset = make_dataset(args.dataset, args.root, **_dataset_kwargs(args, train=True))
    pipe = StereoUncertaintyPipeline(
        preset=args.preset, max_disp=args.max_disp, epochs=args.epochs, batch_size=args.batch_size,
        crop_size=tuple(args.crop) if args.crop is not None else None, lr=args.lr, tsud_quantile=None if args.no_tsud else 0.95,
        nuq_pixels_per_image=args.nuq_pixels, device=args.device, random_state=args.seed,
        verbose=0 if args.quiet else 1,
    )
    pipe.check_params()  # parameter errors before the folder is created
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        pipe.fit(dataset, checkpoint_path=checkpoint, resume=args.resume)
    except Exception:
        if created and not any(out.iterdir()):
            out.rmdir()  # leave no empty folder behind a run that failed before its first epoch
        raise
    except KeyboardInterrupt:
        if checkpoint.exists():
            print(f"\ninterrupted: the checkpoint of the last finished epoch is {checkpoint}; continue with the "
                  "same command and --resume", file=sys.stderr)
        else:
            print("\ninterrupted before the first epoch finished: no checkpoint was written", file=sys.stderr)
        return 130
    pipe.save(model_path, overwrite=args.overwrite)
    print(f"saved {model_path} (checkpoint kept at {checkpoint})")
    return 0


def _is_model_file(path: Path) -> bool:
    """A bayesrisk model (suffix, or a torch zip archive: no image format starts with 'PK')."""
    if path.suffix == ".bayesrisk":
        return True
    try:
        with open(path, "rb") as fh:
            return path.is_file() and fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def _pairs(left: Path, right: Path):
    for role, path in (("LEFT", left), ("RIGHT", right)):
        if _is_model_file(path):
            raise ValueError(f"{role} {path} is a model file, not an image: predict takes [MODEL] LEFT RIGHT, a pair "
                             "of images (or two folders) after the optional model; is RIGHT missing?")
    if left.is_dir() != right.is_dir():
        raise ValueError("LEFT and RIGHT must both be files or both be folders")
    if not left.is_dir():
        for role, path in (("LEFT", left), ("RIGHT", right)):
            if not path.is_file():
                raise FileNotFoundError(f"{role} image {path} " + ("is not a regular file" if path.exists() else "not found"))
        return [(left, right)]
    pairs, by_stem = [], {}
    for lp in sorted(p for p in left.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        if lp.stem in by_stem:  # outputs are named by stem: a.png and a.jpg would write the same files
            raise ValueError(f"{by_stem[lp.stem].name} and {lp.name} in {left} share the name {lp.stem!r}, so their "
                             f"outputs ({lp.stem}_disparity.npy, ...) would be the same files; rename one or "
                             "predict them separately")
        by_stem[lp.stem] = lp
        pairs.append((lp, right / lp.name))
    if not pairs:
        raise ValueError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {left}")
    return pairs


def _pair_outputs(maps: dict, stem: str, out: Path, args) -> dict:
    """``{path: write(path, overwrite)}`` for every file of one pair's ``maps`` (name -> array),
    before any is written.

    Maps are written as float32 (the in-memory model map is float64; see docs/reliability.md).
    """
    import io as _io

    import numpy as np

    from ..persistence import atomic_write_bytes
    from .io import write_kitti_disparity, write_pfm
    from .viz import save_colorized

    writers = {}
    for name, arr in maps.items():
        arr = np.asarray(arr, dtype=np.float32)
        base = out / f"{stem}_{name}"
        if "npy" in args.formats:
            def npy(path, overwrite, arr=arr):
                buf = _io.BytesIO()
                np.save(buf, arr)
                atomic_write_bytes(buf.getvalue(), path, overwrite=overwrite)
            writers[base.with_suffix(".npy")] = npy
        if "pfm" in args.formats:
            writers[base.with_suffix(".pfm")] = lambda path, overwrite, arr=arr: write_pfm(path, arr, overwrite=overwrite)
        if "png" in args.formats and name in PNG_MAPS:
            cmap, log, unit = PNG_MAPS[name]
            fixed = args.disp_range if name == "disparity" else args.unc_range
            vmin, vmax = (None, None) if fixed is None else ((np.log1p(fixed[0]), np.log1p(fixed[1])) if log else fixed)

            def png(path, overwrite, arr=arr, cmap=cmap, log=log, unit=unit, vmin=vmin, vmax=vmax):
                save_colorized(np.log1p(arr) if log else arr, path, cmap=cmap, vmin=vmin, vmax=vmax,
                               overwrite=overwrite, colorbar=not args.no_colorbar, unit=unit,
                               label=np.expm1 if log else None)
            writers[base.with_suffix(".png")] = png
        if "kitti" in args.formats and name == "disparity":
            writers[out / f"{stem}_disparity_kitti.png"] = (
                lambda path, overwrite, arr=arr: write_kitti_disparity(path, arr, overwrite=overwrite))
    return writers


def _interrupted_outputs(out: Path, stem: str) -> tuple[set, list]:
    """Files of ``stem`` listed by the journals of runs that were killed while writing them.

    A journal ``.<stem>.pair-incomplete-<pid>`` names the files a run was about to write; if
    that process no longer runs, those files are its own half-finished work and may be
    replaced without ``--overwrite``.
    """
    import json

    from .._files import pid_alive

    files, journals = set(), []
    for journal in out.glob(f".{stem}.pair-incomplete-*"):
        pid = journal.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            try:
                files |= {out / n for n in json.loads(journal.read_text())}
            except (OSError, ValueError):
                continue
            journals.append(journal)
    return files, journals


def _write_pair(writers: dict, out: Path, stem: str, overwrite: bool) -> None:
    """Check every output of the pair, then write them all (atomically, one by one) under a journal."""
    import json
    import os

    from ..persistence import atomic_write_bytes

    leftover, old_journals = _interrupted_outputs(out, stem) if out.is_dir() else (set(), [])
    existing = [p for p in writers if (p.exists() or p.is_symlink()) and p not in leftover]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more of the pair's {len(writers)} outputs)" if len(existing) > 1 else ""
        raise FileExistsError(f"{existing[0]} already exists{more}; nothing of this pair was written; "
                              "pass --overwrite to replace them")
    out.mkdir(parents=True, exist_ok=True)  # only once a pair is ready: failed inputs leave no folder
    journal = out / f".{stem}.pair-incomplete-{os.getpid()}"
    atomic_write_bytes(json.dumps(sorted(p.name for p in writers)).encode(), journal, overwrite=True)
    for path, write in writers.items():
        write(path, overwrite or path in leftover)
    journal.unlink()
    for j in old_journals:
        j.unlink(missing_ok=True)


def _prediction_means(pipe, pred) -> str:
    """The means the ``ok`` line of ``predict`` prints, each labelled calibrated or raw.

    A calibrated pipeline predicts ``a U_d`` and ``b tau**2``; its raw ``tau**2`` is printed too,
    since ``b tau**2`` is 0 everywhere when b = 0 (the shipped model).
    """
    calibration = pipe._calibration()
    text = f"mean disparity {pred.disparity.mean():.2f} px, "
    if calibration is None:
        text += f"mean U_d {pred.data_uncertainty.mean():.3f} px² (raw)"
        if pred.model_uncertainty is not None:
            text += f", mean τ² {pred.model_uncertainty.mean():.3g} px² (raw)"
        return text
    text += f"mean a·U_d {pred.data_uncertainty.mean():.3f} px² (calibrated, a = {calibration['data_scale']:.3g})"
    if pred.model_uncertainty is None:
        return text
    b = " / ".join(f"{v:.3g}" for v in calibration.get("model_scales") or [calibration["model_scale"]])
    return text + (f", mean b·τ² {pred.model_uncertainty.mean():.3g} px² (calibrated, b = {b}), "
                   f"mean τ² {pred.tau2.mean():.3g} px² (raw)")


def _use_left_right(pipe) -> None:
    """``--left-right``: the left-right model part on; a calibrated model must hold a calibration
    for it (refused before any pair is read)."""
    pipe.set_params(left_right=True)._calibration()


def _cmd_predict(args) -> int:
    from .io import read_image
    from .pipeline import StereoUncertaintyPipeline

    if args.disparity_only and (args.accept_density is not None or args.shift_report or args.left_right):
        raise ValueError("--disparity-only computes no uncertainty: it cannot be combined with "
                         "--accept-density, --shift-report or --left-right")
    out = Path(args.out)
    _check_out_folder(out)
    if args.model is not None and not Path(args.model).is_file():  # a missing model (or a folder) is named first
        StereoUncertaintyPipeline.load(args.model)
    pairs = _pairs(Path(args.left), Path(args.right))
    if args.model is None:
        pipe = StereoUncertaintyPipeline.pretrained(device=args.device)
    else:
        pipe = StereoUncertaintyPipeline.load(args.model, device=args.device)
    if args.scale is not None:
        pipe.set_params(inference_scale=args.scale)
    if args.fast or args.reference:
        pipe.set_params(inference_path="fast" if args.fast else "reference")
    if args.left_right:
        _use_left_right(pipe)
    from . import tools

    reference = (tools.shift_reference_from_embeddings(pipe, quantity=args.shift_quantity, random_state=0)
                 if args.shift_report else None)
    failures = 0
    for lp, rp in pairs:
        try:
            left_img, right_img = read_image(lp, allow_16bit=args.allow_16bit), read_image(rp, allow_16bit=args.allow_16bit)
            if args.disparity_only:
                disparity = pipe.predict_disparity(left_img, right_img)
                _write_pair(_pair_outputs({"disparity": disparity}, lp.stem, out, args), out, lp.stem, args.overwrite)
                print(f"ok   {lp.name}: mean disparity {disparity.mean():.2f} px (disparity only)")
                continue
            pred = pipe.predict(left_img, right_img)
            writers = _pair_outputs(pred.maps(), lp.stem, out, args)
            if args.accept_density is not None:  # the least uncertain (total) share of the pixels
                mask = tools.accepted_pixels(pred, args.accept_density)
                writers[out / f"{lp.stem}_accepted.png"] = (
                    lambda path, overwrite, mask=mask: tools.write_mask_png(path, mask, overwrite=overwrite))
            _write_pair(writers, out, lp.stem, args.overwrite)
            if reference is not None:
                # the raw per-cell quantity the reference summarises: tau^2 comes with the
                # prediction; the distance needs a second network pass
                values = (pred.tau2_cells if args.shift_quantity == "tau2" else
                          tools.shift_values(pipe, left_img, right_img, quantity=args.shift_quantity))
                print(reference.score([values], names=[lp.name]).summary_line())
            print(f"ok   {lp.name}: {_prediction_means(pipe, pred)}")
        except Exception as exc:  # report per-file failures and go on with the rest
            failures += 1
            print(f"FAIL {lp.name}: {type(exc).__name__}: {_message(exc)}", file=sys.stderr)
            if args.debug:
                traceback.print_exc()
    print(f"{len(pairs) - failures} of {len(pairs)} pairs written to {out}")
    return 1 if failures else 0


def _cmd_evaluate(args) -> int:
    from ..persistence import atomic_write_bytes
    from .._files import check_writable_target
    from .datasets import make_dataset
    from .pipeline import StereoUncertaintyPipeline

    _check_root(args)  # the cheap checks first: the model may take a while to load
    if args.json:
        check_writable_target(args.json, overwrite=args.overwrite)
        if not Path(args.json).resolve().parent.is_dir():
            raise FileNotFoundError(f"--json {args.json}: folder {Path(args.json).resolve().parent} does not exist")
    pipe = StereoUncertaintyPipeline.load(args.model, device=args.device)
    if args.left_right:
        _use_left_right(pipe)
    if args.max_disp is None:
        args.max_disp = pipe.max_disp
    dataset = make_dataset(args.dataset, args.root, **_dataset_kwargs(args, train=False))
    overlap = _training_overlap(pipe, dataset)
    if overlap and not args.allow_train_overlap:
        shown = ", ".join(overlap[:8]) + (f" and {len(overlap) - 8} more" if len(overlap) > 8 else "")
        raise ValueError(f"{len(overlap)} of the {len(dataset)} evaluation pairs were used to train or calibrate this model "
                         f"({shown}); choose disjoint pairs (--scenes, another --subset/--seed or split), or pass "
                         "--allow-train-overlap to evaluate on training data knowingly")
    pipe.verbose = 0 if args.quiet else 1
    evaluation = pipe.evaluate(dataset)
    if overlap:
        print(f"note: {len(overlap)} of the {len(dataset)} pairs are training pairs (--allow-train-overlap)")
    print(evaluation.to_markdown())
    if args.shift_report:
        from . import tools

        reference = tools.shift_reference_from_embeddings(pipe, quantity=args.shift_quantity, random_state=0)
        print(tools.shift_report(pipe, reference, dataset).to_markdown())
    if args.json:
        atomic_write_bytes(evaluation.to_json().encode(), args.json, overwrite=args.overwrite)
        print(f"wrote {args.json}")
    return 0


#: lists of scenes in a recipe's provenance (``training_data_["data"]``, the shipped model's
#: record) that the network was trained or calibrated on
_RECIPE_SCENE_KEYS = ("real_scenes", "bundled_scenes", "calibration_scenes")


def _training_overlap(pipe, dataset) -> list:
    """Names of ``dataset`` items the pipeline was trained or calibrated on, sorted.

    Read from both parts of ``training_data_``: the item names ``fit`` records (same dataset
    class) and a recipe's provenance (the shipped model: its training and calibration scene
    lists, matched by scene name, the last part of a ``"Middlebury2006/Cloth1_half"`` entry).
    """
    record = getattr(pipe, "training_data_", None) or {}
    names = getattr(dataset, "names", None)
    if not names:
        return []
    used = set(record.get("names") or ()) if record.get("dataset") == type(dataset).__name__ else set()
    data = record.get("data") if isinstance(record.get("data"), dict) else {}
    scenes = {str(s).rsplit("/", 1)[-1] for key in _RECIPE_SCENE_KEYS for s in data.get(key) or ()}
    return sorted(n for n in set(map(str, names)) if n in used or n.rsplit("/", 1)[-1] in scenes)


def _message(exc) -> str:
    """One-line message of an exception, with the library's ``overwrite=True`` advice said the CLI's way."""
    text = str(exc.args[0]) if isinstance(exc, KeyError) and len(exc.args) == 1 else str(exc)  # no repr quotes
    text = text.replace("pass allow_16bit=True", "pass --allow-16bit")
    if isinstance(exc, FileExistsError):
        text = text.replace("pass overwrite=True", "pass --overwrite")
        if "--overwrite" not in text:
            text += "; pass --overwrite to replace it"
    return text


def _formats(text: str) -> set:
    formats = {f.strip() for f in text.split(",") if f.strip()}
    if not formats:
        raise argparse.ArgumentTypeError(f"no format in {text!r}; give a comma list of {', '.join(FORMATS)}")
    bad = formats - set(FORMATS)
    if bad:
        raise argparse.ArgumentTypeError(f"unknown {sorted(bad)}; use {', '.join(FORMATS)}")
    return formats


def _fraction(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


LEFT_RIGHT_HELP = ("also estimate the model part from the network's left-right disagreement with itself (a second "
                   "network pass: about twice the time; a calibrated model needs a calibration for it, as the shipped "
                   "one has; docs/stereo.md)")


def _inference_scale(text: str):
    """argparse type of --scale: 'auto' or a number in (0, MAX_SCALE]."""
    from .inference_scale import MAX_SCALE

    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number in (0, {MAX_SCALE:g}], got {text!r}") from None
    if not 0 < value <= MAX_SCALE:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number in (0, {MAX_SCALE:g}], got {text!r}")
    return value


# Long on purpose (~90 lines): the flat list of the subcommands' argparse declarations, read top to bottom.
def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(prog="bayesrisk", description="Disparity with data and model uncertainty.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="print tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="train and evaluate on the bundled data (no download)")
    demo.add_argument("--quick", action="store_true", help="smoke run of under a minute")
    demo.add_argument("--out", default="bayesrisk-report", help="report folder (default: %(default)s)")
    demo.add_argument("--overwrite", action="store_true", help="replace an existing report folder's files")
    demo.add_argument("--quiet", action="store_true", help="no progress bars or per-epoch lines")
    demo.set_defaults(func=_cmd_demo)

    scenes_help = (f"comma list of scene names to use ({', '.join(SCENE_DATASETS)} only), e.g. "
                   "tsukuba,venus for bundled; makes the train/evaluation split explicit")
    train = sub.add_parser("train", help="train on a stereo dataset and save the pipeline")
    train.add_argument("--dataset", required=True, choices=DATASETS, help="dataset to train on")
    train.add_argument("--root", help="dataset root in the official layout (all datasets but bundled)")
    train.add_argument("--scenes", help=scenes_help)
    train.add_argument("--out", required=True, help="output folder: checkpoint.bayesrisk and model.bayesrisk")
    train.add_argument("--preset", default="small", choices=["small", "paper"],
                       help="network size: small (CPU, minutes) or paper (GwcNet-gc, GPU) (default: %(default)s)")
    train.add_argument("--max-disp", type=int, default=64,
                       help="largest disparity in px, a multiple of 16 (default: %(default)s)")
    train.add_argument("--epochs", type=int, default=10,
                       help="training epochs; may be raised on --resume to continue a run (default: %(default)s)")
    train.add_argument("--batch-size", type=int, default=2, help="pairs per batch (default: %(default)s)")
    train.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default: %(default)s)")
    train.add_argument("--crop", type=int, nargs=2, metavar=("H", "W"), default=[128, 160],
                       help="random training crop in px, multiples of 16 (default: 128 160)")
    train.add_argument("--subset", type=int, help="seeded random subset of pairs (the paper uses 2000)")
    train.add_argument("--downscale", type=float, help="shrink images (and disparities) by this factor >= 1")
    train.add_argument("--nuq-pixels", type=int, default=2000, help="NUQ pixels sampled per training image")
    train.add_argument("--no-tsud", action="store_true", help="train on all valid pixels (no TSUD)")
    train.add_argument("--seed", type=int, default=0, help="seed of init, order, crops and --subset (default: 0)")
    train.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default: %(default)s)")
    train.add_argument("--resume", action="store_true",
                       help="continue from OUT/checkpoint.bayesrisk (refused if the settings differ)")
    train.add_argument("--overwrite", action="store_true", help="replace an existing model and checkpoint in OUT")
    train.add_argument("--quiet", action="store_true", help="no progress bars or per-epoch lines")
    train.set_defaults(func=_cmd_train)

    predict = sub.add_parser("predict", help="disparity and uncertainty maps for a pair or two folders of pairs")
    predict.add_argument("model", nargs="?", default=None,
                         help="a model.bayesrisk written by train or demo (default: the shipped pretrained model)")
    predict.add_argument("left", help="left image, or a folder of left images")
    predict.add_argument("right", help="right image, or a folder with right images of the same names")
    predict.add_argument("--out", default="predictions", help="output folder (default: %(default)s)")
    predict.add_argument("--formats", default="npy,png", type=_formats,
                         help="comma list of npy, pfm (float32 maps), png (colour maps with a colour bar), "
                              "kitti (disparity as a KITTI uint16 PNG) (default: %(default)s)")
    predict.add_argument("--disp-range", type=float, nargs=2, metavar=("LO", "HI"),
                         help="fixed colour scale of the disparity PNG in px (default: per image, 1st-99th percentile)")
    predict.add_argument("--unc-range", type=float, nargs=2, metavar=("LO", "HI"),
                         help="fixed colour scale of the uncertainty PNGs in px^2 (default: per image)")
    predict.add_argument("--no-colorbar", action="store_true", help="PNG maps without the colour bar")
    predict.add_argument("--device", default=None, help="torch device (default: the one saved with the model)")
    predict.add_argument("--scale", default=None, type=_inference_scale,
                         help="inference scale in (0, 4] or 'auto' (default: the model's setting); the maps are "
                              "always in px (px^2) of the input images")
    path = predict.add_mutually_exclusive_group()
    path.add_argument("--fast", action="store_true",
                      help="the pipeline's inference_path='fast' (folded batch norms, oneDNN 3-D convolutions, "
                           "separable upsampling): the same maps up to float rounding, faster on a CPU; the "
                           "shipped model's own setting (docs/performance.md)")
    path.add_argument("--reference", action="store_true",
                      help="inference_path='reference': the network exactly as trained (default: the model's "
                           "setting)")
    predict.add_argument("--accept-density", type=_fraction, metavar="D",
                         help="also write <stem>_accepted.png: the share D in [0, 1] of pixels with the lowest "
                              "total uncertainty")
    predict.add_argument("--shift-report", action="store_true",
                         help="print how unlike the training data each pair is (tau^2 against the training images)")
    predict.add_argument("--shift-quantity", choices=("tau2", "distance"), default="tau2",
                         help="what --shift-report summarises per cell: NUQ's tau^2 or the distance to the nearest "
                              "training embedding (default: %(default)s; docs/uncertainty_tools.md section 4)")
    predict.add_argument("--left-right", action="store_true", help=LEFT_RIGHT_HELP)
    predict.add_argument("--disparity-only", action="store_true",
                         help="write the disparity alone: the network and its point estimate, no uncertainty "
                              "maps (faster: no NUQ search, no PMF moments)")
    predict.add_argument("--allow-16bit", action="store_true",
                         help="read 16-bit images, scaled to 8 bits (round(v / 257)); refused by default")
    predict.add_argument("--overwrite", action="store_true", help="replace existing output files")
    predict.set_defaults(func=_cmd_predict)

    evaluate = sub.add_parser("evaluate", help="metrics table of a saved pipeline on a dataset")
    evaluate.add_argument("model", help="a model.bayesrisk written by train or demo")
    evaluate.add_argument("--dataset", required=True, choices=DATASETS, help="dataset to evaluate on")
    evaluate.add_argument("--root", help="dataset root in the official layout (all datasets but bundled)")
    evaluate.add_argument("--scenes", help=scenes_help)
    evaluate.add_argument("--max-disp", type=int, default=None,
                          help="ground truth at or above this is invalid (default: the model's max_disp)")
    evaluate.add_argument("--subset", type=int, help="seeded random subset of pairs")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of --subset (default: %(default)s)")
    evaluate.add_argument("--downscale", type=float, help="shrink images (and disparities) by this factor >= 1")
    evaluate.add_argument("--allow-train-overlap", action="store_true",
                          help="evaluate even on pairs the model was trained on (refused by default)")
    evaluate.add_argument("--left-right", action="store_true", help=LEFT_RIGHT_HELP)
    evaluate.add_argument("--json", help="also write the per-image and summary metrics as JSON")
    evaluate.add_argument("--device", default=None, help="torch device (default: the one saved with the model)")
    evaluate.add_argument("--shift-report", action="store_true",
                          help="also print the domain-shift table (tau^2 against the training images)")
    evaluate.add_argument("--shift-quantity", choices=("tau2", "distance"), default="tau2",
                          help="what --shift-report summarises per cell: NUQ's tau^2 or the distance to the nearest "
                               "training embedding (default: %(default)s)")
    evaluate.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    evaluate.add_argument("--quiet", action="store_true", help="no progress bar")
    evaluate.set_defaults(func=_cmd_evaluate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("disp_range", "unc_range"):
        rng = getattr(args, name, None)
        if rng is not None and not (all(map(math.isfinite, rng)) and 0 <= rng[0] < rng[1]):
            parser.error(f"--{name.replace('_', '-')} needs two finite numbers 0 <= LO < HI, got {rng}")
    try:
        return int(args.func(args) or 0)
    except (OSError, ValueError, KeyError, TypeError, FloatingPointError, RuntimeError) as exc:
        if args.debug:
            raise
        print(f"error: {_message(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
