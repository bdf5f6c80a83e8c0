"""NUQ's training set: network embeddings and target disparities of sampled 1/4-grid cells.

Image pixel (y, x) lies in embedding cell (y // 4, x // 4) (the network input is padded at the
bottom and on the right, see ``StereoUncertaintyPipeline._forward``). A cell's target is the
mean ground truth of its valid full-resolution pixels; cells with under half of their 16
pixels valid are skipped.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["cell_targets", "extract_embeddings"]


def cell_targets(disparity: torch.Tensor, valid: torch.Tensor):
    """Per 4x4 cell of an (H, W) map: (mean valid disparity px, valid fraction), both (ceil(H/4), ceil(W/4))."""
    disp, valid = disparity.float(), valid.float()
    h, w = disp.shape
    ph, pw = (-h) % 4, (-w) % 4
    disp = F.pad(torch.where(valid > 0, disp, 0.0), (0, pw, 0, ph))[None, None]  # NaN * 0 is NaN
    valid = F.pad(valid, (0, pw, 0, ph))[None, None]
    frac = F.avg_pool2d(valid, 4)[0, 0]
    return F.avg_pool2d(disp, 4)[0, 0] / frac.clamp_min(1e-6), frac


@torch.no_grad()
def extract_embeddings(forward, dataset, *, pixels_per_image, max_pixels, seed, verbose=0):
    """Embeddings and targets of up to ``pixels_per_image`` valid cells per image of ``dataset``.

    ``forward(left, right) -> (logits, embeddings (1, E, h, w))`` runs the network. Image ``i``
    draws its cells with ``default_rng([seed, i])``; beyond ``max_pixels`` in total a uniform
    subsample (``default_rng([seed, 2**20])``) is kept, in dataset order.

    Returns
    -------
    embeddings : ndarray (n, E) float32
    targets : ndarray (n,) float32, px
    """
    from tqdm.auto import tqdm

    budget = int(pixels_per_image)
    if budget < 1:
        raise ValueError(f"nuq_pixels_per_image must be >= 1, got {budget}")
    feats, ys = [], []
    for i in tqdm(range(len(dataset)), desc="NUQ embeddings", disable=not verbose, leave=False):
        sample = dataset[i]
        _, emb = forward(sample["left"].unsqueeze(0), sample["right"].unsqueeze(0))
        mean, frac = cell_targets(sample["disparity"], sample["valid"])
        emb = emb[0, :, : frac.shape[0], : frac.shape[1]]
        cells = torch.nonzero(frac >= 0.5, as_tuple=False)
        if len(cells) == 0:
            continue
        rng = np.random.default_rng([int(seed), i])
        pick = rng.choice(len(cells), size=min(budget, len(cells)), replace=False)
        cells = cells[torch.from_numpy(np.sort(pick))]
        feats.append(emb[:, cells[:, 0], cells[:, 1]].T.numpy().astype(np.float32))
        ys.append(mean[cells[:, 0], cells[:, 1]].numpy().astype(np.float32))
    if not feats:
        raise ValueError("no valid ground-truth pixels in the dataset: cannot fit the model-uncertainty estimator")
    X, y = np.concatenate(feats), np.concatenate(ys)
    if len(X) > int(max_pixels):
        keep = np.random.default_rng([int(seed), 1 << 20]).choice(len(X), int(max_pixels), replace=False)
        keep.sort()
        X, y = X[keep], y[keep]
    return X, y
