"""The built-in demo (``bayesrisk demo``): the experiment runner's ``demo`` profile, as a report.

Trains on synthetic + bundled Middlebury scenes, calibrates on a held-out real scene (with the
profile's ``calibration_holdout``, also on blocks of the training scenes kept out of training) and
evaluates on the others; needs no download. Its scenes and settings are the ``DEMO_*`` constants
of :mod:`bayesrisk.experiments.profiles`; the data, the NUQ grid search, the run metadata and the
tables are the runner's (:func:`~.profiles.build_stereo_data`,
:func:`~.profiles.pipeline_params`, :func:`~.report.run_metadata`,
:func:`~bayesrisk.stereo.evaluation.format_markdown_table`). Writes a report folder:
``report.md``, ``metrics.json`` and ``metrics.csv``, the Figure-1-style panel and the
sparsification curve of each evaluation scene, and the saved model ``model.bayesrisk``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..stereo.calibration import calibration_record
from ..stereo.evaluation import COLUMNS, RANKING_COLUMNS, format_markdown_table
from .profiles import Profile, build_calibration_data, build_stereo_data, get_profile, pipeline_params
from .report import run_metadata, write_text

__all__ = ["run_demo"]

_HISTORY_COLUMNS = (("loss", "loss", "{:.4f}"), ("tsud", "TSUD", "{}"), ("pixels", "pixels used", "{}"),
                    ("seconds", "seconds", "{:.1f}"))


def _prepare_output(out: Path, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; choose another --out or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _fit(prof: Profile, verbose, say):
    """The profile's pipeline fitted on its data; returns ``(pipeline, evaluation set)``."""
    from ..stereo.pipeline import StereoUncertaintyPipeline

    train_set, distinct, eval_set = build_stereo_data(prof)
    say(f"bayesrisk demo: training on {prof.n_synthetic} synthetic scenes + {len(prof.train_scenes)} bundled "
        f"Middlebury scenes ({', '.join(prof.train_scenes)}, half size, x{prof.real_repeats} per epoch); "
        f"evaluating on {', '.join(prof.eval_scenes)}")
    pipe = StereoUncertaintyPipeline(**dict(pipeline_params(prof), verbose=verbose))
    # NUQ is fitted on the distinct training images, not on the repeats
    pipe.fit(train_set, nuq_dataset=distinct, calibration_dataset=build_calibration_data(prof))
    return pipe, eval_set


def _shipped_evaluation(eval_set, say):
    """Evaluation of the shipped pretrained model on the demo's scenes, or None if none ships."""
    from ..stereo.pipeline import StereoUncertaintyPipeline

    try:
        shipped = StereoUncertaintyPipeline.pretrained()
    except FileNotFoundError as exc:
        say(f"(no shipped model to compare with: {exc})")
        return None
    shipped.verbose = 0
    return shipped.evaluate(eval_set)


def _sgbm_evaluation(eval_set, max_disp, score="lr"):
    """StereoSGBM on the evaluation scenes, holes filled as the KITTI devkit does, ranked by its
    own uncertainty ``score`` (:func:`~bayesrisk.stereo.sgbm.sgbm_predictor`: "lr" or "pkrn")."""
    from ..stereo.evaluation import evaluate_predictor
    from ..stereo.sgbm import sgbm_predictor

    return evaluate_predictor(sgbm_predictor(max_disp, score=score), eval_set, curves=False)


#: the summary table's columns: the paper's, then AURC and sparsification area (px) of the data and total parts
DEMO_COLUMNS = COLUMNS + tuple(c for c in RANKING_COLUMNS if not c[0].endswith("_model"))


def _figures(out: Path, eval_set, ours) -> list:
    """Panel and sparsification figure of each scene; returns ``(name, panel file, curve file)``."""
    from ..stereo.viz import sparsification_figure, uncertainty_figure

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
    return figures


def _history_table(history) -> str:
    rows = [{"name": h["epoch"] + 1, "loss": h["loss"], "tsud": "yes" if h["tsud"] else "no",
             "pixels": f"{h['pixels_used']} / {h['pixels_valid']}", "seconds": h["seconds"]} for h in history]
    return format_markdown_table(rows, _HISTORY_COLUMNS, first="epoch")


