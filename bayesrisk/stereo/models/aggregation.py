"""3-D cost aggregation of GwcNet (Guo et al., CVPR 2019, section 3.3).

The cost volume (B, C_in, D4, H4, W4) on the 1/4 grid is first reduced to ``C`` channels by a
*pre-hourglass* (four 3x3x3 conv-BN-ReLU layers, the last two with a residual connection), then
refined by ``N`` stacked 3-D hourglasses (encoder-decoder with two stride-2 stages and 1x1x1
shortcuts).  Each hourglass halves (D4, H4, W4) twice, so ``D4``, ``H4`` and ``W4`` must be
multiples of 4: image sizes multiples of 16, ``max_disp`` a multiple of 16.

Hourglass (channels for ``C``)::

    x (C) -> conv s2 (2C) -> conv (2C) = a -> conv s2 (4C) -> conv (4C)
          -> deconv s2 (2C) + shortcut(a) -> ReLU -> deconv s2 (C) + shortcut(x) -> ReLU

MC dropout: with ``dropout > 0`` an :class:`MCDropout` layer follows each hourglass (element-wise
dropout on its output).  It is active in training and, when ``mc_dropout=True``, also in eval mode,
so that repeated forward passes of the eval network sample from the dropout posterior (baselines of
docs/algorithms.md section 5).  Eval passes are deterministic otherwise.
"""
from __future__ import annotations

from typing import List

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["conv_bn_3d", "MCDropout", "PreHourglass", "Hourglass", "CostAggregation"]


def conv_bn_3d(in_channels: int, out_channels: int, kernel_size: int = 3,
               stride: int = 1) -> nn.Sequential:
    """3-D convolution (no bias, 'same' padding) followed by 3-D batch norm."""
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride,
                  padding=kernel_size // 2, bias=False),
        nn.BatchNorm3d(out_channels),
    )


def _deconv_bn_3d(in_channels: int, out_channels: int) -> nn.Sequential:
    """Stride-2 transposed 3x3x3 convolution that exactly doubles each size, then BN."""
    return nn.Sequential(
        nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1,
                           output_padding=1, bias=False),
        nn.BatchNorm3d(out_channels),
    )


class MCDropout(nn.Module):
    """Element-wise dropout that can stay stochastic in eval mode.

    Parameters
    ----------
    p : float
        Drop probability (0 makes the layer the identity).
    mc_dropout : bool
        If True the layer samples a mask even when ``self.training`` is False.  The flag is a
        plain attribute: toggle it on a trained model with ``GwcNet.set_mc_dropout``.
    """

    def __init__(self, p: float = 0.0, mc_dropout: bool = False):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p must be in [0, 1), got {p}")
        self.p = float(p)
        self.mc_dropout = bool(mc_dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Any shape -> same shape."""
        active = self.p > 0 and (self.training or self.mc_dropout)
        return F.dropout(x, self.p, training=active)

    def extra_repr(self) -> str:
        return f"p={self.p}, mc_dropout={self.mc_dropout}"


class PreHourglass(nn.Module):
    """Reduce the cost volume to ``channels`` (GwcNet's ``dres0`` + residual ``dres1``).

    Parameters
    ----------
    in_channels : int
        Cost-volume channels (paper: 40 groups + 2 x 12 concat = 64).
    channels : int
        Aggregation width ``C`` (paper 32).
    """

    def __init__(self, in_channels: int, channels: int):
        super().__init__()
        self.reduce = nn.Sequential(
            conv_bn_3d(in_channels, channels), nn.ReLU(inplace=True),
            conv_bn_3d(channels, channels), nn.ReLU(inplace=True),
        )
        self.residual = nn.Sequential(
            conv_bn_3d(channels, channels), nn.ReLU(inplace=True),
            conv_bn_3d(channels, channels),
        )

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """(B, C_in, D4, H4, W4) -> (B, C, D4, H4, W4)."""
        x = self.reduce(volume)
        return self.residual(x) + x


class Hourglass(nn.Module):
    """One 3-D encoder-decoder with 1x1x1 shortcuts; (B, C, D, H, W) -> same shape."""

    def __init__(self, channels: int):
        super().__init__()
        c = channels
        self.down1 = nn.Sequential(conv_bn_3d(c, 2 * c, stride=2), nn.ReLU(inplace=True),
                                   conv_bn_3d(2 * c, 2 * c), nn.ReLU(inplace=True))
        self.down2 = nn.Sequential(conv_bn_3d(2 * c, 4 * c, stride=2), nn.ReLU(inplace=True),
                                   conv_bn_3d(4 * c, 4 * c), nn.ReLU(inplace=True))
        self.up2 = _deconv_bn_3d(4 * c, 2 * c)
        self.up1 = _deconv_bn_3d(2 * c, c)
        self.skip2 = conv_bn_3d(2 * c, 2 * c, kernel_size=1)
        self.skip1 = conv_bn_3d(c, c, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, D, H, W) -> (B, C, D, H, W); D, H, W multiples of 4."""
        a = self.down1(x)
        b = self.down2(a)
        a = F.relu(self.up2(b) + self.skip2(a), inplace=True)
        return F.relu(self.up1(a) + self.skip1(x), inplace=True)


class CostAggregation(nn.Module):
    """Pre-hourglass followed by ``num_hourglasses`` stacked hourglasses.

    Parameters
    ----------
    in_channels : int
        Channels of the input cost volume.
    channels : int
        Aggregation width ``C``.
    num_hourglasses : int
        Number of stacked hourglasses (paper 3; 0 keeps only the pre-hourglass).
    dropout : float
        Drop probability of the :class:`MCDropout` after each hourglass.
    mc_dropout : bool
        Keep that dropout stochastic in eval mode.

    Examples
    --------
    >>> agg = CostAggregation(10, 4, num_hourglasses=2)
    >>> outs = agg(torch.zeros(1, 10, 8, 8, 16))
    >>> len(outs), tuple(outs[-1].shape)
    (3, (1, 4, 8, 8, 16))
    """

    def __init__(self, in_channels: int, channels: int, num_hourglasses: int = 3,
                 dropout: float = 0.0, mc_dropout: bool = False):
        super().__init__()
        if num_hourglasses < 0:
            raise ValueError(f"num_hourglasses must be >= 0, got {num_hourglasses}")
        self.channels = int(channels)
        self.pre = PreHourglass(in_channels, channels)
        self.hourglasses = nn.ModuleList(Hourglass(channels) for _ in range(num_hourglasses))
        self.dropouts = nn.ModuleList(MCDropout(dropout, mc_dropout)
                                      for _ in range(num_hourglasses))

    def forward(self, volume: torch.Tensor) -> List[torch.Tensor]:
        """Aggregate a cost volume.

        Parameters
        ----------
        volume : Tensor (B, C_in, D4, H4, W4)

        Returns
        -------
        list of Tensor (B, C, D4, H4, W4)
            The pre-hourglass output followed by each hourglass output (``1 + num_hourglasses``
            volumes); the last one is the final aggregated volume.
        """
        x = self.pre(volume)
        outputs = [x]
        for hourglass, dropout in zip(self.hourglasses, self.dropouts):
            x = dropout(hourglass(x))
            outputs.append(x)
        return outputs

    def set_mc_dropout(self, enabled: bool) -> None:
        """Switch eval-mode dropout sampling on or off for every dropout layer."""
        for layer in self.dropouts:
            layer.mc_dropout = bool(enabled)
