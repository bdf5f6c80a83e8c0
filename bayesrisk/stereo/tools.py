"""The uncertainty tools for stereo: accepted pixels, noisy ground truth, pairs to label,
domain shift (see docs/uncertainty_tools.md).

These wrap the general tools of :mod:`bayesrisk.tools.selection`, :mod:`bayesrisk.tools.curation`,
:mod:`bayesrisk.tools.acquisition` and :mod:`bayesrisk.tools.shift` around a fitted
:class:`~bayesrisk.stereo.StereoUncertaintyPipeline` and a dataset of stereo samples
(dicts with ``left``, ``right`` and, for curation, ``disparity``/``valid``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.base import clone
from sklearn.utils.validation import check_is_fitted

from ..tools.acquisition import check_top_n
from ..tools.curation import noise_scores
from ..tools.selection import accepted_pixels
from ..tools.shift import CombinedShiftReference, ShiftReference

__all__ = [
    "accepted_pixels",
    "write_mask_png",
    "predict_dataset",
    "StereoNoiseReport",
    "rank_noisy_pixels",
    "rank_pairs_for_labeling",
    "SHIFT_QUANTITIES",
    "ANY_QUANTITY",
    "query_features",
    "shift_values",
    "shift_reference_from_dataset",
    "shift_reference_from_embeddings",
    "shift_report",
]

_PAIR_STATISTICS = ("mean", "p90", "p95", "p99")


def _name(sample, i):
    return str(sample.get("name", i)) if isinstance(sample, dict) else str(i)


def write_mask_png(path, mask, *, overwrite=False):
    """Write a boolean (H, W) mask as an 8-bit PNG (255 = True), atomically.

    Parameters
    ----------
    path : path of the ``.png`` to write
    mask : bool array-like of shape (H, W)
    overwrite : bool, default=False
        Replace an existing file (otherwise ``FileExistsError``).
    """
    import cv2

    from ..persistence import atomic_write_bytes

    m = np.asarray(mask)
    if m.dtype != bool or m.ndim != 2:
        raise ValueError(f"mask must be a boolean (H, W) array, got {m.dtype} of shape {m.shape}")
    ok, buf = cv2.imencode(".png", m.astype(np.uint8) * 255)
    if not ok:
        raise RuntimeError(f"could not encode {path} as PNG")
    return atomic_write_bytes(buf.tobytes(), path, overwrite=overwrite)


def predict_dataset(pipe, dataset, *, calibrated=True):
    """Yield ``(index, name, sample, prediction)`` for every sample of ``dataset``.

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline
    dataset : sequence of stereo samples (``left``, ``right`` tensors (3, H, W))
    calibrated : bool, default=True
        Passed to ``pipe.predict``: False gives the raw maps (PMF variance, ``tau^2``) of a
        calibrated pipeline.
    """
    check_is_fitted(pipe, "model_")
    if len(dataset) == 0:
        raise ValueError("dataset is empty")
    for i in range(len(dataset)):
        sample = dataset[i]
        yield i, _name(sample, i), sample, pipe.predict(sample["left"], sample["right"], calibrated=calibrated)


def _model_map(pred, name):
    if pred.model_uncertainty is None:
        raise ValueError(f"pair {name}: the pipeline gives no model uncertainty "
                         "(fit it with model_uncertainty='nuq')")
    return pred.model_uncertainty


# --------------------------------------------------------------------------- curation
@dataclass(frozen=True)
class StereoNoiseReport:
    """Per-pixel noise scores ``|d - d_gt| / sqrt(U_d)`` of the ground truth of a dataset.

    Attributes
    ----------
    names : list of str
    scores : list of ndarray (H, W) float32
        Noise score per pixel, NaN where the ground truth is invalid.
    image_score : ndarray of shape (n_images,)
        Share of an image's valid pixels whose score exceeds ``threshold``.
    threshold : float
        Score above which a pixel counts as suspicious (in data stds).
    """

    names: list
    scores: list
    image_score: np.ndarray
    threshold: float

    def pixel_ranking_mask(self, fraction) -> list:
        """Masks of the globally top-``fraction`` most suspicious valid pixels, per image."""
        if not 0.0 <= float(fraction) <= 1.0:
            raise ValueError(f"fraction must lie in [0, 1], got {fraction!r}")
        flat = np.concatenate([s[np.isfinite(s)] for s in self.scores])
        k = int(round(float(fraction) * flat.size))
        if k == 0:
            return [np.zeros(s.shape, bool) for s in self.scores]
        cut = np.partition(flat, flat.size - k)[flat.size - k]
        return [np.isfinite(s) & (s >= cut) for s in self.scores]

    def to_markdown(self) -> str:
        """Images ranked by their share of suspicious pixels."""
        rows = [f"| rank | image | pixels above {self.threshold:g} data std (%) |", "|---:|---|---:|"]
        for rank, i in enumerate(np.argsort(-self.image_score, kind="stable"), start=1):
            rows.append(f"| {rank} | {self.names[i]} | {100 * self.image_score[i]:.2f} |")
        return "\n".join(rows)


def rank_noisy_pixels(pipe, dataset, *, normalize="data", threshold=3.0) -> StereoNoiseReport:
    """Score every valid ground-truth pixel by its residual in units of the data std.

    The scores are in-sample when ``dataset`` is the training set (the network has seen the
    labels); a network trained a few epochs, or with TSUD, fits wrong labels slowly, so
    they still stand out. For out-of-fold scores, fit pipelines on folds of the scenes
    and call this on each held-out fold.

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline
    dataset : samples with ``left``, ``right``, ``disparity`` and ``valid``
    normalize : {"data", "total", "none"}, default="data"
        See :func:`bayesrisk.tools.curation.noise_scores` ("none": plain |residual|, px).
    threshold : float, default=3.0
        Score above which a pixel counts as suspicious for ``image_score``.

    Returns
    -------
    StereoNoiseReport
    """
    names, scores, shares = [], [], []
    for i, name, sample, pred in predict_dataset(pipe, dataset):
        if "disparity" not in sample or "valid" not in sample:
            raise ValueError(f"sample {name} has no ground truth ('disparity' and 'valid')")
        gt = np.asarray(sample["disparity"], dtype=np.float64)
        valid = np.asarray(sample["valid"], dtype=bool)
        z = noise_scores(np.where(valid, gt, pred.disparity), pred.decomposition, normalize=normalize)
        z = np.where(valid, z, np.nan).astype(np.float32)
        names.append(name)
        scores.append(z)
        shares.append(float(np.mean(z[valid] > threshold)) if valid.any() else 0.0)
    return StereoNoiseReport(names=names, scores=scores, image_score=np.array(shares),
                             threshold=float(threshold))


# --------------------------------------------------------------------------- acquisition
def _pair_statistic(values, statistic):
    if statistic == "mean":
        return float(np.mean(values))
    return float(np.percentile(values, float(statistic[1:])))


def rank_pairs_for_labeling(pipe, dataset, *, by="model", statistic="mean", n=None):
    """Rank stereo pairs for annotation by their mean or upper-percentile uncertainty.

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline
    dataset : samples with ``left`` and ``right`` (ground truth not needed)
    by : {"model", "total", "data"}, default="model"
        Map that scores the pixels. "model": the raw NUQ ``tau^2`` (uncalibrated, as
        :func:`shift_values`: a calibrated pipeline's ``b tau^2`` is 0 everywhere when b = 0,
        as for the shipped model, and would rank nothing); "total" and "data": the maps
        ``pipe.predict`` returns, i.e. the calibrated ``a U_d + b tau^2`` and ``a U_d`` of a
        calibrated pipeline (the raw ones otherwise).
    statistic : {"mean", "p90", "p95", "p99"}, default="mean"
        How a pair's map is summarised ("p90": its 90th percentile, which favours pairs
        with an unfamiliar region over uniformly harder ones).
    n : int or None
        Return the top ``n`` only.

    Returns
    -------
    order : ndarray of int
        Dataset indices, most informative first.
    scores : ndarray of shape (len(dataset),)
        Each pair's statistic (dataset order), px**2 of the input.
    """
    if by not in ("model", "total", "data"):
        raise ValueError(f"by must be 'model', 'total' or 'data', got {by!r}")
    if statistic not in _PAIR_STATISTICS:
        raise ValueError(f"statistic must be one of {_PAIR_STATISTICS}, got {statistic!r}")
    if n is not None:
        n = check_top_n(n, len(dataset))
    scores = []
    for _, name, _, pred in predict_dataset(pipe, dataset, calibrated=by != "model"):
        if by == "model":
            _model_map(pred, name)
        scores.append(_pair_statistic(pred.decomposition.get(by), statistic))
    scores = np.array(scores)
    order = np.argsort(-scores, kind="stable")
    return (order if n is None else order[:n]), scores


# --------------------------------------------------------------------------- domain shift
#: what a stereo shift reference summarises, per cell of the NUQ query grid -> its report label
SHIFT_QUANTITIES = {"tau2": "tau^2", "distance": "NN distance", "data": "U_d", "model": "U_m"}
#: the quantities read from NUQ's query cells (the others come from the prediction's maps)
_NUQ_QUANTITIES = ("tau2", "distance")
#: the quantities read from the uncalibrated prediction's maps -> its attribute
_MAP_QUANTITIES = {"data": "data_uncertainty", "model": "model_uncertainty"}
#: the ``quantity`` of a reference that combines all of SHIFT_QUANTITIES (a pair is as shifted
#: as its most extreme quantity, :class:`~bayesrisk.tools.shift.CombinedShiftReference`)
ANY_QUANTITY = "any"


def _check_quantity(quantity):
    if not isinstance(quantity, str) or quantity not in SHIFT_QUANTITIES:
        raise ValueError(f"quantity must be one of {tuple(SHIFT_QUANTITIES)}, got {quantity!r}")
    return quantity


def _reference_quantities(quantity):
    """The stereo quantities of a reference's ``quantity``: one name, ``"any"`` (all) or a
    sequence of names (combined). Returns (list of names, combined?)."""
    if isinstance(quantity, str):
        if quantity == ANY_QUANTITY:
            return list(SHIFT_QUANTITIES), True
        return [_check_quantity(quantity)], False
    names = [_check_quantity(q) for q in quantity]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"a combined quantity needs distinct names of {tuple(SHIFT_QUANTITIES)}, got {quantity!r}")
    return names, True


def _check_nuq(pipe):
    check_is_fitted(pipe, "model_")
    if getattr(pipe, "nuq_", None) is None:
        raise ValueError("the pipeline has no fitted NUQ (fit it with model_uncertainty='nuq')")


def query_features(pipe, left, right):
    """NUQ features (n_cells, d) of one pair: the network's 1/4-grid embeddings at the
    prediction's inference scale, every ``nuq_query_stride``-th cell, projected as for NUQ.

    What :func:`shift_values` scores with the pipeline's NUQ (``tau2`` or ``distance``); a
    ``ValueError`` when the pipeline has no fitted NUQ."""
    import torch

    from .uncertainty import project

    _check_nuq(pipe)
    with torch.no_grad():  # the same checked, resized input as predict's
        _, lt, rt, *_ = pipe._network_input(left, right)
        _, emb = pipe._forward(lt, rt)
    stride = int(pipe.nuq_query_stride)
    emb = emb[:, :, ::stride, ::stride]
    flat = emb.permute(0, 2, 3, 1).reshape(-1, emb.shape[1]).numpy()
    return project(flat, getattr(pipe, "embedding_projection_", None))


def _cell_values(nuq, Z, quantity):
    if quantity == "tau2":
        return np.asarray(nuq.predict_uncertainty(Z).model, dtype=np.float64)
    return nuq.neighbor_distance(Z, n_neighbors=1)


def shift_values(pipe, left, right, quantity="tau2"):
    """Per-cell values that a stereo shift reference summarises, for one pair.

    One network pass (at the pipeline's inference scale) gives the 1/4-grid embeddings; on
    every ``nuq_query_stride``-th cell, projected as for NUQ:

    - ``"tau2"``: NUQ's raw model variance ``tau^2 = sigma^2 / (S + p_N)`` in px**2 of the
      network's input (uncalibrated: a calibrated pipeline's ``b tau^2`` can be 0 everywhere,
      as the shipped model's b = 0);
    - ``"distance"``: the distance to the nearest NUQ training embedding, in bandwidths
      (:meth:`~bayesrisk.nuq.NUQKernelRegressor.neighbor_distance`): unfamiliarity alone,
      without the local label variance and without ``tau^2``'s ceiling ``v / p_N``;
    - ``"data"``: the network's own uncalibrated data uncertainty (``predict(...,
      calibrated=False).data_uncertainty``, px**2 of the input) on a grid of the same density
      (every ``4 * nuq_query_stride``-th pixel in each direction): the network's confidence, the
      classical out-of-distribution baseline (docs/uncertainty_tools.md §4). Needs no NUQ, but no
      embeddings reference either;
    - ``"model"``: the uncalibrated model part on the same grid (``model_uncertainty``, px**2:
      ``tau**2`` for disparity targets, the estimated squared local bias for residual
      ``nuq_target`` values), what a user of the decomposition sees as "model uncertainty".

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline with NUQ
    left, right : a pair, as for ``pipe.predict`` (one pair)
    quantity : {"tau2", "distance", "data", "model"}, "any" (all four) or a sequence of them, default="tau2"

    Returns
    -------
    ndarray of shape (n_cells,), or a dict quantity -> array for "any" or a sequence
    """
    names, many = _reference_quantities(quantity)
    out = {}
    if any(q in _NUQ_QUANTITIES for q in names):
        Z = query_features(pipe, left, right)
        out.update({q: _cell_values(pipe.nuq_, Z, q) for q in names if q in _NUQ_QUANTITIES})
    maps = [q for q in names if q in _MAP_QUANTITIES]
    if maps:
        check_is_fitted(pipe, "model_")
        step = 4 * int(pipe.nuq_query_stride)
        pred = pipe.predict(left, right, calibrated=False)
        for q in maps:
            value = getattr(pred, _MAP_QUANTITIES[q])
            if value is None:
                raise ValueError(f"quantity {q!r} needs a pipeline with a model part (model_uncertainty='nuq')")
            out[q] = np.asarray(value, dtype=np.float64)[::step, ::step].ravel()
    return out if many else out[names[0]]


def _dataset_values(pipe, dataset, quantities):
    """Names of the pairs and, per quantity, the list of their per-cell values."""
    if len(dataset) == 0:
        raise ValueError("dataset is empty")
    if any(q in _NUQ_QUANTITIES for q in quantities):
        _check_nuq(pipe)
    names, values = [], {q: [] for q in quantities}
    for i in range(len(dataset)):
        sample = dataset[i]
        names.append(_name(sample, i))
        for q, v in shift_values(pipe, sample["left"], sample["right"], tuple(quantities)).items():
            values[q].append(v)
    return names, values


def shift_reference_from_dataset(pipe, dataset, *, quantity="tau2",
                                 **reference_params) -> ShiftReference | CombinedShiftReference:
    """A shift reference from in-domain images.

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline (with NUQ)
    dataset : in-domain samples, ideally not the training images (a validation split)
    quantity : {"tau2", "distance", "data", "model", "any"} or a sequence of the first four, default="tau2"
        What is summarised per image (:func:`shift_values`). "any" or a sequence: a
        :class:`~bayesrisk.tools.shift.CombinedShiftReference` of those quantities ("any": all
        four), whose report scores a pair by its most extreme quantity and flags it by the
        Bonferroni tail (the data uncertainty and ``tau^2`` catch different shifts,
        docs/uncertainty_tools.md §4).
    **reference_params : passed to every ``ShiftReference``.

    Returns
    -------
    ShiftReference, or CombinedShiftReference (its quantities: the report labels of
    ``SHIFT_QUANTITIES``)
    """
    names, combined = _reference_quantities(quantity)
    _, values = _dataset_values(pipe, dataset, names)
    if combined:
        return CombinedShiftReference(quantities=[SHIFT_QUANTITIES[q] for q in names],
                                      reference_params=reference_params).fit(
            {SHIFT_QUANTITIES[q]: v for q, v in values.items()})
    return ShiftReference(**{"quantity": SHIFT_QUANTITIES[names[0]], **reference_params}).fit(values[names[0]])


def shift_reference_from_embeddings(pipe, *, quantity="tau2", block_size=None, max_images=32, pixels_per_image=256,
                                    n_folds=8, random_state=None, **reference_params) -> ShiftReference:
    """A shift reference from the pipeline's stored NUQ training embeddings (no images needed).

    The embeddings are stored image by image (``nuq_pixels_per_image`` cells each when the
    images have that many valid cells), so contiguous blocks of ``block_size`` rows stand
    for training images. Up to ``max_images`` blocks are split into ``n_folds`` folds; each
    fold's cells get their ``quantity`` from a NUQ (same bandwidth) refitted without that
    fold's blocks, so a block is scored like a new in-domain image. The refit has
    ``1/n_folds`` fewer samples, which can raise ``tau^2`` by up to ``n_folds / (n_folds - 1)``
    (where the kernel mass dominates the prior) and the distances slightly; the reference is
    then slightly conservative (fewer images flagged), so keep ``n_folds`` large.

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline with ``model_uncertainty="nuq"``
    quantity : {"tau2", "distance"}, default="tau2"
        What is summarised per image (:func:`shift_values`).
    block_size : int or None
        Rows per pseudo-image (default ``pipe.nuq_pixels_per_image``).
    max_images : int, default=32
    pixels_per_image : int, default=256
        Cells scored per block.
    n_folds : int, default=8
        Folds over the blocks (at most one block per fold when there are fewer blocks).
    random_state : int or None, default=None
        Seeds the choice of blocks, folds and scored cells (and the ``ShiftReference``'s
        subsample unless ``reference_params`` sets its own).
    **reference_params : passed to ``ShiftReference``.

    Returns
    -------
    ShiftReference

    Notes
    -----
    When training images had fewer valid cells than ``nuq_pixels_per_image`` or the total
    was capped at ``nuq_max_pixels``, blocks straddle images (the shipped model: 212 training
    images subsampled to 60 000 cells, blocks of 1 500 rows, mostly synthetic scenes); a
    reference from held-out images (:func:`shift_reference_from_dataset`) is then more
    faithful.
    """
    if quantity == ANY_QUANTITY or _check_quantity(quantity) not in _NUQ_QUANTITIES:
        raise ValueError(f"quantity={quantity!r} needs images (the stored embeddings have no PMF): use "
                         f"shift_reference_from_dataset(pipe, held-out pairs, quantity={quantity!r})")
    check_is_fitted(pipe, "model_")
    X = getattr(pipe, "nuq_train_embeddings_", None)
    y = getattr(pipe, "nuq_train_targets_", None)
    if X is None or getattr(pipe, "nuq_", None) is None:
        raise ValueError("the pipeline has no stored NUQ embeddings (fit it with model_uncertainty='nuq')")
    size = int(pipe.nuq_pixels_per_image if block_size is None else block_size)
    if size < 1 or int(n_folds) < 2:
        raise ValueError(f"block_size must be >= 1 and n_folds >= 2, got {size} and {n_folds}")
    n_blocks = len(X) // size
    if n_blocks < 2:
        raise ValueError(f"{len(X)} stored embeddings make only {n_blocks} blocks of {size}; "
                         "need at least 2 (lower block_size or use shift_reference_from_dataset)")
    n_folds = min(int(n_folds), n_blocks)
    rng = np.random.default_rng(random_state)
    blocks = np.sort(rng.choice(n_blocks, min(int(max_images), n_blocks), replace=False))
    folds = np.array_split(rng.permutation(blocks), int(n_folds))
    nuq = clone(pipe.nuq_).set_params(bandwidth=np.asarray(pipe.nuq_.bandwidth_, dtype=np.float64))
    maps = []
    for fold in folds:
        out = np.zeros(len(X), bool)
        for b in fold:
            out[b * size:(b + 1) * size] = True
        fitted = clone(nuq).fit(X[~out], y[~out])
        for b in fold:
            rows = b * size + np.sort(rng.choice(size, min(int(pixels_per_image), size), replace=False))
            maps.append(_cell_values(fitted, X[rows], quantity))
    return ShiftReference(**{"quantity": SHIFT_QUANTITIES[quantity], "random_state": random_state,
                             **reference_params}).fit(maps)


def shift_report(pipe, reference, dataset, *, quantity=None):
    """Shift report of the pairs of ``dataset`` against ``reference``.

    Parameters
    ----------
    pipe : fitted StereoUncertaintyPipeline (with NUQ)
    reference : ShiftReference or CombinedShiftReference
        From :func:`shift_reference_from_dataset` or :func:`shift_reference_from_embeddings`.
    dataset : samples with ``left`` and ``right``
    quantity : {"tau2", "distance", "data"} or None
        None: the one the reference was built with (read from its ``quantity`` label; a
        combined reference always scores its own quantities).

    Returns
    -------
    ShiftReport
        One row per pair; ``report.summary_line(i)`` is a printable line.
    """
    by_label = {label: key for key, label in SHIFT_QUANTITIES.items()}
    if isinstance(reference, CombinedShiftReference):
        check_is_fitted(reference, "references_")
        if quantity is not None:
            raise ValueError(f"a combined reference scores its own quantities {list(reference.quantities)}: "
                             "leave quantity=None")
        unknown = [label for label in reference.quantities if label not in by_label]
        if unknown:
            raise ValueError(f"the combined reference summarises {unknown[0]!r}, not one of the stereo "
                             f"quantities' labels {tuple(by_label)}")
        names, values = _dataset_values(pipe, dataset, [by_label[label] for label in reference.quantities])
        return reference.score({SHIFT_QUANTITIES[q]: v for q, v in values.items()}, names=names)
    check_is_fitted(reference, "statistics_")
    if quantity is None:
        if reference.quantity not in by_label:
            raise ValueError(f"the reference summarises {reference.quantity!r}, not one of the stereo quantities "
                             f"{tuple(SHIFT_QUANTITIES)}: pass quantity=")
        quantity = by_label[reference.quantity]
    names, values = _dataset_values(pipe, dataset, [_check_quantity(quantity)])
    return reference.score(values[quantity], names=names)
