"""Calibration of a stereo pipeline's uncertainty on held-out scenes (docs/calibration.md).

On sampled valid pixels of calibration scenes the raw predictions give errors e, data
variances U_d and tau**2 (px**2). The core :func:`bayesrisk.calibration.fit_risk_scales` fits
scales a, b >= 0 with total = a U_d + b tau**2 by Gaussian maximum likelihood, and the sorted
normalised scores |e| / total**g give a split-conformal interval
``mean -/+ q total**g`` of any level (q: the :func:`~bayesrisk.calibration.conformal_rank`-th
smallest score; g the score exponent, 0.5 = the standard deviation). The result is the
pipeline's ``calibration_`` dict:

``data_scale`` (a), ``model_scale`` (b, 0 without a model part; the first model part's when
there are several), ``model_parts`` (the names of the model parts it was fitted for, e.g.
``["nuq", "left_right"]``; a calibration saved without it: one, the pipeline's), ``model_scales``
(one scale per model part), ``score_exponent`` (g; a
calibration saved without it has 0.5), ``scores`` (sorted float32, at
most ``MAX_STORED_SCORES`` evenly spaced order statistics), ``n_pixels``, ``scenes`` (names),
``nll`` (per-pixel Gaussian NLL of the fit, nats), ``coverage_before`` (share of errors inside
the uncalibrated Gaussian 95 % interval), and the pipeline's ``point_estimate`` / ``mode_radius``
it was fitted for (:func:`point_setting`; ``predict`` refuses a calibration of another point).
"""
from __future__ import annotations

import numpy as np
import torch

from .._risk_scales import _warn_infinite, conformal_rank, fit_risk_scales
from ..decomposition import gaussian_interval
from .evaluation import ground_truth

__all__ = ["MAX_STORED_SCORES", "check_score_exponent", "calibration_parts", "calibration_record", "check_calibration_fits", "calibration_pixels", "fit_calibration", "conformal_quantile", "calibrated_maps",
           "point_setting"]

#: Calibration scores kept (as evenly spaced order statistics): the same quantiles, a small file.
MAX_STORED_SCORES = 100_000


def calibration_pixels(predict, dataset, *, pixels_per_image, seed):
    """Errors and variance parts of up to ``pixels_per_image`` valid pixels per image.

    ``predict(left, right)`` gives the raw :class:`StereoPrediction`; image ``i`` draws its pixels
    with ``default_rng([seed, 7, i])``. Returns e (n,) px, parts (n, 1 + m) px**2 (U_d, then the
    m model parts: ``model_parts`` where the prediction has several, else its tau**2) and the
    names of the images.
    """
    errors, parts, names = [], [], []
    for i in range(len(dataset)):
        sample = dataset[i]
        gt, valid = ground_truth(dict(sample, name=sample.get("name", i)), "calibration")
        pred = predict(sample["left"], sample["right"])
        idx = np.flatnonzero(valid.ravel())
        if len(idx) == 0:
            continue
        rng = np.random.default_rng([int(seed), 7, i])
        if len(idx) > pixels_per_image:
            idx = np.sort(rng.choice(idx, int(pixels_per_image), replace=False))
        errors.append(pred.disparity.ravel()[idx].astype(np.float64) - gt.ravel()[idx])
        cols = [pred.data_uncertainty.ravel()[idx]]
        if pred.model_parts is not None:
            cols += [part.ravel()[idx] for part in pred.model_parts]
        elif pred.model_uncertainty is not None:
            cols.append(pred.model_uncertainty.ravel()[idx])
        parts.append(np.stack(cols, axis=1).astype(np.float64))
        names.append(str(sample.get("name", i)))
    if not errors:
        raise ValueError("no valid ground-truth pixels in the calibration dataset")
    return np.concatenate(errors), np.concatenate(parts), names


def check_score_exponent(score_exponent) -> float:
    """``score_exponent`` checked: a real number in (0, 2] (the interval's half-width grows as
    total**g; 0.5 is the standard deviation)."""
    if isinstance(score_exponent, bool) or not isinstance(score_exponent, (int, float, np.integer, np.floating)) \
            or not 0 < score_exponent <= 2:
        raise ValueError(f"score_exponent must be a number in (0, 2] (half-width = q * total**score_exponent; "
                         f"0.5: q standard deviations), got {score_exponent!r}")
    return float(score_exponent)


