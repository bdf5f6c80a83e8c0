"""Spatial block hold-out: the ground truth of one stereo dataset split into two parts.

A calibration set drawn from the training scenes themselves, chosen before anything is
evaluated: a seeded fraction of square blocks of every image is kept out of training (their
pixels are invalid in the ``"train"`` part) and used to calibrate (the ``"holdout"`` part keeps
only them valid). The network still sees those pixels' images, as context of its neighbours,
but never their labels.
"""
from __future__ import annotations

import numbers

import numpy as np
import torch
from torch.utils.data import Dataset

__all__ = ["BlockHoldout", "holdout_block_mask"]

_PARTS = ("train", "holdout")


def holdout_block_mask(shape, index, *, fraction=0.25, block_size=32, seed=0) -> np.ndarray:
    """Boolean (H, W) mask of the held-out blocks of image ``index``.

    The image is tiled by ``block_size`` x ``block_size`` px blocks (the last row and column of
    blocks may be smaller); ``round(fraction * n_blocks)`` of them (at least one, at most all
    but one) are drawn without replacement by a generator seeded with ``(seed, index)``, so the
    mask is a pure function of its arguments.
    """
    h, w = (int(s) for s in shape)
    nby, nbx = -(-h // block_size), -(-w // block_size)
    n_blocks = nby * nbx
    if n_blocks < 2:
        raise ValueError(f"image {index} of size {h}x{w} has {n_blocks} block of {block_size} px: "
                         "nothing to split; use a smaller block_size")
    k = min(n_blocks - 1, max(1, int(round(fraction * n_blocks))))
    chosen = np.zeros(n_blocks, dtype=bool)
    chosen[np.random.default_rng([int(seed), int(index)]).choice(n_blocks, size=k, replace=False)] = True
    grid = chosen.reshape(nby, nbx)
    return np.repeat(np.repeat(grid, block_size, axis=0), block_size, axis=1)[:h, :w]


class BlockHoldout(Dataset):
    """View of a stereo dataset whose valid ground truth is split by square blocks.

    Parameters
    ----------
    dataset : Dataset
        Samples of the stereo contract (``left``, ``right``, ``disparity`` (H, W) px,
        ``valid`` (H, W) bool, ``name``).
    part : {"train", "holdout"}
        ``"train"``: the pixels of the held-out blocks become invalid (disparity 0);
        ``"holdout"``: only they stay valid. The two parts of one (dataset, fraction,
        block_size, seed) split every image's valid pixels into two disjoint sets.
    fraction : float in (0, 1), default=0.25
        Share of the blocks held out.
    block_size : int, default=32
        Block side in px (a multiple of 4 keeps NUQ's 1/4-grid cells inside one part).
    seed : int, default=0
        The blocks of image ``i`` are drawn with ``(seed, i)``.
    """

    def __init__(self, dataset, part, *, fraction=0.25, block_size=32, seed=0):
        if part not in _PARTS:
            raise ValueError(f"part must be one of {_PARTS}, got {part!r}")
        if isinstance(fraction, bool) or not isinstance(fraction, numbers.Real) or not 0 < fraction < 1:
            raise ValueError(f"fraction must be a number in (0, 1), got {fraction!r}")
        if isinstance(block_size, bool) or not isinstance(block_size, numbers.Integral) or block_size < 1:
            raise ValueError(f"block_size must be a positive integer (px), got {block_size!r}")
        self.dataset = dataset
        self.part = part
        self.fraction = float(fraction)
        self.block_size = int(block_size)
        self.seed = int(seed)

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        sample = self.dataset[index]
        if "valid" not in sample or "disparity" not in sample:
            raise ValueError(f"sample {index} has no ground truth (disparity/valid): nothing to hold out")
        valid = torch.as_tensor(sample["valid"]).bool()
        held = torch.from_numpy(holdout_block_mask(valid.shape, index, fraction=self.fraction,
                                                   block_size=self.block_size, seed=self.seed))
        keep = valid & (held if self.part == "holdout" else ~held)
        out = dict(sample)
        out["valid"] = keep
        out["disparity"] = torch.where(keep, torch.as_tensor(sample["disparity"]), torch.zeros(()))
        return out
