"""GwcNet with an ordinal (or soft-argmin regression) head: the stereo model of bayesrisk.

Reads like figure 1 of Guo et al. (CVPR 2019) with the heads of the bayesrisk paper::

    left, right in [0, 1] --ImageNet norm--> FeatureExtractor (shared)    1/4 grid
        -> build_cost_volume: group-wise correlation (+ concatenation)    (B, G + 2Cc, D/4, H/4, W/4)
        -> CostAggregation: pre-hourglass + N hourglasses                 (B, C, D/4, H/4, W/4) each
        -> CostClassifier per aggregated volume -> trilinear upsampling  (B, K, H, W) logits
        -> OrdinalHead (PMF over bins (k, k+1], or K uniform / log bins) | RegressionHead (soft-argmin)
        -> embedding from the last aggregated volume (model uncertainty, NUQ)

See ``docs/stereo_model.md`` for presets, shapes and measured costs.
"""
from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from ...bins import SPACINGS, make_bin_edges
from .aggregation import CostAggregation
from .cost_volume import build_cost_volume
from .feature import FeatureExtractor
from .heads import CostClassifier, make_head

__all__ = ["GwcNetConfig", "GwcNet", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_PAPER_HEAD_WEIGHTS = (0.5, 0.5, 0.7, 1.0)


@dataclass
class GwcNetConfig:
    """Hyper-parameters of :class:`GwcNet` (defaults: GwcNet-gc of the paper, max_disp 192).

    Parameters
    ----------
    max_disp : int
        Disparity range ``[0, D]`` px, D = ``max_disp``; multiple of 16 (of 4 without
        hourglasses).  By default also the number of bins (bins (k, k+1], k < D).
    n_bins : int or None
        Number of ordinal bins ``K >= 2`` on ``[0, max_disp]``; None: ``K = max_disp``.
    bin_spacing : {"uniform", "log"}
        Spacing of the bins, as in :func:`bayesrisk.bins.make_bin_edges` (log: offset 1, bins
        narrow at small disparities).  Anything but the default bins (``n_bins`` None or
        ``max_disp`` and "uniform") samples the cost interpolant at the bin centres (see
        ``heads.py``) and needs ``head="ordinal"``.
    num_groups : int
        Groups ``G`` of the group-wise correlation (paper 40); divides the unary channels.
    use_concat_volume : bool
        Append the concatenation volume (GwcNet-gc) to the correlation (GwcNet-g if False).
    concat_channels, concat_hidden : int
        Channels of the concat feature (paper 12) and of its 3x3 conv (paper 128).
    feature_widths : tuple of 5 int
        (stem, layer1..layer4) widths, paper (32, 32, 64, 128, 128); unary channels = sum of the
        last three.
    feature_blocks : tuple of 4 int
        Residual blocks per layer, paper (3, 16, 3, 3).
    num_hourglasses : int
        Stacked 3-D hourglasses (paper 3).
    aggregation_channels : int
        3-D aggregation width ``C`` (paper 32).
    dropout : float
        Dropout after each hourglass (0 = none).
    mc_dropout : bool
        Keep that dropout stochastic in eval mode (MC-dropout baseline).
    embedding : {"cost_volume", "logits"}
        Source of ``out["embedding"]``: the last aggregated volume flattened over (C, D/4), or the
        final classifier's D/4 costs on the 1/4 grid.
    embedding_channels : int or None
        Reduce the embedding to this many channels by averaging groups of adjacent disparity
        planes (fixed, not learnt).  ``None`` keeps E = C * D/4 (or D/4 for "logits").
    head : {"ordinal", "regression"}
        Ordinal head (logits = PMF over bins) or GwcNet's soft-argmin regression head.
    head_weights : tuple of float or None
        Loss weights of the ``num_hourglasses + 1`` heads, first = pre-hourglass, last = final.
        ``None``: the last ``N + 1`` of GwcNet's (0.5, 0.5, 0.7, 1.0), padded in front with 0.5.
    cost_volume_method : {"loop", "unfold"}
        Group-wise correlation implementation (identical results, see ``cost_volume.py``).
    input_norm : {"imagenet", "instance"}
        "imagenet": GwcNet's fixed ImageNet mean/std. "instance": each view is normalised by
        its own per-channel mean and std, which removes gain/offset differences between the
        views and between datasets (exposure, white balance): a domain-robust input.
    correlation : {"dot", "cosine"}
        "dot": GwcNet's group-wise mean product. "cosine": each group's feature vector is
        L2-normalised per pixel before the product (values in [-1, 1]): a matching cost that
        does not depend on feature magnitude, as in domain-normalised stereo networks.
    """

    max_disp: int = 192
    n_bins: Optional[int] = None
    bin_spacing: str = "uniform"
    num_groups: int = 40
    use_concat_volume: bool = True
    concat_channels: int = 12
    concat_hidden: int = 128
    feature_widths: Tuple[int, ...] = (32, 32, 64, 128, 128)
    feature_blocks: Tuple[int, ...] = (3, 16, 3, 3)
    num_hourglasses: int = 3
    aggregation_channels: int = 32
    dropout: float = 0.0
    mc_dropout: bool = False
    embedding: str = "cost_volume"
    embedding_channels: Optional[int] = None
    head: str = "ordinal"
    head_weights: Optional[Tuple[float, ...]] = None
    cost_volume_method: str = "loop"
    input_norm: str = "imagenet"
    correlation: str = "dot"

    def __post_init__(self):
        self.feature_widths = tuple(int(w) for w in self.feature_widths)
        self.feature_blocks = tuple(int(b) for b in self.feature_blocks)
        n_heads = self.num_hourglasses + 1
        if self.head_weights is None:
            pad = max(0, n_heads - len(_PAPER_HEAD_WEIGHTS))
            self.head_weights = (0.5,) * pad + _PAPER_HEAD_WEIGHTS[-n_heads:]
        self.head_weights = tuple(float(w) for w in self.head_weights)
        if len(self.head_weights) != n_heads:
            raise ValueError(f"head_weights needs {n_heads} entries (num_hourglasses + 1), "
                             f"got {len(self.head_weights)}")
        unit = self.disp_multiple
        if self.max_disp < unit or self.max_disp % unit:
            raise ValueError(f"max_disp must be a positive multiple of {unit}, got {self.max_disp}")
        unary = sum(self.feature_widths[2:])
        if self.num_groups < 1 or unary % self.num_groups:
            raise ValueError(f"num_groups={self.num_groups} must divide the {unary} unary "
                             f"feature channels (sum of feature_widths[2:])")
        if self.embedding not in ("cost_volume", "logits"):
            raise ValueError(f"embedding must be 'cost_volume' or 'logits', got {self.embedding!r}")
        if self.head not in ("ordinal", "regression"):
            raise ValueError(f"head must be 'ordinal' or 'regression', got {self.head!r}")
        if self.input_norm not in ("imagenet", "instance"):
            raise ValueError(f"input_norm must be 'imagenet' or 'instance', got {self.input_norm!r}")
        if self.correlation not in ("dot", "cosine"):
            raise ValueError(f"correlation must be 'dot' or 'cosine', got {self.correlation!r}")
        if self.n_bins is not None:
            if isinstance(self.n_bins, bool) or not isinstance(self.n_bins, numbers.Integral) \
                    or self.n_bins < 2:
                raise ValueError(f"n_bins must be an integer >= 2 or None, got {self.n_bins!r}")
            self.n_bins = int(self.n_bins)
        if self.bin_spacing not in SPACINGS:
            raise ValueError(f"bin_spacing must be one of {SPACINGS}, got {self.bin_spacing!r}")
        if self.head == "regression" and not self.uses_default_bins:
            raise ValueError(f"head='regression' (soft-argmin) supports only the default bins "
                             f"(n_bins=None or max_disp, bin_spacing='uniform'), got "
                             f"n_bins={self.n_bins!r}, bin_spacing={self.bin_spacing!r}")
        if self.embedding_channels is not None:
            self.embedding_groups  # validates

    @property
    def uses_default_bins(self) -> bool:
        """True for the K = max_disp one-pixel uniform bins (the trilinear-upsampling head)."""
        return self.bin_spacing == "uniform" and self.n_bins in (None, self.max_disp)

    @property
    def num_bins(self) -> int:
        """K, logit channels of the head."""
        return self.max_disp if self.n_bins is None else self.n_bins

    def bin_edges(self) -> np.ndarray:
        """The (K + 1,) float64 bin edges in px, ``make_bin_edges(K, 0, max_disp, bin_spacing)``."""
        return make_bin_edges(self.num_bins, 0.0, float(self.max_disp), spacing=self.bin_spacing)

    @property
    def disp_multiple(self) -> int:
        """``max_disp`` must be a multiple of this (4 for the 1/4 grid, x4 for the hourglass)."""
        return 16 if self.num_hourglasses > 0 else 4

    @property
    def embedding_groups(self) -> int:
        """Disparity planes kept in the embedding (D/4, or fewer with ``embedding_channels``)."""
        d4 = self.max_disp // 4
        per_plane = self.aggregation_channels if self.embedding == "cost_volume" else 1
        if self.embedding_channels is None:
            return d4
        groups, rest = divmod(int(self.embedding_channels), per_plane)
        if rest or groups < 1 or d4 % groups:
            raise ValueError(f"embedding_channels={self.embedding_channels} must be "
                             f"{per_plane} x g with g dividing max_disp/4 = {d4}")
        return groups

    @property
    def embedding_dim(self) -> int:
        """E, channels of the embedding."""
        per_plane = self.aggregation_channels if self.embedding == "cost_volume" else 1
        return per_plane * self.embedding_groups

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "GwcNetConfig":
        """Named configurations; keyword overrides replace fields (e.g. ``max_disp=64``).

        ``"paper"``: GwcNet-gc (40 groups, 12 concat channels, 3 hourglasses, C = 32), max_disp
        192.  ``"small"``: a CPU model (unary 96 channels, 8 groups, 1 hourglass, C = 16),
        max_disp 64, for 128x160 - 256x320 crops.
        """
        presets = {
            "paper": {},
            "small": dict(max_disp=64, num_groups=8, concat_channels=4, concat_hidden=32,
                          feature_widths=(16, 16, 32, 32, 32), feature_blocks=(1, 2, 1, 1),
                          num_hourglasses=1, aggregation_channels=16),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self) -> Dict[str, Any]:
        """Plain dict (JSON-serialisable: tuples become lists when dumped)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Dict[str, Any]) -> "GwcNetConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown GwcNetConfig fields: {sorted(unknown)}")
        return cls(**data)


class GwcNet(nn.Module):
    """Group-wise correlation stereo network with ordinal or regression heads.

    Parameters
    ----------
    config : GwcNetConfig, optional
        Defaults to ``GwcNetConfig.preset("paper")``.

    Examples
    --------
    >>> model = GwcNet(GwcNetConfig.preset("small", max_disp=32)).eval()
    >>> out = model(torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96))
    >>> tuple(out["logits"][-1].shape), tuple(out["embedding"].shape)
    ((1, 32, 64, 96), (1, 128, 16, 24))
    """

    def __init__(self, config: Optional[GwcNetConfig] = None):
        super().__init__()
        self.config = config = config if config is not None else GwcNetConfig.preset("paper")
        concat = config.concat_channels if config.use_concat_volume else 0
        self.feature = FeatureExtractor(config.feature_widths, config.feature_blocks,
                                        concat_channels=concat, concat_hidden=config.concat_hidden)
        volume_channels = config.num_groups + 2 * concat
        self.aggregation = CostAggregation(volume_channels, config.aggregation_channels,
                                           config.num_hourglasses, config.dropout,
                                           config.mc_dropout)
        self.classifiers = nn.ModuleList(CostClassifier(config.aggregation_channels)
                                         for _ in range(config.num_hourglasses + 1))
        self.head = make_head(config.head, config.max_disp,
                              None if config.uses_default_bins else config.bin_edges())
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.channels_last_3d = False
        self.reset_parameters()

    def set_channels_last_3d(self, enabled: bool = True) -> "GwcNet":
        """Run the 3-D part (cost aggregation and classifiers) in the ``channels_last_3d``
        memory format (its 3-D convolution weights are converted; the volume is converted
        before the aggregation). The values are those of the default layout up to float
        rounding (oneDNN sums in another order); on 2 CPU cores the aggregation of a KITTI-size
        pair is about a quarter faster (docs/performance.md). Off by default; the inference
        entry point :func:`bayesrisk.stereo.inference.run_network` turns it on for CPU
        inference. Returns self."""
        fmt = torch.channels_last_3d if enabled else torch.contiguous_format
        for module in (self.aggregation, self.classifiers):
            module.to(memory_format=fmt)
        self.channels_last_3d = bool(enabled)
        return self

    # -- properties of the contract ------------------------------------------------------------
    @property
    def size_multiple(self) -> int:
        """H and W must be multiples of this (1/4 features x two stride-2 hourglass stages)."""
        return self.config.disp_multiple

    @property
    def embedding_dim(self) -> int:
        """E, channels of ``out["embedding"]``."""
        return self.config.embedding_dim

    @property
    def heads_weights(self) -> Tuple[float, ...]:
        """Loss weights of the heads in the order of ``out["logits"]`` in training."""
        return self.config.head_weights

    @property
    def max_disp(self) -> int:
        return self.config.max_disp

    @property
    def num_bins(self) -> int:
        """K, channels of ``out["logits"]`` (``max_disp`` with the default bins)."""
        return self.config.num_bins

    def reset_parameters(self) -> None:
        """GwcNet init: N(0, sqrt(2 / (prod(kernel) * out_channels))) for Conv2d/Conv3d weights,
        BN weight 1 and bias 0; transposed convolutions keep PyTorch's default, as in GwcNet."""
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d)):
                n = m.out_channels
                for k in m.kernel_size:
                    n *= k
                nn.init.normal_(m.weight, 0.0, (2.0 / n) ** 0.5)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def set_mc_dropout(self, enabled: bool = True) -> "GwcNet":
        """Make the dropout layers sample in eval mode (needs ``config.dropout > 0``)."""
        self.config.mc_dropout = bool(enabled)
        self.aggregation.set_mc_dropout(enabled)
        return self

    # -- forward --------------------------------------------------------------------------------
    def _check_inputs(self, left: torch.Tensor, right: torch.Tensor) -> None:
        for name, x in (("left", left), ("right", right)):
            if not isinstance(x, torch.Tensor) or x.dim() != 4 or x.shape[1] != 3:
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"{name} must be a (B, 3, H, W) tensor, got {shape}")
            if not x.is_floating_point():
                raise ValueError(f"{name} must be a float tensor in [0, 1], got {x.dtype}")
        if left.shape != right.shape:
            raise ValueError(f"left and right must have the same shape, got {tuple(left.shape)} "
                             f"and {tuple(right.shape)}")
        h, w = left.shape[-2:]
        m = self.size_multiple
        if h % m or w % m or h == 0 or w == 0:
            raise ValueError(f"H and W must be positive multiples of {m} (model.size_multiple), "
                             f"got {h}x{w}; pad the images, e.g. to "
                             f"{-(-h // m) * m}x{-(-w // m) * m}")

    def _normalize_input(self, images: torch.Tensor) -> torch.Tensor:
        """(2B, 3, H, W) in [0, 1] -> network input (``config.input_norm``)."""
        if self.config.input_norm == "instance":
            mean = images.mean(dim=(2, 3), keepdim=True)
            std = images.std(dim=(2, 3), keepdim=True)
            return (images - mean) / (std + 1e-2)
        return (images - self.mean) / self.std

    def _embedding(self, volume: torch.Tensor, costs: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        x = volume if cfg.embedding == "cost_volume" else costs.unsqueeze(1)   # (B, C, D4, h, w)
        x = x.contiguous()                              # channels_last_3d volumes: the default layout
        b, c, d4, h, w = x.shape
        groups = cfg.embedding_groups
        if groups != d4:
            x = x.view(b, c, groups, d4 // groups, h, w).mean(dim=3)
        return x.reshape(b, c * groups, h, w)

    def forward(self, left: torch.Tensor, right: torch.Tensor,
                all_heads: Optional[bool] = None) -> Dict[str, Any]:
        """Predict disparity logits for a rectified stereo pair.

        Parameters
        ----------
        left, right : Tensor (B, 3, H, W)
            RGB in [0, 1]; H, W multiples of ``size_multiple``.  ImageNet normalisation is
            done here.
        all_heads : bool, optional
            Compute every head (pre-hourglass + each hourglass).  Default: in training only; in
            eval only the final head is computed.

        Returns
        -------
        dict
            ``"logits"``: list of (B, K, H, W), one per computed head, last = final; K =
            ``num_bins``; channel k is bin k of ``config.bin_edges()`` (default bins: (k, k+1],
            centre k + 0.5).
            ``"disparity"`` (regression head only): list of (B, H, W) soft-argmin maps, px.
            ``"embedding"``: (B, E, H/4, W/4) on the native 1/4 grid, E = ``embedding_dim``,
            channel index ``c * G + g`` (aggregation channel c, disparity group g).  Not detached.
        """
        self._check_inputs(left, right)
        all_heads = self.training if all_heads is None else bool(all_heads)
        image_size = tuple(left.shape[-2:])
        b = left.shape[0]
        feats = self.feature(self._normalize_input(torch.cat((left, right), dim=0)))  # both views
        gwc = feats["gwc"]
        if self.config.correlation == "cosine":
            g = self.config.num_groups
            gwc = F.normalize(gwc.view(2 * b, g, -1, *gwc.shape[-2:]), dim=2, eps=1e-6)
            gwc = gwc.view(2 * b, -1, *gwc.shape[-2:]) * float(gwc.shape[2]) ** 0.5
        gwc_l, gwc_r = gwc[:b], gwc[b:]
        cat_l = cat_r = None
        if "concat" in feats:
            cat_l, cat_r = feats["concat"][:b], feats["concat"][b:]
        volume = build_cost_volume(gwc_l, gwc_r, self.config.max_disp // 4, self.config.num_groups,
                                   cat_l, cat_r, method=self.config.cost_volume_method)
        if self.channels_last_3d:
            volume = volume.contiguous(memory_format=torch.channels_last_3d)
        volumes = self.aggregation(volume)              # 1 + num_hourglasses volumes
        chosen = range(len(volumes)) if all_heads else [len(volumes) - 1]
        out: Dict[str, Any] = {"logits": []}
        if self.config.head == "regression":
            out["disparity"] = []
        costs = None
        for i in chosen:
            costs = self.classifiers[i](volumes[i])    # (B, D4, H4, W4)
            head_out = self.head(costs, image_size)
            for key, value in head_out.items():
                out[key].append(value)
        out["embedding"] = self._embedding(volumes[-1], costs)
        return out
