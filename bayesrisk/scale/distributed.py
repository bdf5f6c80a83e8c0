"""DistributedDataParallel training of the stereo model (torchrun; gloo on CPU, NCCL on GPU).

Both paths run the one loop :func:`bayesrisk.stereo.training.fit_loop`; the DDP steps are
the hooks of :class:`DistributedHooks`. The single-process run
(:func:`~bayesrisk.stereo.training.train_stereo_model`) visits epoch ``e`` in the order
:func:`~bayesrisk.stereo.training.epoch_order` in batches of ``batch_size``.
:class:`DistributedEpochBatches` splits *each of those global batches* into ``world_size``
contiguous pieces, so that the union of what the ranks see in step ``t`` is exactly the
single-process batch ``t``, and :class:`DistributedHooks` weights
each rank's loss so that the averaged DDP gradient is the gradient of the single-process
batch loss (a mean over the batch's used pixels):

    loss_r = mean_r * n_r * world_size / sum_r' n_r'

TSUD uses the global batch quantile (the ranks' data variances are gathered), not a
per-rank one. With these, one epoch on ``W`` processes equals one epoch on one process up
to float rounding -- except for layers whose output depends on the per-process batch:

- **BatchNorm** in training mode normalises with per-rank statistics. On CUDA the model is
  converted to ``SyncBatchNorm`` (``sync_batchnorm="auto"``), which makes the statistics
  global. PyTorch's SyncBatchNorm does not run on the CPU, so on gloo/CPU the statistics
  are per rank (each rank normalises its ``batch_size / W`` samples); the test of
  equality therefore uses a model without BatchNorm. Running statistics follow DDP's
  default (rank 0's buffers are broadcast at each forward).
- **Dropout** masks are drawn from the same reseeded generator on every rank, so they
  differ from the single-process masks (the GwcNet presets have no dropout by default).

Each rank validates its piece of every batch with the single-process loop's
:func:`~bayesrisk.stereo.training.check_ground_truth` (finite, ``0 < d < max_disp`` on
valid pixels); the verdict is all-reduced with the batch's valid-pixel count, so a bad
sample on one rank raises a ValueError on every rank (naming the samples on the rank that
holds them) instead of leaving the others waiting in a collective. The loss is
:func:`~bayesrisk.stereo.training.stereo_loss`, as in the single-process loop.

Checkpoints (same format and kind as ``train_stereo_model``, so either loop can resume
the other's) are written by rank 0 only, followed by a barrier.

Command line (synthetic data; for a real dataset call :func:`train_distributed` from your
own script under torchrun)::

    python -m torch.distributed.run --nproc_per_node 2 -m bayesrisk.scale.distributed \\
        --synthetic 8 --height 64 --width 96 --max-disp 16 --epochs 1 --batch-size 4 \\
        --checkpoint ddp.pt
"""
from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from ..pmf import pmf_moments
from ..losses import tsud_mask
from ..stereo.training import (
    EpochSeededCrops,
    TrainConfig,
    TrainHooks,
    check_ground_truth,
    epoch_order,
    fit_loop,
    stereo_loss,
)

__all__ = ["DistributedEpochBatches", "DistributedHooks", "init_distributed", "main", "train_distributed"]


class DistributedEpochBatches:
    """Per-rank pieces of the single-process seeded batches (a DistributedSampler analogue).

    Epoch ``e``'s order is :func:`~bayesrisk.stereo.training.epoch_order`, as in
    ``train_stereo_model``; global batch ``t`` is ``order[t*B:(t+1)*B]`` and rank
    ``r`` gets its ``r``-th piece of ``numpy.array_split(batch, world_size)`` (contiguous;
    equal sizes ``B / W`` when ``W`` divides ``B``). A rank whose piece of the last,
    short batch is empty gets an empty list. Iterating yields one list of dataset indices
    per global batch; every rank yields the same number of lists.

    Examples
    --------
    >>> b0 = DistributedEpochBatches(5, 4, rank=0, world_size=2, seed=0)
    >>> b1 = DistributedEpochBatches(5, 4, rank=1, world_size=2, seed=0)
    >>> [p + q for p, q in zip(b0, b1)] == [list(g) for g in b0.global_batches()]
    True
    """

    def __init__(self, n_samples, batch_size, rank=None, world_size=None, seed=0):
        if rank is None or world_size is None:
            initialised = dist.is_available() and dist.is_initialized()
            rank = dist.get_rank() if (rank is None and initialised) else (rank or 0)
            world_size = (dist.get_world_size() if (world_size is None and initialised)
                          else (world_size or 1))
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
        self.n_samples = int(n_samples)
        self.batch_size = int(batch_size)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch):
        self.epoch = int(epoch)

    def order(self):
        return epoch_order(self.n_samples, self.seed, self.epoch)

    def global_batches(self):
        order = self.order()
        return [order[s:s + self.batch_size] for s in range(0, self.n_samples, self.batch_size)]

    def __iter__(self):
        for batch in self.global_batches():
            yield [int(i) for i in np.array_split(np.asarray(batch, dtype=np.int64),
                                                  self.world_size)[self.rank]]

    def __len__(self):
        return (self.n_samples + self.batch_size - 1) // self.batch_size


