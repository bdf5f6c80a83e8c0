"""Per-image stereo evaluation and the paper's table columns, aggregated over a dataset.

Columns: EPE (px), D1 (fraction), AUSE of data / model / total uncertainty, 95CI (fraction of
valid ground truths inside the 95 % interval), mean data uncertainty (px**2) and mean model
uncertainty U_m (px), as in the paper's tables. Aggregates are pixel-weighted means over images
(for AUSE this is the paper's protocol: per image, then weighted by valid pixels).

:data:`RANKING_COLUMNS` add, per uncertainty, two ranking measures in px that do not normalise by
the method's own EPE (so methods of different accuracy compare on one scale): the AURC (area
under the risk-coverage curve, :func:`bayesrisk.metrics.selective.aurc_score`) and the non-normalised
sparsification area (``ause_score(..., normalize=False)``: the area between the method's and the
oracle's mean-error-of-the-kept-pixels curves). They are in every row and summary, not in
:data:`COLUMNS`; pass ``COLUMNS + RANKING_COLUMNS`` to :func:`format_markdown_table` to show them.
"""
from __future__ import annotations

import csv
import io
import json
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..decomposition import HALF_GAUSSIAN_FACTOR
from ..metrics import ause_score, coverage_score, d1_error, epe, sparsification_curve
from ..metrics.selective import aurc_score

__all__ = ["evaluate_maps", "evaluate_prediction", "evaluate_predictor", "ground_truth", "StereoEvaluation", "COLUMNS",
           "RANKING_COLUMNS", "PERCENT_KEYS", "format_markdown_table"]

#: (key, header, format) of the table columns, in the paper's order.
COLUMNS = (
    ("epe", "EPE (px)", "{:.3f}"),
    ("d1", "D1 (%)", "{:.2f}"),
    ("ause_data", "AUSE data", "{:.4f}"),
    ("ause_model", "AUSE model", "{:.4f}"),
    ("ause_total", "AUSE total", "{:.4f}"),
    ("ci95", "95CI (%)", "{:.2f}"),
    ("mean_data", "mean U_d (px²)", "{:.4g}"),
    ("mean_model", "mean U_m (px)", "{:.4g}"),
)
#: (key, header, format) of the un-normalised ranking measures (px) of each uncertainty: AURC and
#: the sparsification area (AUSE without dividing by the image's EPE).
RANKING_COLUMNS = tuple((f"{measure}_{kind}", f"{label} {kind} (px)", "{:.4f}")
                        for measure, label in (("aurc", "AURC"), ("area", "sparsification area"))
                        for kind in ("data", "model", "total"))
#: Keys whose fractions the tables show in percent.
PERCENT_KEYS = frozenset({"d1", "ci95", "coverage", "kept"})


