"""Running the stereo network on a pair of any size: the one padding convention, strips, heads.

Every caller that runs a fitted :class:`~bayesrisk.stereo.models.gwcnet.GwcNet` at inference
(the pipeline's predictions and embedding extraction, the SEDNet and bootstrap baselines) goes
through :func:`run_network`:

- **padding**: a (…, H, W) pair is padded at the *bottom and on the right* to the next multiple
  of ``model.size_multiple`` (replicated edge), so image pixel (y, x) keeps its coordinates and
  lies in embedding cell (y // 4, x // 4); every output is cropped back to the input size.
  :func:`pad_to_multiple` / :func:`unpad` are that convention for users' own tensors and samples;
- **strips**: a padded pair with more than ``max_forward_pixels`` pixels runs in overlapping
  horizontal strips (bounded memory; maps near a seam may differ slightly from one pass);
- **layout**: on the CPU the network's 3-D part runs in ``channels_last_3d``
  (:meth:`GwcNet.set_channels_last_3d`; same values up to float rounding, faster);
- **fast path** (``fast=True``): an inference copy of the network (:func:`inference_copy`: the
  eval batch norms folded into their convolutions, the 3-D convolutions on oneDNN, the x4 cost
  upsampling in separable linear passes), cached per network and rebuilt when its weights change; same maps up to float
  rounding (docs/performance.md, "A faster inference path");
- **heads**: ``all_heads=True`` returns every head's logits (pre-hourglass + each hourglass), and
  :func:`head_means` their PMF means (the soft-argmin for the regression head).
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..pmf import pmf_moments

__all__ = ["EMBEDDING_STRIDE", "NetworkOutput", "pad_to_multiple", "unpad", "run_network", "inference_copy",
           "head_means"]

#: Image pixels per embedding cell along each axis (the network's native 1/4 grid).
EMBEDDING_STRIDE = 4


def pad_to_multiple(x: torch.Tensor, multiple: int, mode: str = "replicate", target_size=None):
    """Pad a (…, H, W) tensor at the bottom and on the right, as the library does before the network.

    Parameters
    ----------
    x : Tensor
        (…, H, W).
    multiple : int
        H and W are padded up to the next multiple of this (e.g. ``model.size_multiple``).
    mode : {"replicate", "zero"}, default "replicate"
        Replicate the border pixels or pad with zeros (bool and integer tensors are always
        padded with zeros / False).
    target_size : tuple of int, optional
        (H', W') to pad to instead (each >= the current size).

    Returns
    -------
    padded : Tensor
        (…, H + bottom, W + right); ``padded[..., :H, :W]`` is ``x``.
    pad : tuple of int
        (bottom, right), px; give it to :func:`unpad` to crop predictions back.
    """
    h, w = int(x.shape[-2]), int(x.shape[-1])
    if target_size is None:
        if multiple < 1:
            raise ValueError(f"multiple must be >= 1, got {multiple}")
        th, tw = math.ceil(h / multiple) * multiple, math.ceil(w / multiple) * multiple
    else:
        th, tw = (int(v) for v in target_size)
        if th < h or tw < w:
            raise ValueError(f"target_size {target_size} is smaller than the input {h}x{w}")
    bottom, right = th - h, tw - w
    if bottom == 0 and right == 0:
        return x, (0, 0)
    if mode not in ("replicate", "zero"):
        raise ValueError(f"mode must be 'replicate' or 'zero', got {mode!r}")
    if x.dtype == torch.bool or mode == "zero" or not x.is_floating_point():
        out = x.new_zeros((*x.shape[:-2], th, tw))
        out[..., :h, :w] = x
        return out, (bottom, right)
    flat = x.reshape(1, -1, h, w)
    out = F.pad(flat, (0, right, 0, bottom), mode="replicate")
    return out.reshape(*x.shape[:-2], th, tw), (bottom, right)


def unpad(x: torch.Tensor, pad) -> torch.Tensor:
    """Undo :func:`pad_to_multiple`: crop ``pad = (bottom, right)`` px off a (…, H, W) tensor."""
    bottom, right = (int(v) for v in pad)
    h, w = x.shape[-2:]
    return x[..., : h - bottom, : w - right]


@dataclass
class NetworkOutput:
    """What :func:`run_network` returns (CPU tensors).

    Attributes
    ----------
    logits : list of Tensor (B, K, H, W)
        One per computed head, the final head last; K = ``model.num_bins``.
    embedding : Tensor (B, E, ceil(H / 4), ceil(W / 4))
        Final-head embedding on the 1/4 grid, E = ``model.embedding_dim``.
    """

    logits: list
    embedding: torch.Tensor

    def rows(self, start: int, stop: int) -> "NetworkOutput":
        """Image rows ``start:stop`` (multiples of :data:`EMBEDDING_STRIDE`) of every map."""
        s = EMBEDDING_STRIDE
        return NetworkOutput([lg[:, :, start:stop] for lg in self.logits],
                             self.embedding[:, :, start // s: stop // s])

    def crop(self, h: int, w: int) -> "NetworkOutput":
        """The maps of the top-left (h, w) image pixels (undoes the bottom/right padding)."""
        gh, gw = -(-h // EMBEDDING_STRIDE), -(-w // EMBEDDING_STRIDE)
        return NetworkOutput([lg[:, :, :h, :w] for lg in self.logits], self.embedding[:, :, :gh, :gw])

    @staticmethod
    def cat_rows(parts) -> "NetworkOutput":
        """Stack the strips ``parts`` (top to bottom) into one output."""
        logits = [torch.cat([p.logits[i] for p in parts], dim=2) for i in range(len(parts[0].logits))]
        return NetworkOutput(logits, torch.cat([p.embedding for p in parts], dim=2))


def _one_pass(model, left, right, device, all_heads) -> NetworkOutput:
    """The network on a padded (B, 3, Hp, Wp) pair, outputs moved to the CPU."""
    out = model(left.to(device), right.to(device), all_heads=all_heads)
    return NetworkOutput([lg.cpu() for lg in out["logits"]], out["embedding"].cpu())


def _strips(model, left, right, limit, device, all_heads) -> NetworkOutput:
    """The network on overlapping horizontal strips of a padded pair, each <= ``limit`` px.

    Strips are ``rows`` high (a multiple of ``size_multiple``) and overlap by two multiples;
    each strip keeps its rows from the previous strip's cut to ``overlap`` rows above its bottom
    (the last strip is moved up to end at the bottom and keeps the rest).
    """
    mult = int(model.size_multiple)
    hp, wp = left.shape[-2:]
    overlap = 2 * mult
    rows = (limit // wp) // mult * mult
    if rows < 5 * mult:  # each strip advances rows - 2 overlap = rows - 4 mult rows: must be > 0
        raise ValueError(f"max_forward_pixels={limit} is too small for images {wp} px wide: "
                         f"need at least {5 * mult * wp}")
    if rows >= hp:
        return _one_pass(model, left, right, device, all_heads)
    parts, covered, top = [], 0, 0
    while covered < hp:
        top = min(top, hp - rows)
        out = _one_pass(model, left[..., top: top + rows, :], right[..., top: top + rows, :], device, all_heads)
        end = hp if top + rows >= hp else top + rows - overlap
        parts.append(out.rows(covered - top, end - top))
        covered, top = end, end - overlap
    return NetworkOutput.cat_rows(parts)


#: network -> (weights key, its inference copy); weak keys, so a dropped network frees its copy
_INFERENCE_COPIES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _weights_key(model) -> tuple:
    """Identity of the current weights: storage and in-place version of every tensor of the
    state dict (an optimiser step, ``load_state_dict`` or ``.to(device)`` changes it)."""
    return tuple((name, t.data_ptr(), t._version, t.dtype, str(t.device))
                 for name, t in model.state_dict(keep_vars=True).items())


def inference_copy(model):
    """The fast-path copy of ``model`` (a GwcNet) for eval inference, cached.

    A deep copy in eval mode with every ``Conv -> BatchNorm`` pair folded into one convolution
    (:func:`~bayesrisk.stereo.models.fold.fold_batch_norms`), its 3-D convolutions on oneDNN on
    the CPU (:func:`~bayesrisk.stereo.models.fold.use_onednn_conv3d`) and the head's x4 cost upsampling
    in separable linear passes (:func:`~bayesrisk.stereo.models.heads.upsample_costs_x4`). It is
    rebuilt when the weights of ``model`` change (checked on every call: storage and in-place
    version of each tensor) and follows its MC-dropout switches. ``model`` is not changed.
    """
    from .models.aggregation import MCDropout
    from .models.fold import fold_batch_norms, use_onednn_conv3d

    key = _weights_key(model)
    cached = _INFERENCE_COPIES.get(model)
    if cached is None or cached[0] != key:
        fast = use_onednn_conv3d(fold_batch_norms(model))
        head = getattr(fast, "head", None)
        if head is not None and hasattr(head, "separable_upsampling"):
            head.separable_upsampling = True
        _INFERENCE_COPIES[model] = cached = (key, fast)
    fast = cached[1]
    for mine, theirs in zip((m for m in model.modules() if isinstance(m, MCDropout)),
                            (m for m in fast.modules() if isinstance(m, MCDropout))):
        theirs.p, theirs.mc_dropout = mine.p, mine.mc_dropout
    if hasattr(model, "config") and hasattr(fast, "config"):
        fast.config.mc_dropout = model.config.mc_dropout
    return fast


@torch.no_grad()
def run_network(model, left: torch.Tensor, right: torch.Tensor, *, device="cpu", all_heads: bool = False,
                max_forward_pixels=None, fast: bool = False) -> NetworkOutput:
    """Run ``model`` (put in eval mode on ``device``) on a (B, 3, H, W) pair of any size.

    The pair is padded at the bottom and on the right (:func:`pad_to_multiple`, replicated
    edge), run in one pass or, beyond ``max_forward_pixels`` padded pixels, in horizontal
    strips, and every map is cropped back to (H, W) (the embedding to the cells covering it).

    Parameters
    ----------
    model : GwcNet
    left, right : Tensor (B, 3, H, W), float in [0, 1]
    device : str or torch.device
    all_heads : bool
        Every head's logits (pre-hourglass + each hourglass) instead of the final head's only.
    max_forward_pixels : int or None
        Largest padded image (H * W px) run in one pass (None: no limit).
    fast : bool
        Run :func:`inference_copy` of ``model`` (folded batch norms, separable upsampling): the
        same maps up to float rounding, faster on the CPU. False: ``model`` itself (the reference).

    Returns
    -------
    NetworkOutput
    """
    device = torch.device(device)
    model.to(device).eval()
    if fast:
        model = inference_copy(model)
    if hasattr(model, "set_channels_last_3d") and model.channels_last_3d != (device.type == "cpu"):
        # CPU: the 3-D convolutions in channels_last_3d (oneDNN's preferred layout; measured about a
        # quarter faster on 2 cores, same values up to float rounding; docs/performance.md)
        model.set_channels_last_3d(device.type == "cpu")
    h, w = left.shape[-2:]
    mult = int(model.size_multiple)
    lp, _ = pad_to_multiple(left, mult)
    rp, _ = pad_to_multiple(right, mult)
    hp, wp = lp.shape[-2:]
    if max_forward_pixels is None or hp * wp <= int(max_forward_pixels):
        out = _one_pass(model, lp, rp, device, bool(all_heads))
    else:
        out = _strips(model, lp, rp, int(max_forward_pixels), device, bool(all_heads))
    return out.crop(h, w)


def head_means(logits, bin_edges) -> torch.Tensor:
    """PMF mean of each head's logits, (B, n_heads, H, W) px.

    ``logits`` is a list of (B, K, H, W) (e.g. ``run_network(..., all_heads=True).logits``);
    ``bin_edges`` (K + 1,) px, the bins of the channels (means use the bin midpoints).
    """
    edges = torch.as_tensor(np.asarray(bin_edges), dtype=torch.float32, device=logits[0].device)
    centers = 0.5 * (edges[1:] + edges[:-1])
    return torch.stack([pmf_moments(lg, centers, dim=1)[0] for lg in logits], dim=1)