def fit_calibration(e, Z, names, *, test_level=0.05, score_exponent=0.5, model_parts=None) -> dict:
    """The ``calibration_`` dict (module doc) of errors e (n,) px and parts Z (n, 1 + m) px**2
    (U_d and the m model parts named ``model_parts``); the conformal scores are
    ``|e| / total**score_exponent``."""
    g = check_score_exponent(score_exponent)
    scales, info = fit_risk_scales(Z, e ** 2, test_level=test_level)
    total = Z @ scales
    scores = np.sort(np.abs(e) / np.maximum(total, 1e-12) ** g)
    if len(scores) > MAX_STORED_SCORES:
        scores = scores[np.linspace(0, len(scores) - 1, MAX_STORED_SCORES).round().astype(np.int64)]
    return {
        "data_scale": float(scales[0]),
        "model_scale": float(scales[1]) if len(scales) > 1 else 0.0,
        "model_parts": list(model_parts or ()), "model_scales": [float(v) for v in scales[1:]],
        "score_exponent": g,
        "scores": scores.astype(np.float32),
        "n_pixels": int(len(e)), "scenes": names, "nll": float(info["nll"]),
        "coverage_before": float(np.mean(np.abs(e) <= gaussian_interval(0.0, np.sqrt(Z.sum(axis=1)))[1])),
    }


def calibration_parts(calibration: dict, pipeline_params: dict) -> tuple:
    """The model parts a calibration was fitted for (a calibration saved before the option
    held one: the pipeline's ``model_uncertainty``, or none without it)."""
    if "model_parts" in calibration:
        return tuple(calibration["model_parts"])
    name = pipeline_params.get("model_uncertainty")
    return () if name is None else (name,)


def calibration_record(calibration: dict) -> dict:
    """``calibration`` without its conformal ``scores`` (what the JSON records and the model
    file's metadata hold)."""
    return {k: v for k, v in calibration.items() if k != "scores"}


#: the left-right window of a calibration saved before calibrations recorded it (the only one then)
EARLIER_LEFT_RIGHT_WINDOW = 15


def check_calibration_fits(calibration: dict, pipeline_params: dict, part_names) -> None:
    """Refuse a calibration fitted for another disparity point, other model parts or another
    left-right window than the pipeline's parameters now give (``part_names``: its model
    strategy's)."""
    again = "call calibrate() again (or predict(..., calibrated=False))"
    if point_setting(calibration) != point_setting(pipeline_params):
        raise ValueError(f"the calibration was fitted for the disparity {point_setting(calibration)}, the pipeline now "
                         f"reads {point_setting(pipeline_params)}: {again}")
    fitted = calibration_parts(calibration, pipeline_params)
    if fitted != tuple(part_names):
        raise ValueError(f"the calibration was fitted for the model parts {list(fitted)}, the pipeline now has "
                         f"{list(part_names)} (left_right={pipeline_params.get('left_right', False)}): {again}")
    if "left_right" in fitted:
        window = int(calibration.get("left_right_window", EARLIER_LEFT_RIGHT_WINDOW))
        if window != int(pipeline_params["left_right_window"]):
            raise ValueError(f"the calibration's left-right part was fitted with left_right_window={window}, the "
                             f"pipeline now has {pipeline_params['left_right_window']}: "
                             f"set_params(left_right_window={window}) or {again}")


def point_setting(params: dict) -> str:
    """The disparity point estimate named by ``params`` (pipeline parameters or a calibration
    dict; a calibration written before the option had the PMF mean): "mean", "median" or
    "mode (radius R)"."""
    estimate = params.get("point_estimate", "mean")
    return f"mode (radius {int(params.get('mode_radius', 4))})" if estimate == "mode" else str(estimate)


def conformal_quantile(scores, confidence_level: float) -> float:
    """Split-conformal quantile of sorted ``scores`` at ``confidence_level``; with too few scores
    for the level it is inf and an :class:`~bayesrisk.calibration.InfiniteIntervalWarning` says so
    (as the tabular calibrator does)."""
    k = conformal_rank(len(scores), confidence_level)
    if k > len(scores):
        _warn_infinite(len(scores), confidence_level, interval="[0, inf) px")
        return float("inf")
    return float(scores[k - 1])


def calibrated_maps(calibration: dict, mean, data, model, confidence_level, model_parts=None):
    """Scaled parts ``a U_d``, ``b tau**2`` (px**2; with several ``model_parts``, the model map
    is ``sum_j b_j part_j``) and the conformal bounds ``[max(mean - q total**g, 0), mean + q total**g]``
    (px; g the calibration's ``score_exponent``). Returns (data, model, bounds)."""
    data = data * calibration["data_scale"]
    if model_parts is not None:
        scales = calibration["model_scales"]
        if len(scales) != len(model_parts):
            raise ValueError(f"the calibration has {len(scales)} model scales for {len(model_parts)} model parts")
        model = sum(scale * part.double() for scale, part in zip(scales, model_parts))
    elif model is not None:
        model = model * calibration["model_scale"]
    q = conformal_quantile(calibration["scores"], confidence_level)
    g = float(calibration.get("score_exponent", 0.5))
    total = data.double() + (0.0 if model is None else model.double())
    half = q * (torch.sqrt(total) if g == 0.5 else total.clamp_min(0) ** g).float()
    return data, model, [(mean - half).clamp_min(0), mean + half]
