"""2-D feature extraction of GwcNet (Guo et al., CVPR 2019, section 3.1).

A ResNet-like network shared by the left and the right image brings the input to 1/4 of its
resolution.  The outputs of its last three stages are concatenated into the *unary feature*
used by the group-wise correlation; GwcNet-gc adds a small *concat feature* branch (3x3 conv then
1x1 conv to a few channels) whose left/right copies form the concatenation volume.

Layout (paper widths in brackets)::

    image (3, H, W)
      stem      3 x conv3x3-BN-ReLU, the first with stride 2           [32]     1/2
      layer1    residual blocks                                        [32  x 3]  1/2
      layer2    residual blocks, first with stride 2                   [64  x 16] 1/4
      layer3    residual blocks                                        [128 x 3]  1/4
      layer4    residual blocks, dilation 2                            [128 x 3]  1/4
      gwc       concat(layer2, layer3, layer4)                         [320]      1/4
      concat    conv3x3-BN-ReLU -> conv1x1 (optional)                  [128 -> 12] 1/4
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch
from torch import nn

__all__ = ["conv_bn", "BasicBlock", "FeatureExtractor"]


def conv_bn(in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
            dilation: int = 1) -> nn.Sequential:
    """3x3 (or k x k) 2-D convolution without bias followed by batch norm.

    The padding keeps the spatial size (divided by ``stride``): ``dilation * (k - 1) // 2``.
    """
    padding = dilation * (kernel_size - 1) // 2
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                  dilation=dilation, bias=False),
        nn.BatchNorm2d(out_channels),
    )


class BasicBlock(nn.Module):
    """Residual block ``x + BN(conv(ReLU(BN(conv(x)))))`` with no ReLU after the sum.

    As in PSMNet/GwcNet the block output is not rectified (the shortcut keeps signed values).

    Parameters
    ----------
    in_channels, out_channels : int
        Channel counts.
    stride : int
        Stride of the first convolution; a 1x1 conv-BN projects the shortcut when the stride or
        the width changes.
    dilation : int
        Dilation of both 3x3 convolutions.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Sequential(conv_bn(in_channels, out_channels, 3, stride, dilation),
                                   nn.ReLU(inplace=True))
        self.conv2 = conv_bn(out_channels, out_channels, 3, 1, dilation)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = conv_bn(in_channels, out_channels, 1, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) -> (B, C_out, H / stride, W / stride)."""
        return self.conv2(self.conv1(x)) + self.shortcut(x)


def _stage(in_channels: int, out_channels: int, blocks: int, stride: int = 1,
           dilation: int = 1) -> nn.Sequential:
    layers = [BasicBlock(in_channels, out_channels, stride, dilation)]
    layers += [BasicBlock(out_channels, out_channels, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class FeatureExtractor(nn.Module):
    """GwcNet unary feature extractor to 1/4 resolution.

    Parameters
    ----------
    widths : sequence of 5 int
        Channels of (stem, layer1, layer2, layer3, layer4); paper ``(32, 32, 64, 128, 128)``.
    blocks : sequence of 4 int
        Residual blocks in (layer1, layer2, layer3, layer4); paper ``(3, 16, 3, 3)``.
    concat_channels : int or None
        Channels of the concat-feature branch (paper 12); ``None`` or 0 disables it (GwcNet-g).
    concat_hidden : int
        Width of the 3x3 convolution of the concat branch (paper 128).

    Attributes
    ----------
    gwc_channels : int
        ``widths[2] + widths[3] + widths[4]`` (paper 320), channels of the ``"gwc"`` output.

    Examples
    --------
    >>> fe = FeatureExtractor((8, 8, 16, 16, 16), (1, 1, 1, 1), concat_channels=4, concat_hidden=16)
    >>> out = fe(torch.zeros(1, 3, 32, 64))
    >>> tuple(out["gwc"].shape), tuple(out["concat"].shape)
    ((1, 48, 8, 16), (1, 4, 8, 16))
    """

    def __init__(self, widths: Sequence[int] = (32, 32, 64, 128, 128),
                 blocks: Sequence[int] = (3, 16, 3, 3), concat_channels: Optional[int] = 12,
                 concat_hidden: int = 128):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        blocks = tuple(int(b) for b in blocks)
        if len(widths) != 5 or len(blocks) != 4:
            raise ValueError(f"widths needs 5 entries and blocks 4, got {widths} and {blocks}")
        if min(widths) < 1 or min(blocks) < 1:
            raise ValueError("feature widths and block counts must be positive")
        w0, w1, w2, w3, w4 = widths
        self.stem = nn.Sequential(
            conv_bn(3, w0, 3, stride=2), nn.ReLU(inplace=True),
            conv_bn(w0, w0, 3), nn.ReLU(inplace=True),
            conv_bn(w0, w0, 3), nn.ReLU(inplace=True),
        )
        self.layer1 = _stage(w0, w1, blocks[0])
        self.layer2 = _stage(w1, w2, blocks[1], stride=2)
        self.layer3 = _stage(w2, w3, blocks[2])
        self.layer4 = _stage(w3, w4, blocks[3], dilation=2)
        self.gwc_channels = w2 + w3 + w4
        self.concat_channels = int(concat_channels or 0)
        self.concat: Optional[nn.Module] = None
        if self.concat_channels > 0:
            self.concat = nn.Sequential(
                conv_bn(self.gwc_channels, concat_hidden, 3), nn.ReLU(inplace=True),
                nn.Conv2d(concat_hidden, self.concat_channels, 1, bias=False),
            )

    def forward(self, image: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Extract features of one (normalised) image batch.

        Parameters
        ----------
        image : Tensor (B, 3, H, W)

        Returns
        -------
        dict
            ``"gwc"``: (B, gwc_channels, H/4, W/4); ``"concat"``: (B, concat_channels, H/4, W/4)
            when the concat branch is enabled.
        """
        x = self.layer1(self.stem(image))
        l2 = self.layer2(x)
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        gwc = torch.cat((l2, l3, l4), dim=1)
        out = {"gwc": gwc}
        if self.concat is not None:
            out["concat"] = self.concat(gwc)
        return out
