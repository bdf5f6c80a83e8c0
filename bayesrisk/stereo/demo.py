"""The built-in demo: train on synthetic + bundled Middlebury scenes, evaluate on the others.

Needs no download. Writes a report folder with the metrics table (markdown, CSV, JSON), the
Figure-1-style panel for each evaluation scene, sparsification curves and the saved model.
"""
from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..persistence import atomic_write_bytes

__all__ = ["DemoConfig", "run_demo"]

TRAIN_SCENES = ("Cloth3", "Reindeer")
#: held out from training: the uncertainty is calibrated on it (with held-out synthetic scenes)
CALIBRATION_SCENES = ("Wood2",)
EVAL_SCENES = ("cones", "teddy", "tsukuba", "venus")


@dataclass
class DemoConfig:
    """Sizes of the demo run; :meth:`quick` is the under-a-minute smoke run."""

    max_disp: int = 64
    n_synthetic: int = 120
    synthetic_size: tuple = (128, 224)
    crop_size: tuple = (96, 192)
    real_repeats: int = 12
    epochs: int = 14
    batch_size: int = 4
    lr: float = 2e-3
    nuq_pixels_per_image: int = 400
    nuq_bandwidths: tuple = (2.0, 4.0, 8.0)
    eval_scenes: tuple = EVAL_SCENES
    eval_downscale: float | None = None
    seed: int = 0

    @classmethod
    def quick(cls) -> "DemoConfig":
        return cls(n_synthetic=8, synthetic_size=(64, 96), crop_size=(64, 96), real_repeats=1, epochs=2,
                   batch_size=4, nuq_pixels_per_image=100, nuq_bandwidths=(4.0,),
                   eval_scenes=("tsukuba",),
                   eval_downscale=2.0)


def _training_set(cfg: DemoConfig):
    from torch.utils.data import ConcatDataset

    from .datasets import BundledMiddlebury, bundled_left_images
    from .synthetic import SyntheticStereo

    from .training import CachedDataset

    textures = bundled_left_images(TRAIN_SCENES)
    synthetic = CachedDataset(SyntheticStereo(cfg.n_synthetic, height=cfg.synthetic_size[0],
                                              width=cfg.synthetic_size[1], max_disp=cfg.max_disp,
                                              seed=cfg.seed, texture_images=textures, with_occluded=False))
    real = CachedDataset(BundledMiddlebury(TRAIN_SCENES, max_disp=cfg.max_disp, downscale=2.0))
    return ConcatDataset([synthetic] + [real] * cfg.real_repeats), synthetic, real


def _calibration_set(cfg: DemoConfig):
    """The held-out real scene(s), never trained on, never evaluated (real only: synthetic pixels
    would outnumber them and calibrate the intervals for the wrong domain)."""
    from .datasets import BundledMiddlebury

    return BundledMiddlebury(CALIBRATION_SCENES, max_disp=cfg.max_disp, downscale=2.0)


def _nuq_estimator(cfg: DemoConfig):
    """NUQ with its bandwidth chosen by 3-fold GridSearchCV and the AUSE(model) scorer."""
    from sklearn.model_selection import GridSearchCV

    from ..nuq import NUQKernelRegressor
    from ..scorers import make_ause_scorer

    if len(cfg.nuq_bandwidths) == 1:
        return NUQKernelRegressor(bandwidth=cfg.nuq_bandwidths[0])
    return GridSearchCV(NUQKernelRegressor(), {"bandwidth": list(cfg.nuq_bandwidths)},
                        scoring=make_ause_scorer(kind="model"), cv=3)


def _shipped_row(eval_set, say):
    """Evaluation of the shipped pretrained model on the demo's scenes, or None if none ships."""
    from .pipeline import StereoUncertaintyPipeline

    try:
        shipped = StereoUncertaintyPipeline.pretrained()
    except FileNotFoundError as exc:
        say(f"(no shipped model to compare with: {exc})")
        return None
    shipped.verbose = 0
    return shipped.evaluate(eval_set)


