"""Eval-mode batch-norm folding: each ``Conv -> BatchNorm`` pair of a ``nn.Sequential`` becomes
one convolution with a bias (the same affine map, so the same values up to float rounding)."""
from __future__ import annotations

import copy
import itertools

import torch
from torch import nn

__all__ = ["fold_batch_norms"]

_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


def _fold(conv: nn.Module, bn: nn.Module) -> None:
    """Fold the eval ``bn`` (running statistics) into ``conv`` in place."""
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps) if bn.affine else \
        1.0 / torch.sqrt(bn.running_var + bn.eps)
    shift = (bn.bias.detach() if bn.affine else 0.0) - bn.running_mean * scale
    w = conv.weight.detach()
    # output channels: dim 0 of a convolution's weight, dim 1 of a transposed one's (groups = 1)
    out_dim = 1 if isinstance(conv, (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)) else 0
    shape = [1] * w.dim()
    shape[out_dim] = -1
    new_w = w * scale.view(shape).to(w.dtype)
    bias = shift if conv.bias is None else conv.bias.detach() * scale + shift
    conv.weight = nn.Parameter(new_w.contiguous(memory_format=_format_of(w)), requires_grad=False)
    conv.bias = nn.Parameter(bias.to(w.dtype), requires_grad=False)


def _format_of(w: torch.Tensor):
    if w.dim() == 5 and w.is_contiguous(memory_format=torch.channels_last_3d) and not w.is_contiguous():
        return torch.channels_last_3d
    if w.dim() == 4 and w.is_contiguous(memory_format=torch.channels_last) and not w.is_contiguous():
        return torch.channels_last
    return torch.contiguous_format


def fold_batch_norms(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` with every ``Conv -> BatchNorm`` pair of its
    ``nn.Sequential`` containers folded into the convolution (the norm becomes ``nn.Identity``).

    Only valid for inference (the copy is put in eval mode and has no batch norms left to
    train); ``model`` itself is not changed. Grouped convolutions are left alone.
    """
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for a, b in itertools.pairwise(names):
            conv, bn = module._modules[a], module._modules[b]
            if (isinstance(conv, _CONVS) and isinstance(bn, _NORMS) and conv.groups == 1
                    and bn.track_running_stats and bn.running_mean is not None):
                _fold(conv, bn)
                module._modules[b] = nn.Identity()
    return folded