def init_distributed(device="cpu"):
    """Initialise the default process group from torchrun's environment if needed.

    Backend NCCL for CUDA devices, gloo otherwise. Returns ``(rank, world_size,
    device)`` with the CUDA device set to ``cuda:LOCAL_RANK``.
    """
    dev = torch.device(device)
    if dev.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), dev


def _global_threshold(var, valid, quantile):
    """The TSUD threshold over the valid variances of all ranks (as ``tsud_mask``)."""
    vals = var[valid & torch.isfinite(var)].detach().float()
    n = torch.tensor([vals.numel()], device=var.device)
    sizes = [torch.zeros_like(n) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, n)
    top = int(max(int(s) for s in sizes))
    pad = torch.full((max(top, 1),), float("inf"), device=var.device)
    pad[: vals.numel()] = vals
    parts = [torch.empty_like(pad) for _ in sizes]
    dist.all_gather(parts, pad)
    allv = torch.cat([p[: int(s)] for p, s in zip(parts, sizes)])
    if allv.numel() == 0:
        return None
    keep = tsud_mask(allv, None, quantile)
    return allv[keep].max()  # u <= this  <=>  u <= tsud's interpolated threshold


def _has_batchnorm(model):
    return any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())


def _sync_batchnorm(model, sync, device, rank, world):
    """``model`` with SyncBatchNorm where asked and possible (see :func:`train_distributed`)."""
    if sync is True and device.type == "cpu":
        raise ValueError("SyncBatchNorm needs CUDA in PyTorch; use sync_batchnorm=False on the CPU")
    if not (_has_batchnorm(model) and world > 1):
        return model
    if sync is True or (sync == "auto" and device.type == "cuda"):
        return torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    if rank == 0:
        warnings.warn(
            "the model has BatchNorm layers and they are not synchronised (SyncBatchNorm "
            "needs CUDA): each rank normalises with the statistics of its own "
            f"batch_size/{world} samples, so results differ from a single-process run",
            UserWarning, stacklevel=5)  # the caller of train_distributed
    return model


class DistributedHooks(TrainHooks):
    """The DDP steps of :func:`~bayesrisk.stereo.training.fit_loop` (see the module doc).

    ``setup`` wraps the model in DistributedDataParallel (whose backward all-reduces the
    gradients); ``batches`` gives this rank its pieces of the single-process batches;
    ``check_batch`` all-reduces the ground-truth verdict and the valid-pixel count;
    ``batch_loss`` uses the global TSUD threshold and weights the rank's loss so that the
    averaged gradient is the single-process one; rank 0 alone reports and writes checkpoints.
    """

    def __init__(self, sync_batchnorm="auto"):
        super().__init__()
        self.sync_batchnorm = sync_batchnorm
        self.rank, self.world = 0, 1
        self._n_valid_all = 0.0

    def setup(self, model, config):
        from torch.nn.parallel import DistributedDataParallel as DDP

        self.rank, self.world, device = init_distributed(config.device)
        model.to(device)
        model = _sync_batchnorm(model, self.sync_batchnorm, device, self.rank, self.world)
        ddp = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)
        return ddp.module, ddp, device

    def batches(self, state, dataset):
        """This rank's pieces; an empty piece (last, short batch) is a stand-in sample with no
        valid pixel, so that the rank still takes part in DDP's gradient all-reduce."""
        cfg = state.config
        split = DistributedEpochBatches(len(dataset), cfg.batch_size, self.rank, self.world, cfg.seed)
        split.set_epoch(state.epoch)
        pieces = list(split)
        firsts = [g[0] for g in split.global_batches()]
        sampler = [p if p else [f] for p, f in zip(pieces, firsts)]
        for batch, piece in zip(DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.num_workers), pieces):
            yield batch if piece else dict(batch, valid=torch.zeros_like(batch["valid"]))

    def _allsum(self, state, *values):
        t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=state.device)
        dist.all_reduce(t)
        return t.tolist()

    def check_batch(self, state, batch):
        """The single-process check on this rank's piece; the verdict rides on the valid-pixel
        all-reduce, so a bad piece on one rank stops every rank (none waits in a collective)."""
        try:
            check_ground_truth(batch["disparity"], batch["valid"], float(state.edges[-1]),
                               name=f"batch {list(batch['name'])} (rank {self.rank})")
            bad = None
        except ValueError as exc:
            bad = exc
        self._n_valid_all, n_bad = self._allsum(state, batch["valid"].sum(), bad is not None)
        if n_bad:
            if bad is not None:
                raise bad
            raise ValueError(
                f"invalid ground truth in epoch {state.epoch + 1} on {int(n_bad)} other rank(s) "
                f"of {self.world} (this is rank {self.rank}); their error names the samples")
        return self._n_valid_all != 0  # the single-process loop skips a batch without valid pixels

    def batch_loss(self, state, outputs, batch):
        """``loss_r = mean_r * n_r * world_size / sum n``; its value is the global batch mean."""
        valid, mask = batch["valid"], batch["valid"]
        if state.use_tsud:
            with torch.no_grad():
                centers = 0.5 * (state.edges[1:] + state.edges[:-1])
                _, var = pmf_moments(outputs["logits"][-1].detach(), centers, dim=1)
                thr = _global_threshold(var, valid, state.config.tsud_quantile)
            mask = valid & torch.isfinite(var) & (var <= thr)
        n_used = int(mask.sum())
        if n_used:
            mean_r, _, _ = stereo_loss(outputs, batch["disparity"], mask, state.edges, state.head_weights,
                                       head=state.head, tsud_q=None, pixel_weight=batch.get("weight"))
        else:  # keep the graph (DDP needs every parameter's gradient), value 0
            mean_r = sum(lg.sum() for lg in outputs["logits"]) * 0.0
        n_used_all, loss_sum = self._allsum(state, n_used, float(mean_r.detach()) * n_used)
        loss = mean_r * (n_used * self.world / max(n_used_all, 1.0))
        return loss, loss_sum / max(n_used_all, 1.0), int(n_used_all), int(self._n_valid_all)

    def on_epoch_end(self, state, record):
        record["world_size"] = self.world
        if self.rank == 0:
            super().on_epoch_end(state, record)

    def save_checkpoint(self, state):
        if state.checkpoint_path is None:
            return
        if self.rank == 0:
            super().save_checkpoint(state)
        dist.barrier()


