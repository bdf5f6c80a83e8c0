"""NUQ's training set: network embeddings and target disparities of sampled 1/4-grid cells.

Image pixel (y, x) lies in embedding cell (y // 4, x // 4) (the network input is padded at the
bottom and on the right, :func:`bayesrisk.stereo.inference.pad_to_multiple`). A cell's target is
the mean ground truth of its valid full-resolution pixels; cells with under half of their 16
pixels valid are skipped. Each image's cells are drawn by :func:`bayesrisk.scale.sample_pixels`
(``strategy="random"``).

Two kinds of target (the pipeline's ``nuq_target``): the cell's ground-truth disparity (the
paper's NUQ), or the network's *residual* there, ``point - ground truth`` (px), where ``point``
is the disparity the pipeline reports, read from the network's PMF on the pair as the pipeline
predicts it (``prepare``: resized by the inference scale, ground truth resampled with it). The
residual's kernel mean estimates the network's bias ``g_hat - g*`` at an embedding
(docs/algorithms.md, "The excess-risk model part").
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..scale.sampling import sample_pixels
from .inference import EMBEDDING_STRIDE, pad_to_multiple

__all__ = ["cell_targets", "cell_spread", "SCALED_RESIDUAL_FLOOR", "resize_ground_truth", "extract_embeddings"]

#: floor of a cell's data variance (px**2) when residuals are divided by its square root
SCALED_RESIDUAL_FLOOR = 0.01


def cell_targets(disparity: torch.Tensor, valid: torch.Tensor):
    """Per 4x4 cell of an (H, W) map: (mean valid disparity px, valid fraction), both (ceil(H/4), ceil(W/4))."""
    disp, valid = disparity.float(), valid.float()
    disp = torch.where(valid > 0, disp, 0.0)  # not disp * valid: NaN * 0 is NaN
    disp = pad_to_multiple(disp, EMBEDDING_STRIDE, mode="zero")[0][None, None]
    valid = pad_to_multiple(valid, EMBEDDING_STRIDE, mode="zero")[0][None, None]
    frac = F.avg_pool2d(valid, EMBEDDING_STRIDE)[0, 0]
    return F.avg_pool2d(disp, EMBEDDING_STRIDE)[0, 0] / frac.clamp_min(1e-6), frac


def cell_spread(data: torch.Tensor, grid) -> torch.Tensor:
    """(B, h, w) mean data variance + ``SCALED_RESIDUAL_FLOOR`` (px**2) of each 1/4-grid cell of a
    (B, H, W) data-variance map (:func:`cell_targets` over all pixels: the in-image pixels of edge
    cells), on a ``grid`` (h, w) of at least ceil(H/4) x ceil(W/4) cells (extra cells repeat the
    last one)."""
    cells = torch.stack([cell_targets(d, torch.ones_like(d, dtype=torch.bool))[0] for d in data])
    cells = cells.double() + SCALED_RESIDUAL_FLOOR
    rows, cols = grid
    cells = F.pad(cells[:, None], (0, max(0, cols - cells.shape[-1]), 0, max(0, rows - cells.shape[-2])),
                  mode="replicate")[:, 0]
    return cells[:, :rows, :cols]


def resize_ground_truth(disparity: torch.Tensor, valid: torch.Tensor, size):
    """(H, W) ground truth and valid mask -> ``size`` (h, w) by nearest neighbour, the disparity
    multiplied by the horizontal factor ``w / W`` (px of the resized pair)."""
    if tuple(disparity.shape) == tuple(size):
        return disparity, valid
    factor = size[1] / disparity.shape[1]
    disp = torch.where(valid.bool(), disparity.float(), 0.0)
    disp = F.interpolate(disp[None, None], size=tuple(size), mode="nearest")[0, 0] * factor
    valid = F.interpolate(valid.float()[None, None], size=tuple(size), mode="nearest")[0, 0] > 0.5
    return disp, valid


@torch.no_grad()
def extract_embeddings(forward, dataset, *, pixels_per_image, max_pixels, seed, verbose=0, point=None,
                       prepare=None, spread=None):
    """Embeddings and targets of up to ``pixels_per_image`` valid cells per image of ``dataset``.

    ``forward(left, right) -> (logits, embeddings (1, E, h, w))`` runs the network.
    ``point(logits) -> (1, h', w')`` disparity px: given, the targets are the residuals
    ``point - ground truth`` of each cell (mean over its valid pixels), else the ground truth.
    ``spread(logits) -> (1, h', w')`` data variance px**2: given (with ``point``), each residual
    is divided by the square root of its cell's :func:`~bayesrisk.stereo.uncertainty.cell_spread`
    (the "scaled_residual" target).
    ``prepare(left, right) -> (left, right)``: the (1, 3, H, W) pair as the network sees it
    (e.g. resized by the inference scale; the ground truth is resampled to its size with
    :func:`resize_ground_truth`); None: unchanged. Image ``i``
    draws its cells with ``sample_pixels(cells, pixels_per_image, seed=[seed, i])`` (the same
    picks as ``default_rng([seed, i])`` choosing among the valid cells in row-major order); beyond
    ``max_pixels`` in total a uniform subsample (``default_rng([seed, 2**20])``) is kept, in
    dataset order.

    Returns
    -------
    embeddings : ndarray (n, E) float32
    targets : ndarray (n,) float32, px (of the pair as ``prepare`` gives it)
    """
    from tqdm.auto import tqdm

    budget = int(pixels_per_image)
    if budget < 1:
        raise ValueError(f"nuq_pixels_per_image must be >= 1, got {budget}")
    feats, ys = [], []
    for i in tqdm(range(len(dataset)), desc="NUQ embeddings", disable=not verbose, leave=False):
        sample = dataset[i]
        left, right = sample["left"].unsqueeze(0), sample["right"].unsqueeze(0)
        if prepare is not None:
            left, right = prepare(left, right)
        logits, emb = forward(left, right)
        gt, valid = resize_ground_truth(sample["disparity"], sample["valid"], left.shape[-2:])
        if point is not None:
            gt = torch.where(valid.bool(), point(logits)[0].float() - gt.float(), 0.0)
        mean, frac = cell_targets(gt, valid)
        if point is not None and spread is not None:
            mean = mean / torch.sqrt(cell_spread(spread(logits).float(), tuple(mean.shape))[0]).float()
        emb = emb[0, :, : frac.shape[0], : frac.shape[1]]
        pick = torch.from_numpy(sample_pixels((frac >= 0.5).numpy(), budget, seed=[int(seed), i]))
        if len(pick) == 0:
            continue
        rows, cols = pick // frac.shape[1], pick % frac.shape[1]
        feats.append(emb[:, rows, cols].T.numpy().astype(np.float32))
        ys.append(mean[rows, cols].numpy().astype(np.float32))
    if not feats:
        raise ValueError("no valid ground-truth pixels in the dataset: cannot fit the model-uncertainty estimator")
    X, y = np.concatenate(feats), np.concatenate(ys)
    if len(X) > int(max_pixels):
        keep = np.random.default_rng([int(seed), 1 << 20]).choice(len(X), int(max_pixels), replace=False)
        keep.sort()
        X, y = X[keep], y[keep]
    return X, y
