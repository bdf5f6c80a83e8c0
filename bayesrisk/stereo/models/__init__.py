"""GwcNet stereo model split into its architecture blocks (one file per block).

- ``feature``      2-D unary feature extractor (1/4 resolution) + concat-feature branch
- ``cost_volume``  group-wise correlation and concatenation volumes
- ``aggregation``  pre-hourglass + stacked 3-D hourglasses (optional MC dropout)
- ``heads``        per-volume classifiers, trilinear upsampling, ordinal / regression heads
- ``fold``         eval batch-norm folding (the fast inference copy of ``run_network(fast=True)``)
- ``gwcnet``       ``GwcNetConfig`` (presets) and ``GwcNet`` composing the blocks
"""
from .gwcnet import GwcNet, GwcNetConfig
from .heads import disparity_centers, soft_argmin

__all__ = ["GwcNet", "GwcNetConfig", "disparity_centers", "soft_argmin"]