def _prepare_output(out: Path, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; choose another --out or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _write_text(path: Path, text: str, overwrite=True):
    atomic_write_bytes(text.encode(), path, overwrite=overwrite)


def run_demo(out="bayesrisk-report", *, quick=False, config: DemoConfig | None = None, overwrite=False,
             verbose=1) -> dict:
    """Train, fit NUQ, evaluate on held-out real scenes, and write the report folder.

    Returns a dict with the summary metrics of the pipeline and of StereoSGBM.
    """
    from .datasets import BundledMiddlebury
    from .evaluation import StereoEvaluation, evaluate_maps, format_markdown_table
    from .pipeline import StereoUncertaintyPipeline
    from .sgbm import sgbm_disparity
    from .viz import sparsification_figure, uncertainty_figure

    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    out = _prepare_output(Path(out), overwrite)
    t_start = time.perf_counter()
    train_set, synthetic, real = _training_set(cfg)
    say = print if verbose else (lambda *a, **k: None)
    say(f"bayesrisk demo: training on {len(synthetic)} synthetic scenes + {len(TRAIN_SCENES)} bundled "
        f"Middlebury scenes ({', '.join(TRAIN_SCENES)}, half size, x{cfg.real_repeats} per epoch); "
        f"evaluating on {', '.join(cfg.eval_scenes)}")
    pipe = StereoUncertaintyPipeline(
        preset="small", max_disp=cfg.max_disp, epochs=cfg.epochs, batch_size=cfg.batch_size,
        crop_size=cfg.crop_size, lr=cfg.lr, lr_decay_epochs=(max(1, int(cfg.epochs * 0.75)),),
        nuq=_nuq_estimator(cfg), nuq_pixels_per_image=cfg.nuq_pixels_per_image, random_state=cfg.seed,
        verbose=verbose,
    )
    # NUQ is fitted on the distinct training images, not on the repeats
    pipe.fit(train_set, nuq_dataset=torch.utils.data.ConcatDataset([synthetic, real]),
             calibration_dataset=_calibration_set(cfg))
    train_seconds = time.perf_counter() - t_start

    eval_set = BundledMiddlebury(list(cfg.eval_scenes), max_disp=cfg.max_disp, downscale=cfg.eval_downscale)
    ours = pipe.evaluate(eval_set, keep_predictions=True)
    raw = pipe.evaluate(eval_set, calibrated=False)
    shipped = _shipped_row(eval_set, say)
    sgbm = StereoEvaluation()
    for i in range(len(eval_set)):
        sample = eval_set[i]
        t0 = time.perf_counter()
        disp, _ = sgbm_disparity(sample["left"].permute(1, 2, 0).numpy(), sample["right"].permute(1, 2, 0).numpy(),
                                 max_disp=cfg.max_disp)
        sgbm.add(evaluate_maps(sample["disparity"].numpy(), sample["valid"].numpy(), disp,
                               name=sample["name"], seconds=time.perf_counter() - t0, curves=False))

    figures = []
    for i, (row, pred) in enumerate(zip(ours.rows, ours.predictions)):
        sample = eval_set[i]
        stem = row["name"].replace("/", "_")
        fig_path = out / f"figure_{stem}.png"
        uncertainty_figure(sample["left"].numpy(), sample["disparity"].numpy(), sample["valid"].numpy(), pred,
                           fig_path, title=f"{row['name']}: EPE {row['epe']:.2f} px")
        curve_path = out / f"sparsification_{stem}.png"
        sparsification_figure(row["curves"], curve_path, title=f"{row['name']}: sparsification")
        figures.append((row["name"], fig_path.name, curve_path.name))

    summary_rows = [dict(ours.summary(), name="GwcNet-small + OR + NUQ, calibrated (this run)"),
                    dict(raw.summary(), name="same, before calibration"),
                    dict(sgbm.summary(), name="OpenCV StereoSGBM")]
    if shipped is not None:
        summary_rows.append(dict(shipped.summary(), name="shipped pretrained model (StereoUncertaintyPipeline.pretrained())"))
    table = format_markdown_table(summary_rows)
    per_image = ours.to_markdown(label="all (pixel-weighted)")
    sgbm_per_image = sgbm.to_markdown(label="all (pixel-weighted)")
    pipe.save(out / "model.bayesrisk", overwrite=overwrite)
    total_seconds = time.perf_counter() - t_start
    meta = {
        "bayesrisk": __version__, "torch": torch.__version__, "numpy": np.__version__,
        "python": platform.python_version(), "machine": platform.machine(), "processor": platform.processor(),
        "torch_threads": torch.get_num_threads(), "quick": quick, "config": asdict(cfg),
        "train_seconds": train_seconds, "total_seconds": total_seconds,
        "nuq_training_points": int(len(pipe.nuq_train_targets_)),
        "calibration": {k: v for k, v in pipe.calibration_.items() if k != "scores"},
        "nuq_bandwidth": pipe.nuq_.bandwidth,
        "nuq_search": (None if pipe.nuq_search_ is None else
                       {"bandwidths": list(cfg.nuq_bandwidths),
                        "mean_test_score": pipe.nuq_search_.cv_results_["mean_test_score"].tolist()}),
        "history": pipe.history_,
    }
    results = {"ours": ours.to_dict(), "sgbm": sgbm.to_dict(), "meta": meta}
    _write_text(out / "metrics.json", json.dumps(results, indent=2, default=float))
    _write_text(out / "metrics.csv", ours.to_csv())
    lines = [
        "# bayesrisk demo report",
        "",
        f"Generated by `bayesrisk demo{' --quick' if quick else ''}` (bayesrisk {__version__}, torch "
        f"{torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}), "
        f"in {total_seconds / 60:.1f} min ({train_seconds / 60:.1f} min training + NUQ).",
        "",
        f"Training: {len(synthetic)} synthetic scenes and the bundled Middlebury scenes {', '.join(TRAIN_SCENES)} "
        f"(half size); {cfg.epochs} epochs, crops {cfg.crop_size[0]}x{cfg.crop_size[1]}, max_disp {cfg.max_disp}, "
        f"TSUD q=0.95 from epoch {int(np.ceil(0.5 * cfg.epochs)) + 1}. NUQ on {meta['nuq_training_points']} "
        f"embeddings of valid training pixels (1/4 grid), RBF bandwidth {meta['nuq_bandwidth']}"
        + (f" chosen by 3-fold GridSearchCV with the AUSE(model) scorer among {list(cfg.nuq_bandwidths)}."
           if meta["nuq_search"] else "."),
        f"Calibration (held out from training, never evaluated): {', '.join(CALIBRATION_SCENES)} (half size), "
        f"{meta['calibration']['n_pixels']} pixels: data scale a = {meta['calibration']['data_scale']:.3g}, "
        f"model scale b = {meta['calibration']['model_scale']:.3g}"
        + (" (b = 0: the model part carried no information on these scenes)" if meta["calibration"]["model_scale"] == 0 else "")
        + f"; 95 % coverage on the calibration pixels before calibration {100 * meta['calibration']['coverage_before']:.1f} %. "
        f"On the evaluation scenes: 95CI {raw.summary()['ci95'] * 100:.1f} % before (PMF interval), "
        f"{ours.summary()['ci95'] * 100:.1f} % after (conformal interval on the calibrated total).",
        f"Evaluation: the bundled scenes not used for training or calibration: {', '.join(cfg.eval_scenes)}."
        + ("" if shipped is None else " The shipped pretrained model is evaluated on the same scenes (its own "
           "inference scale) for comparison; it was trained on other data (docs/pretrained.md)."),
        "",
        "## Summary",
        "",
        table,
        "",
        "U_d is a variance (px²), U_m the paper's bound 2√(2/π)τ (px); total = U_d + τ² (px²), calibrated: a·U_d + b·τ². "
        "AUSE is computed per image and pixel-weighted over images. StereoSGBM has no uncertainty.",
        "",
        "## Per image (ours)",
        "",
        per_image,
        "",
        "## Per image (StereoSGBM)",
        "",
        sgbm_per_image,
        "",
        "## Figures",
        "",
    ]
    for name, fig, curve in figures:
        lines += [f"### {name}", "", f"![{name}]({fig})", "", f"![{name} sparsification]({curve})", ""]
    lines += ["## Training history", "", "| epoch | loss | TSUD | pixels used | seconds |", "|---|---|---|---|---|"]
    for h in pipe.history_:
        lines.append(f"| {h['epoch'] + 1} | {h['loss']:.4f} | {'yes' if h['tsud'] else 'no'} | "
                     f"{h['pixels_used']} / {h['pixels_valid']} | {h['seconds']:.1f} |")
    _write_text(out / "report.md", "\n".join(lines) + "\n")
    say("\n" + table)
    say(f"\nreport written to {out}/report.md ({total_seconds / 60:.1f} min)")
    return {"ours": ours.summary(), "sgbm": sgbm.summary(), "out": str(out), "seconds": total_seconds}