def _report(prof: Profile, meta: dict, evaluations: dict, table: str, figures: list) -> str:
    """The text of ``report.md``."""
    ours, raw, sgbm, shipped = (evaluations[k] for k in ("ours", "raw", "sgbm", "shipped"))
    v, m, cal = meta["versions"], meta["machine"], meta["calibration"]
    lines = [
        "# bayesrisk demo report",
        "",
        f"Generated by `bayesrisk demo{' --quick' if prof.quick else ''}` (bayesrisk {v['bayesrisk']}, torch "
        f"{v['torch']}, {m['torch_threads']} threads, {m['machine']}), "
        f"in {meta['total_seconds'] / 60:.1f} min ({meta['train_seconds'] / 60:.1f} min training + NUQ).",
        "",
        f"Training: {prof.n_synthetic} synthetic scenes and the bundled Middlebury scenes "
        f"{', '.join(prof.train_scenes)} (half size); {prof.epochs} epochs, crops {prof.crop_size[0]}x"
        f"{prof.crop_size[1]}, max_disp {prof.max_disp}, TSUD q=0.95 from epoch {int(np.ceil(0.5 * prof.epochs)) + 1}. "
        + _nuq_sentence(prof, meta),
        f"Calibration (never trained on, never evaluated): {_calibration_source(prof)}, "
        f"{cal['n_pixels']} pixels: data scale a = {cal['data_scale']:.3g}, model scale b = {cal['model_scale']:.3g}"
        + (" (b = 0: the model part carried no information on these scenes)" if cal["model_scale"] == 0 else "")
        + f"; 95 % coverage on the calibration pixels before calibration {100 * cal['coverage_before']:.1f} %. "
        f"On the evaluation scenes: 95CI {raw.summary()['ci95'] * 100:.1f} % before (PMF interval), "
        f"{ours.summary()['ci95'] * 100:.1f} % after (conformal interval on the calibrated total).",
        f"Evaluation: the bundled scenes not used for training or calibration: {', '.join(prof.eval_scenes)}."
        + ("" if shipped is None else " The shipped pretrained model is evaluated on the same scenes (its own "
           "inference scale) for comparison; it was trained on other data (docs/pretrained.md)."),
        "",
        "## Summary",
        "",
        table,
        "",
        "U_d is a variance (px²); the model part is "
        + ("NUQ's τ²" if prof.nuq_target == "disparity" else "the network's estimated squared local bias b̂² (px²)")
        + ", its column U_m the paper's bound 2√(2/π)√(model part) (px); total = U_d + model part (px²), "
        "calibrated: a·U_d + b·(model part). "
        "AUSE is computed per image and pixel-weighted over images; AURC and the sparsification area (AUSE "
        "not divided by the method's EPE) are in px, on the same pixels for every row. StereoSGBM: range "
        f"{prof.sgbm_range} px, holes filled as the KITTI devkit does (background interpolation); its AUSE is "
        "that of its own scores (unit-free rankings, not variances: 'mean U_d' means nothing there): the "
        "left-right check |d_L(x) − d_R(x − d_L(x))| (a second SGBM run on the mirrored pair) and the census "
        "PKRN ratio (bayesrisk.stereo.sgbm.sgbm_cost_uncertainty).",
        "",
        "## Per image (ours)",
        "",
        ours.to_markdown(label="all (pixel-weighted)"),
        "",
        "## Per image (StereoSGBM)",
        "",
        sgbm.to_markdown(label="all (pixel-weighted)"),
        "",
        "## Figures",
        "",
    ]
    for name, fig, curve in figures:
        lines += [f"### {name}", "", f"![{name}]({fig})", "", f"![{name} sparsification]({curve})", ""]
    lines += ["## Training history", "", _history_table(meta["history"])]
    return "\n".join(lines) + "\n"


def _calibration_source(prof: Profile) -> str:
    """Which pixels the report's calibration used (:func:`~.profiles.build_calibration_data`)."""
    from .profiles import HOLDOUT_BLOCK_SIZE

    parts = []
    if prof.holds_out_blocks:
        parts.append(f"{100 * prof.calibration_holdout:.0f} % of the {HOLDOUT_BLOCK_SIZE}x{HOLDOUT_BLOCK_SIZE} px "
                     f"blocks of the real training scenes (half size), drawn at random before training and kept "
                     f"out of its loss and of NUQ (bayesrisk.stereo.datasets.BlockHoldout)")
    if prof.calibration_scenes:
        parts.append(f"the held-out scenes {', '.join(prof.calibration_scenes)} (half size)")
    return " and ".join(parts)


