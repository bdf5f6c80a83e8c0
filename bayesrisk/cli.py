"""Command line: ``bayesrisk demo | train | predict | evaluate`` (also ``python -m bayesrisk``)."""
from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

__all__ = ["main", "build_parser"]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff"}


def _cmd_demo(args) -> int:
    from .stereo.demo import run_demo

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
    return kw


def _cmd_train(args) -> int:
    from .stereo.datasets import make_dataset
    from .stereo.pipeline import StereoUncertaintyPipeline

    out = Path(args.out)
    model_path = out / "model.bayesrisk"
    checkpoint = out / "checkpoint.bayesrisk"
    if model_path.exists() and not args.overwrite:
        print(f"error: {model_path} exists; pass --overwrite to replace it or choose another --out", file=sys.stderr)
        return 2
    if checkpoint.exists() and not args.resume and not args.overwrite:
        print(f"error: {checkpoint} exists from an earlier run; pass --resume to continue it or --overwrite "
              "to start again", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    dataset = make_dataset(args.dataset, args.root, **_dataset_kwargs(args, train=True))
    pipe = StereoUncertaintyPipeline(
        preset=args.preset, max_disp=args.max_disp, epochs=args.epochs, batch_size=args.batch_size,
        crop_size=tuple(args.crop) if args.crop is not None else None, lr=args.lr, tsud_quantile=None if args.no_tsud else 0.95,
        nuq_pixels_per_image=args.nuq_pixels, device=args.device, random_state=args.seed,
        verbose=0 if args.quiet else 1,
    )
    pipe.fit(dataset, checkpoint_path=checkpoint, resume=args.resume)
    pipe.save(model_path, overwrite=args.overwrite)
    print(f"saved {model_path} (checkpoint kept at {checkpoint})")
    return 0


def _pairs(left: Path, right: Path):
    if left.is_dir() != right.is_dir():
        raise ValueError("LEFT and RIGHT must both be files or both be folders")
    if not left.is_dir():
        return [(left, right)]
    pairs = []
    for lp in sorted(p for p in left.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        pairs.append((lp, right / lp.name))
    if not pairs:
        raise ValueError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {left}")
    return pairs


def _cmd_predict(args) -> int:
    from .stereo.io import read_image, write_pfm
    from .stereo.pipeline import StereoUncertaintyPipeline
    from .persistence import atomic_write_bytes
    from .stereo.viz import save_colorized
    import io as _io

    import numpy as np

    pipe = StereoUncertaintyPipeline.load(args.model, device=args.device)
    if args.accept_density is not None and not 0.0 <= args.accept_density <= 1.0:
        print(f"error: --accept-density must lie in [0, 1], got {args.accept_density}", file=sys.stderr)
        return 2
    from .stereo import tools

    reference = tools.shift_reference_from_embeddings(pipe) if args.shift_report else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    failures = 0
    pairs = _pairs(Path(args.left), Path(args.right))
    for lp, rp in pairs:
        try:
            pred = pipe.predict(read_image(lp), read_image(rp))
            stem = lp.stem
            for name, arr in pred.maps().items():
                base = out / f"{stem}_{name}"
                if "npy" in args.formats:
                    buf = _io.BytesIO()
                    np.save(buf, arr)
                    atomic_write_bytes(buf.getvalue(), base.with_suffix(".npy"), overwrite=args.overwrite)
                if "pfm" in args.formats:
                    write_pfm(base.with_suffix(".pfm"), arr, overwrite=args.overwrite)
                if "png" in args.formats and name in ("disparity", "data_uncertainty", "model_uncertainty",
                                                      "total_uncertainty"):
                    cmap = "turbo" if name == "disparity" else "magma"
                    values = arr if name == "disparity" else np.log1p(arr)
                    save_colorized(values, base.with_suffix(".png"), cmap=cmap, overwrite=args.overwrite)
            if args.accept_density is not None:  # least uncertain (total) share of the pixels
                tools.write_mask_png(out / f"{stem}_accepted.png", tools.accepted_pixels(pred, args.accept_density),
                                     overwrite=args.overwrite)
            if reference is not None:
                print(reference.score([pred.model_uncertainty], names=[lp.name]).summary_line())
            print(f"ok   {lp.name}: mean disparity {pred.disparity.mean():.2f} px, "
                  f"mean U_d {pred.data_uncertainty.mean():.3f} px², mean τ² {pred.model_uncertainty.mean():.3f} px²")
        except Exception as exc:  # report per-file failures and go on with the rest
            failures += 1
            print(f"FAIL {lp.name}: {type(exc).__name__}: {exc}", file=sys.stderr)
            if args.debug:
                traceback.print_exc()
    print(f"{len(pairs) - failures} of {len(pairs)} pairs written to {out}")
    return 1 if failures else 0


def _cmd_evaluate(args) -> int:
    from .stereo.datasets import make_dataset
    from .stereo.pipeline import StereoUncertaintyPipeline

    pipe = StereoUncertaintyPipeline.load(args.model, device=args.device)
    if args.max_disp is None:
        args.max_disp = pipe.max_disp
    root = None if args.dataset == "bundled" else args.root
    dataset = make_dataset(args.dataset, root, **_dataset_kwargs(args, train=False))
    pipe.verbose = 0 if args.quiet else 1
    evaluation = pipe.evaluate(dataset)
    print(evaluation.to_markdown())
    if args.shift_report:
        from .stereo import tools

        print(tools.shift_report(pipe, tools.shift_reference_from_embeddings(pipe), dataset).to_markdown())
    if args.json:
        from .persistence import atomic_write_bytes

        atomic_write_bytes(evaluation.to_json().encode(), args.json, overwrite=args.overwrite)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bayesrisk", description="Disparity with data and model uncertainty.")
    parser.add_argument("--debug", action="store_true", help="print tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="train and evaluate on the bundled data (no download)")
    demo.add_argument("--quick", action="store_true", help="smoke run of under a minute")
    demo.add_argument("--out", default="bayesrisk-report", help="report folder (default: %(default)s)")
    demo.add_argument("--overwrite", action="store_true", help="replace an existing report folder's files")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_cmd_demo)

    train = sub.add_parser("train", help="train on a stereo dataset and save the pipeline")
    train.add_argument("--dataset", required=True,
                       choices=["kitti2012", "kitti2015", "sceneflow", "vkitti2", "drivingstereo", "middlebury", "bundled"])
    train.add_argument("--root", help="dataset root in the official layout")
    train.add_argument("--out", required=True, help="output folder: checkpoint.bayesrisk and model.bayesrisk")
    train.add_argument("--preset", default="small", choices=["small", "paper"])
    train.add_argument("--max-disp", type=int, default=64)
    train.add_argument("--epochs", type=int, default=10)
    train.add_argument("--batch-size", type=int, default=2)
    train.add_argument("--lr", type=float, default=1e-3)
    train.add_argument("--crop", type=int, nargs=2, metavar=("H", "W"), default=[128, 160])
    train.add_argument("--subset", type=int, help="seeded random subset of pairs (the paper uses 2000)")
    train.add_argument("--downscale", type=float)
    train.add_argument("--nuq-pixels", type=int, default=2000, help="NUQ pixels sampled per training image")
    train.add_argument("--no-tsud", action="store_true")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--device", default="cpu")
    train.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.bayesrisk")
    train.add_argument("--overwrite", action="store_true")
    train.add_argument("--quiet", action="store_true")
    train.set_defaults(func=_cmd_train)

    predict = sub.add_parser("predict", help="disparity and uncertainty maps for a pair or two folders of pairs")
    predict.add_argument("model")
    predict.add_argument("left", help="left image, or a folder of left images")
    predict.add_argument("right", help="right image, or a folder with right images of the same names")
    predict.add_argument("--out", default="predictions")
    predict.add_argument("--formats", default="npy,png", help="comma list of npy, pfm, png (default: %(default)s)")
    predict.add_argument("--device", default=None)
    predict.add_argument("--accept-density", type=float, metavar="D",
                         help="also write <stem>_accepted.png: the share D of pixels with the lowest total uncertainty")
    predict.add_argument("--shift-report", action="store_true",
                         help="print how unlike the training data each pair is (tau^2 vs the training images)")
    predict.add_argument("--overwrite", action="store_true")
    predict.set_defaults(func=_cmd_predict)

    evaluate = sub.add_parser("evaluate", help="metrics table of a saved pipeline on a dataset")
    evaluate.add_argument("model")
    evaluate.add_argument("--dataset", required=True,
                          choices=["kitti2012", "kitti2015", "sceneflow", "vkitti2", "drivingstereo", "middlebury", "bundled"])
    evaluate.add_argument("--root")
    evaluate.add_argument("--max-disp", type=int, default=None)
    evaluate.add_argument("--subset", type=int)
    evaluate.add_argument("--downscale", type=float)
    evaluate.add_argument("--json", help="also write the per-image and summary metrics as JSON")
    evaluate.add_argument("--device", default=None)
    evaluate.add_argument("--shift-report", action="store_true",
                          help="also print the domain-shift table (tau^2 vs the training images)")
    evaluate.add_argument("--overwrite", action="store_true")
    evaluate.add_argument("--quiet", action="store_true")
    evaluate.set_defaults(func=_cmd_evaluate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "formats"):
        args.formats = {f.strip() for f in args.formats.split(",") if f.strip()}
        bad = args.formats - {"npy", "pfm", "png"}
        if bad:
            parser.error(f"unknown --formats {sorted(bad)}; use npy, pfm, png")
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError, TypeError, FloatingPointError,
            RuntimeError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