def train_distributed(model, dataset, edges, config: TrainConfig, *, head: str = "ordinal", checkpoint_path=None,
                      resume: bool = False, verbose: int = 1, extra_state: dict | None = None,
                      sync_batchnorm="auto") -> list[dict]:
    """``train_stereo_model`` with DistributedDataParallel; call on every rank.

    Same arguments, history and checkpoint format as
    :func:`bayesrisk.stereo.training.train_stereo_model` (the same
    :func:`~bayesrisk.stereo.training.fit_loop`, with :class:`DistributedHooks`);
    ``config.batch_size`` is the **global** batch (each rank processes
    ``batch_size / world_size`` samples per step). The process group is initialised from the
    torchrun environment when it is not yet (gloo for ``config.device="cpu"``, NCCL for
    "cuda"; each rank uses ``cuda:LOCAL_RANK``).

    Parameters
    ----------
    sync_batchnorm : {"auto", True, False}
        Convert BatchNorm layers to ``SyncBatchNorm`` ("auto": on CUDA only; PyTorch's
        SyncBatchNorm has no CPU kernel, so True on the CPU raises). Without it, a model
        with BatchNorm trains with per-rank batch statistics and differs from the
        single-process run (a warning says so).

    Returns
    -------
    history : list of dict (identical on every rank; losses are global batch means).
    """
    return fit_loop(model, dataset, edges, config, hooks=DistributedHooks(sync_batchnorm), head=head,
                    checkpoint_path=checkpoint_path, resume=resume, verbose=verbose, extra_state=extra_state)


def main(argv=None):
    """Command line: DDP training of a GwcNet on synthetic scenes (run under torchrun)."""
    from ..bins import make_bin_edges
    from ..stereo.models.gwcnet import GwcNet, GwcNetConfig
    from ..stereo.synthetic import SyntheticStereo

    p = argparse.ArgumentParser(prog="python -m torch.distributed.run --nproc_per_node N -m bayesrisk.scale.distributed",
                                description=__doc__.splitlines()[0])
    p.add_argument("--synthetic", type=int, default=8, help="number of synthetic scenes")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--crop", type=int, nargs=2, default=None, metavar=("H", "W"))
    p.add_argument("--max-disp", type=int, default=16)
    p.add_argument("--preset", default="small")
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--batch-size", type=int, default=2, help="global batch size")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--tsud-quantile", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--history", default=None, help="write the history as JSON (rank 0)")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    model = GwcNet(GwcNetConfig.preset(args.preset, max_disp=args.max_disp))
    data = SyntheticStereo(args.synthetic, height=args.height, width=args.width,
                           max_disp=args.max_disp, seed=args.seed)
    if args.crop:
        data = EpochSeededCrops(data, tuple(args.crop), args.seed)
    cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                      tsud_quantile=args.tsud_quantile, seed=args.seed, device=args.device)
    edges = make_bin_edges(args.max_disp, 0.0, float(args.max_disp))
    hist = train_distributed(model, data, edges, cfg, checkpoint_path=args.checkpoint,
                             resume=args.resume, extra_state={"model_config": model.config.to_dict()}
                             if hasattr(model, "config") else None)
    if dist.get_rank() == 0 and args.history:
        Path(args.history).write_text(json.dumps(hist, indent=1))
    dist.barrier()
    dist.destroy_process_group()
    return hist


if __name__ == "__main__":
    main()