def _nuq_sentence(prof: Profile, meta: dict) -> str:
    """How the report's model part was fitted."""
    where = f"NUQ on {meta['nuq_training_points']} embeddings of "
    if prof.nuq_target != "disparity":
        return (where + f"valid pixels of the real training scenes (1/4 grid cells), regressing the network's "
                f"residuals (nuq_target={prof.nuq_target!r}: the model part is the estimated squared local bias, "
                f"docs/algorithms.md), bandwidth by the default \"knn\" rule.")
    return (where + f"valid training pixels (1/4 grid), RBF bandwidth {meta['nuq_bandwidth']}"
            + (f" chosen by 3-fold GridSearchCV with the AUSE(model) scorer among {list(prof.nuq_bandwidths)}."
               if meta["nuq_search"] else "."))


def _demo_meta(prof: Profile, pipe, train_seconds, total_seconds) -> dict:
    """The runner's run metadata plus the demo's fit details."""
    search = pipe.nuq_search_
    return run_metadata(prof, total_seconds, extra={
        "train_seconds": train_seconds, "total_seconds": total_seconds,
        "nuq_training_points": int(len(pipe.nuq_train_targets_)),
        "calibration": calibration_record(pipe.calibration_),
        "nuq_bandwidth": pipe.nuq_.bandwidth,
        "nuq_search": (None if search is None else {"bandwidths": list(prof.nuq_bandwidths),
                                                    "mean_test_score": search.cv_results_["mean_test_score"].tolist()}),
        "history": pipe.history_,
    })


def run_demo(out="bayesrisk-report", *, quick=False, profile: Profile | None = None, overwrite=False,
             verbose=1) -> dict:
    """Train, fit NUQ, calibrate, evaluate on held-out real scenes, and write the report folder.

    ``profile`` defaults to ``get_profile("demo", quick=quick)``. Returns a dict with the summary
    metrics of the pipeline and of StereoSGBM, the folder and the wall time.
    """
    prof = profile if profile is not None else get_profile("demo", quick=quick)
    out = _prepare_output(Path(out), overwrite)
    t_start = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    pipe, eval_set = _fit(prof, verbose, say)
    train_seconds = time.perf_counter() - t_start

    ours = pipe.evaluate(eval_set, keep_predictions=True)
    evaluations = {"ours": ours, "raw": pipe.evaluate(eval_set, calibrated=False),
                   "shipped": _shipped_evaluation(eval_set, say), "sgbm": _sgbm_evaluation(eval_set, prof.sgbm_range),
                   "sgbm_pkrn": _sgbm_evaluation(eval_set, prof.sgbm_range, score="pkrn")}
    figures = _figures(out, eval_set, ours)
    summary_rows = [dict(ours.summary(), name="GwcNet-small + OR + NUQ, calibrated (this run)"),
                    dict(evaluations["raw"].summary(), name="same, before calibration"),
                    dict(evaluations["sgbm"].summary(), name="OpenCV StereoSGBM, score: left-right check"),
                    dict(evaluations["sgbm_pkrn"].summary(), name="OpenCV StereoSGBM, score: census PKRN")]
    if evaluations["shipped"] is not None:
        summary_rows.append(dict(evaluations["shipped"].summary(),
                                 name="shipped pretrained model (StereoUncertaintyPipeline.pretrained())"))
    table = format_markdown_table(summary_rows, DEMO_COLUMNS)
    pipe.save(out / "model.bayesrisk", overwrite=overwrite)
    total_seconds = time.perf_counter() - t_start
    meta = _demo_meta(prof, pipe, train_seconds, total_seconds)
    results = {"ours": ours.to_dict(), "sgbm": evaluations["sgbm"].to_dict(), "meta": meta}
    write_text(out / "metrics.json", json.dumps(results, indent=2, default=float))
    write_text(out / "metrics.csv", ours.to_csv())
    write_text(out / "report.md", _report(prof, meta, evaluations, table, figures))
    say("\n" + table)
    say(f"\nreport written to {out}/report.md ({total_seconds / 60:.1f} min)")
    return {"ours": ours.summary(), "sgbm": evaluations["sgbm"].summary(), "out": str(out), "seconds": total_seconds}