def evaluate_maps(gt, valid, disparity, *, data=None, model=None, lower=None, upper=None,
                  name="", seconds=float("nan"), curves=True) -> dict:
    """Metrics of one image's maps against its ground truth.

    Parameters
    ----------
    gt : (H, W) ground-truth disparity, px. valid : (H, W) bool mask of usable ground truth.
    disparity : (H, W) prediction, px.
    data, model : (H, W) data and model uncertainty as variances (px**2), or None.
    lower, upper : (H, W) interval bounds (px), or None.

    Returns a dict with the :data:`COLUMNS` keys (NaN where an input is missing), ``n_valid``,
    ``name``, ``seconds`` and, when ``curves``, sparsification curves of each uncertainty.
    """
    gt = np.asarray(gt, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(gt)
    disparity = np.asarray(disparity, dtype=np.float64)
    if gt.shape != disparity.shape or gt.shape != valid.shape:
        raise ValueError(f"shape mismatch: gt {gt.shape}, valid {valid.shape}, disparity {disparity.shape}")
    negative = valid & (gt < 0)
    if negative.any():
        raise ValueError(f"gt has {int(negative.sum())} negative values marked valid{f' in {name}' if name else ''}")
    row = {"name": name, "n_valid": int(valid.sum()), "seconds": float(seconds)}
    nan = float("nan")
    if row["n_valid"] == 0:
        warnings.warn(f"{name or 'image'}: no valid ground truth; its metrics are NaN and it is left out of "
                      "the aggregate", UserWarning, stacklevel=2)
        row.update({key: nan for key, _, _ in COLUMNS + RANKING_COLUMNS})
        return row
    y, p = gt[valid], disparity[valid]
    row["epe"] = float(epe(y, p))
    row["d1"] = float(d1_error(y, p))
    parts = {"data": data, "model": model}
    if data is not None and model is not None:
        parts["total"] = np.asarray(data, dtype=np.float64) + np.asarray(model, dtype=np.float64)
    elif data is not None:
        parts["total"] = data
    row_curves = {}
    for kind in ("data", "model", "total"):
        u = parts.get(kind)
        if u is None:
            row[f"ause_{kind}"] = row[f"aurc_{kind}"] = row[f"area_{kind}"] = nan
            continue
        u = np.asarray(u, dtype=np.float64)[valid]
        row[f"ause_{kind}"] = float(ause_score(y, p, u))
        row[f"area_{kind}"] = float(ause_score(y, p, u, normalize=False))
        row[f"aurc_{kind}"] = float(aurc_score(y, p, u))
        if curves:
            fr, curve, oracle = sparsification_curve(y, p, u)
            row_curves[kind] = {"fractions": np.asarray(fr).tolist(), "curve": np.asarray(curve).tolist(),
                                "oracle": np.asarray(oracle).tolist()}
    row["ci95"] = float(coverage_score(y, np.asarray(lower)[valid], np.asarray(upper)[valid])) \
        if lower is not None and upper is not None else nan
    row["mean_data"] = float(np.mean(np.asarray(data, dtype=np.float64)[valid])) if data is not None else nan
    row["mean_model"] = float(np.mean(HALF_GAUSSIAN_FACTOR * np.sqrt(np.asarray(model, dtype=np.float64)[valid]))) \
        if model is not None else nan
    if curves:
        row["curves"] = row_curves
    return row


def evaluate_prediction(pred, gt, valid, *, name="", seconds=float("nan"), curves=True) -> dict:
    """:func:`evaluate_maps` for a :class:`~bayesrisk.stereo.pipeline.StereoPrediction`."""
    return evaluate_maps(gt, valid, pred.disparity, data=pred.data_uncertainty, model=pred.model_uncertainty,
                         lower=pred.lower, upper=pred.upper, name=name, seconds=seconds, curves=curves)


@dataclass
class StereoEvaluation:
    """Rows of per-image metrics and their pixel-weighted aggregate."""

    rows: list = field(default_factory=list)
    predictions: list = field(default_factory=list)

    def add(self, row: dict, prediction=None) -> None:
        self.rows.append(row)
        if prediction is not None:
            self.predictions.append(prediction)

    def summary(self) -> dict:
        """Pixel-weighted mean of every column over the images with valid ground truth."""
        out = {"n_images": len(self.rows), "n_valid": int(sum(r["n_valid"] for r in self.rows))}
        for key, _, _ in COLUMNS + RANKING_COLUMNS:
            vals = [(r[key], r["n_valid"]) for r in self.rows
                    if r["n_valid"] and not math.isnan(r.get(key, math.nan))]
            weight = sum(n for _, n in vals)
            out[key] = float(sum(v * n for v, n in vals) / weight) if weight else float("nan")
        out["seconds_per_image"] = float(np.nanmean([r["seconds"] for r in self.rows])) if self.rows else float("nan")
        return out

    def table_rows(self, *, per_image=True, label="all"):
        rows = [dict(r) for r in self.rows] if per_image else []
        total = self.summary()
        total["name"] = label
        rows.append(total)
        return rows

    def to_markdown(self, *, per_image=True, label="all") -> str:
        return format_markdown_table(self.table_rows(per_image=per_image, label=label), first="image")

    def to_csv(self) -> str:
        buf = io.StringIO()
        keys = ["name", "n_valid"] + [k for k, _, _ in COLUMNS] + ["seconds"]
        writer = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        for row in self.table_rows():
            writer.writerow({k: row.get(k, row.get("seconds_per_image")) for k in keys})
        return buf.getvalue()

    def to_dict(self) -> dict:
        return {"per_image": self.rows, "summary": self.summary()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, default=float)


def ground_truth(sample, what="evaluate") -> tuple:
    """``(disparity float64 (H, W) px, valid bool (H, W))`` of a sample dict whose ``"disparity"``
    and ``"valid"`` are tensors or numpy arrays; a clear error when either is missing."""
    if "disparity" not in sample or "valid" not in sample:
        raise ValueError(f"sample {sample.get('name', '')!s} has no ground truth: {what} needs 'disparity' and 'valid'")
    arrays = []
    for key in ("disparity", "valid"):
        value = sample[key]
        arrays.append(value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value))
    return arrays[0].astype(np.float64, copy=False), arrays[1].astype(bool, copy=False)


def evaluate_predictor(predict, dataset, name_prefix="", *, curves=True) -> StereoEvaluation:
    """Evaluate any ``predict(left, right) -> StereoPrediction``-like callable on ``dataset``.

    Each item's maps go through :func:`evaluate_maps` (its name: ``name_prefix`` + the item's
    ``"name"`` or index; ``seconds``: wall time of the ``predict`` call; ``curves``: keep the
    sparsification curves in the rows).
    """
    evaluation = StereoEvaluation()
    for i in range(len(dataset)):
        s = dataset[i]
        t0 = time.perf_counter()
        p = predict(s["left"], s["right"])
        sec = time.perf_counter() - t0
        evaluation.add(evaluate_maps(*ground_truth(s), p.disparity,
                                     data=p.data_uncertainty, model=p.model_uncertainty, lower=p.lower,
                                     upper=p.upper, name=name_prefix + str(s.get("name", i)), seconds=sec,
                                     curves=curves))
    return evaluation


def format_markdown_table(rows, columns=COLUMNS, *, first="method", key="name") -> str:
    """The markdown table of ``rows`` (dicts), the package's one table writer.

    The first column, headed ``first``, holds ``row[key]``; then one per ``columns`` entry
    ``(key, header, format)`` (default: the paper's :data:`COLUMNS`). Fractions under
    :data:`PERCENT_KEYS` are shown in percent, missing or NaN values as "–", strings as they are.
    """
    lines = [f"| {first} | " + " | ".join(h for _, h, _ in columns) + " |", "|" + "---|" * (len(columns) + 1)]
    for row in rows:
        lines.append(f"| {row.get(key, '')} | " + " | ".join(_cell(row.get(k), f, k) for k, _, f in columns) + " |")
    return "\n".join(lines)


def _cell(value, fmt, key) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, str):
        return value
    return fmt.format(100 * value if key in PERCENT_KEYS else value)
