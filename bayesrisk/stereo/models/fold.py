"""Inference rewrites of a trained network (same values up to float rounding).

- :func:`fold_batch_norms`: each eval ``Conv -> BatchNorm`` pair of a ``nn.Sequential`` becomes
  one convolution with a bias (the same affine map);
- :func:`use_onednn_conv3d`: 3-D convolutions call oneDNN directly on the CPU. torch's backend
  heuristic sends some of GwcNet's (the 1x1x1 shortcuts, the 64-channel 3x3x3 of the hourglass'
  coarsest level) to its slow reference kernel, 2.5-3x slower there (docs/performance.md).
"""
from __future__ import annotations

import copy
import itertools

import torch
from torch import nn

__all__ = ["fold_batch_norms", "use_onednn_conv3d", "OneDNNConv3d"]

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


class OneDNNConv3d(nn.Conv3d):
    """``nn.Conv3d`` that runs ``torch.mkldnn_convolution`` for float32 CPU inputs without
    autograd (zero padding given as numbers), and ``nn.Conv3d.forward`` otherwise."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, D, H, W) -> (B, C_out, D', H', W')."""
        if (x.device.type == "cpu" and x.dtype == torch.float32 and self.weight.dtype == torch.float32
                and self.padding_mode == "zeros" and not isinstance(self.padding, str)
                and not (torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad))
                and torch.backends.mkldnn.is_available()):
            return torch.mkldnn_convolution(x, self.weight, self.bias, list(self.padding), list(self.stride),
                                            list(self.dilation), self.groups)
        return super().forward(x)


def use_onednn_conv3d(model: nn.Module) -> nn.Module:
    """Make every ``nn.Conv3d`` of ``model`` (an inference copy: changed in place, returned) an
    :class:`OneDNNConv3d` (same parameters and state-dict keys). Transposed convolutions are
    left alone (``torch.mkldnn_convolution`` has no transposed form)."""
    for module in model.modules():
        if type(module) is nn.Conv3d:
            module.__class__ = OneDNNConv3d
    return model
