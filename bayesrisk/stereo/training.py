"""Training loop for the stereo models: OR loss (or smooth-L1), TSUD, checkpoints, resume.

Reproducibility is by construction: the sample order of epoch ``e`` and every random crop are
pure functions of ``(seed, e, index)``, and torch's global generator is reseeded at the start
of each epoch (dropout). Resuming from the checkpoint written at the end of epoch ``e`` therefore
replays exactly what an uninterrupted run would have done, so a run killed in the middle of
an epoch and resumed ends with the same weights.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from .._validation import check_tsud_quantile
from ..pmf import pmf_moments
from ..losses import ordinal_regression_loss, smooth_l1_loss, tsud_mask
from ..persistence import load_checked, save_checked

__all__ = ["TrainConfig", "EpochSeeded", "EpochSeededCrops", "CachedDataset", "train_stereo_model", "fit_loop",
           "TrainHooks", "FitState", "stereo_loss", "check_ground_truth", "check_training_samples", "resume_state",
           "dataset_fingerprint", "make_optimizer", "epoch_order", "begin_epoch", "epoch_record", "epoch_message",
           "save_checkpoint", "CHECKPOINT_KIND"]

CHECKPOINT_KIND = "stereo-checkpoint"


@dataclass
class TrainConfig:
    """Optimisation settings for :func:`train_stereo_model`.

    ``tsud_quantile`` None disables TSUD; otherwise from epoch ``ceil(tsud_start * epochs)``
    on, each batch drops the valid pixels whose detached data variance is above the
    ``tsud_quantile`` of the batch (docs/algorithms.md section 2).
    """

    epochs: int = 10
    batch_size: int = 2
    lr: float = 1e-3
    weight_decay: float = 0.0
    optimizer: str = "adam"
    lr_decay_epochs: tuple = ()
    lr_decay_factor: float = 0.5
    tsud_quantile: float | None = 0.95
    tsud_start: float = 0.5
    grad_clip: float | None = None
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0

    def __post_init__(self):
        if int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not (isinstance(self.weight_decay, (int, float)) and math.isfinite(self.weight_decay)
                and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {self.weight_decay!r}")
        if self.optimizer not in ("adam", "adamw", "sgd"):
            raise ValueError(f"optimizer must be 'adam', 'adamw' or 'sgd', got {self.optimizer!r}")
        check_tsud_quantile(self.tsud_quantile)
        if not 0 <= self.tsud_start <= 1:
            raise ValueError(f"tsud_start must be a fraction in [0, 1], got {self.tsud_start}")
        self.lr_decay_epochs = tuple(int(e) for e in self.lr_decay_epochs)

    @property
    def tsud_first_epoch(self) -> int | None:
        """Index of the first epoch trained with TSUD (None when TSUD is off)."""
        if self.tsud_quantile is None:
            return None
        return int(math.ceil(self.tsud_start * self.epochs))

    def to_dict(self) -> dict:
        out = asdict(self)
        out["lr_decay_epochs"] = list(self.lr_decay_epochs)
        return out


class CachedDataset(Dataset):
    """Keep the items of a deterministic dataset in memory after their first load.

    For small training sets whose items are expensive to decode or render (synthetic scenes,
    downscaled PNGs) and are a pure function of their index. Memory: one copy of every item.
    """

    def __init__(self, dataset):
        self.dataset = dataset
        self._items = {}

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        index = int(index)
        if index not in self._items:
            self._items[index] = self.dataset[index]
        return self._items[index]


class EpochSeeded(Dataset):
    """Base of the training views of a dataset whose randomness is a pure function of
    (seed, epoch, index): :meth:`rng` gives that generator; call :meth:`set_epoch` before each
    epoch (the training loop does)."""

    def __init__(self, dataset, seed=0):
        self.dataset = dataset
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self):
        return len(self.dataset)

    def rng(self, index) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, int(index)])


class EpochSeededCrops(EpochSeeded):
    """Random crops of a stereo dataset whose offsets depend only on (seed, epoch, index).

    Items keep only the stereo-contract keys (left, right, disparity, valid, name) and an
    optional per-pixel loss ``weight`` (H, W). Call
    :meth:`set_epoch` before each epoch. Samples smaller than ``crop_size`` raise a
    ValueError naming the sample and both sizes.
    """

    def __init__(self, dataset, crop_size, seed=0):
        super().__init__(dataset, seed)
        self.crop_size = (int(crop_size[0]), int(crop_size[1]))

    def __getitem__(self, index):
        sample = self.dataset[index]
        ch, cw = self.crop_size
        h, w = sample["left"].shape[-2:]
        if h < ch or w < cw:
            raise ValueError(
                f"sample {sample.get('name', index)!r} is {h}x{w} (HxW), smaller than the "
                f"crop size {ch}x{cw}; lower crop_size or upscale the data"
            )
        rng = self.rng(index)
        top = int(rng.integers(0, h - ch + 1))
        left = int(rng.integers(0, w - cw + 1))
        # only the contract's keys, so that datasets with extra entries can be mixed in a batch
        out = {"name": str(sample.get("name", index))}
        for key in ("left", "right", "disparity", "valid", "weight"):
            if key in sample:
                out[key] = sample[key][..., top : top + ch, left : left + cw]
        return out


def check_ground_truth(disparity, valid, max_disp, name="sample") -> None:
    """Raise ValueError when ground truth marked valid is not finite or not in (0, max_disp).

    Datasets mark ``valid = isfinite(d) & 0 < d < max_disp``; a dataset that does not would
    otherwise train silently on NaN or out-of-range targets.
    """
    valid = valid.bool()
    bad_nan = valid & ~torch.isfinite(disparity)
    if bool(bad_nan.any()):
        raise ValueError(f"{name}: disparity has {int(bad_nan.sum())} NaN/non-finite values marked valid")
    bad_neg = valid & (disparity <= 0)
    if bool(bad_neg.any()):
        raise ValueError(f"{name}: disparity has {int(bad_neg.sum())} negative or zero values marked valid "
                         "(valid ground truth must satisfy 0 < d < max_disp)")
    bad_big = valid & (disparity >= max_disp)
    if bool(bad_big.any()):
        raise ValueError(f"{name}: disparity has {int(bad_big.sum())} values >= max_disp={max_disp:g} marked "
                         "valid; raise max_disp or mark them invalid")


def check_training_samples(dataset, nuq_dataset, max_disp) -> None:
    """Check every full sample that training or the NUQ step will read, before training starts.

    Training sees random crops and NUQ the full images of ``nuq_dataset`` (default
    ``dataset``): bad ground truth anywhere in an image must fail now, not after the training
    run. Each sample needs the stereo contract's keys and valid ground truth in (0, max_disp)
    (:func:`check_ground_truth`). Costs one read of every sample.
    """
    for name, data in (("dataset", dataset), ("nuq_dataset", nuq_dataset)):
        if data is None or (name == "nuq_dataset" and data is dataset):
            continue
        n_valid = 0
        for i in range(len(data)):
            sample = data[i]
            label = f"{name} sample {sample.get('name', i)!r}"
            missing = [k for k in ("left", "right", "disparity", "valid") if k not in sample]
            if missing:
                raise ValueError(f"{label}: training samples need {missing} entries (stereo sample contract); "
                                 f"got {sorted(sample)}")
            for key in ("left", "right"):
                if not bool(torch.isfinite(torch.as_tensor(sample[key])).all()):
                    raise ValueError(f"{label}: the {key} image contains NaN or inf values")
            check_ground_truth(sample["disparity"], sample["valid"], max_disp, name=label)
            n_valid += int(torch.as_tensor(sample["valid"]).sum())
        if n_valid == 0:
            raise ValueError(f"no valid ground-truth pixels in the {name} ({len(data)} samples): nothing to train "
                             "the network or the model-uncertainty estimator on")


def dataset_fingerprint(dataset) -> dict:
    """What identifies a training set for resume checks: class, length, item names (hashed),
    and the ``downscale``/``max_disp``/``seed`` it was built with, where it has them."""
    import hashlib

    names = getattr(dataset, "names", None)
    out = {"class": type(dataset).__name__, "n": int(len(dataset))}
    if isinstance(names, (list, tuple)):
        out["names_sha256"] = hashlib.sha256("\n".join(map(str, names)).encode()).hexdigest()[:16]
    for key in ("downscale", "max_disp", "seed"):
        value = getattr(dataset, key, None)
        if isinstance(value, (int, float, str)) and not isinstance(value, bool):
            out[key] = value
    return out


def _resumable(cfg_dict: dict) -> dict:
    """The settings that must match for a resumed run to equal an uninterrupted one."""
    return {k: v for k, v in cfg_dict.items() if k not in ("device", "num_workers")}


def make_optimizer(model, cfg: TrainConfig):
    """The optimiser ``cfg.optimizer`` over the trainable parameters of ``model``."""
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.999), weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)


def epoch_order(n_samples: int, seed: int, epoch: int) -> list[int]:
    """The sample order of epoch ``epoch``: ``randperm(n, generator=seed * 7919 + epoch)``.

    The one seed rule of both loops (the DDP batches split these global batches).
    """
    g = torch.Generator().manual_seed(int(seed) * 7919 + int(epoch))
    return torch.randperm(int(n_samples), generator=g).tolist()


def _lr_for_epoch(cfg: TrainConfig, epoch: int) -> float:
    n_decays = sum(1 for e in cfg.lr_decay_epochs if epoch >= e)
    return cfg.lr * cfg.lr_decay_factor**n_decays


def stereo_loss(outputs, disparity, valid, edges, head_weights, *, head="ordinal", tsud_q=None,
                pixel_weight=None):
    """Weighted loss over the model's heads; returns (loss, n_pixels_used, n_valid).

    ``outputs["logits"]`` is a list of (B, K, H, W) logits (last = final head). With
    ``tsud_q`` the mask keeps the valid pixels whose final-head data variance is at most the
    batch's ``tsud_q`` quantile, and that mask is used for every head. ``pixel_weight``
    (B, H, W) multiplies each pixel's loss (multiplier bootstrap); the loss is then the
    weighted sum over the used pixels divided by their number.
    """
    logits = outputs["logits"]
    weights = list(head_weights)[-len(logits):] if head_weights else [1.0] * len(logits)
    mask = valid
    if tsud_q is not None:
        with torch.no_grad():
            centers = 0.5 * (edges[1:] + edges[:-1])
            _, var = pmf_moments(logits[-1].detach(), centers, dim=1)
        mask = tsud_mask(var, valid, tsud_q)
    total = logits[-1].new_zeros(())
    for i, (w, lg) in enumerate(zip(weights, logits)):
        reduction = "mean" if pixel_weight is None else "none"
        if head == "ordinal":
            term = ordinal_regression_loss(lg, disparity, edges, dim=1, mask=mask, reduction=reduction)
        else:
            term = smooth_l1_loss(outputs["disparity"][i], disparity, mask=mask, reduction=reduction)
        if pixel_weight is not None:
            term = (term * pixel_weight * mask).sum() / mask.sum().clamp_min(1)
        total = total + w * term
    return total, int(mask.sum()), int(valid.sum())


def _differences(saved, current, prefix="") -> list[str]:
    """``"field: checkpoint X, now Y"`` for every entry that differs (nested dicts by dotted name).

    A key the checkpoint lacks (a file written before it was recorded) is not compared.
    """
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) & set(current), key=str):
            out += _differences(saved[key], current[key], f"{prefix}{key}.")
        return out
    norm = (lambda v: list(v) if isinstance(v, tuple) else v)
    if norm(saved) != norm(current):
        return [f"{prefix.rstrip('.')}: checkpoint {saved!r}, now {current!r}"]
    return []


def resume_state(checkpoint_path, resume, cfg: TrainConfig, model, optimizer, device, extra_state=None):
    """Load model and optimiser state from ``checkpoint_path`` when resuming.

    Returns ``(history, start_epoch)``: ``([], 0)`` for a fresh run. Raises ValueError, naming
    every differing field, when the checkpoint was written with another training
    configuration or another ``extra_state`` (model configuration, bins, crop, dataset ...):
    the resumed run would then silently mix two runs. The schedule (``epochs``,
    ``lr_decay_epochs``, ``tsud_start``) may change for a longer or shorter continuation of the
    same run as long as the epochs already trained stay in the new schedule and were trained as
    it says: same learning rate and same TSUD use on every trained epoch.
    """
    if checkpoint_path is None or not resume or not Path(checkpoint_path).exists():
        return [], 0
    state = load_checked(checkpoint_path, kind=CHECKPOINT_KIND, map_location=device)
    saved_cfg = dict(state["train_config"])
    schedule = ("epochs", "lr_decay_epochs", "tsud_start")
    diffs = _differences({k: v for k, v in _resumable(saved_cfg).items() if k not in schedule},
                         {k: v for k, v in _resumable(cfg.to_dict()).items() if k not in schedule})
    diffs += _differences(state.get("extra") or {}, extra_state or {})
    done = int(state["epoch"]) + 1
    history = list(state["history"])
    saved_decays = tuple(int(e) for e in saved_cfg.get("lr_decay_epochs", ()))
    moved = [e for e in range(done) if sum(e >= m for m in saved_decays) != sum(e >= m for m in cfg.lr_decay_epochs)]
    if moved:
        diffs.append(f"lr_decay_epochs: checkpoint {list(saved_decays)}, now {list(cfg.lr_decay_epochs)} changes the "
                     f"learning rate of trained epoch(s) {[e + 1 for e in moved]}")
    if done > cfg.epochs:
        diffs.append(f"epochs: the checkpoint has {done} epochs trained, more than the {cfg.epochs} asked for")
    elif any(bool(h.get("tsud")) != (cfg.tsud_first_epoch is not None and h["epoch"] >= cfg.tsud_first_epoch)
             for h in history):
        diffs.append(f"epochs: with epochs={cfg.epochs} TSUD would start at epoch {cfg.tsud_first_epoch}, but the "
                     f"{done} trained epochs followed epochs={saved_cfg.get('epochs')}")
    if diffs:
        raise ValueError(
            f"{checkpoint_path} was written with a different training configuration; resume with the same "
            "settings or start a new run (--overwrite, or another --out). Differences: " + "; ".join(diffs)
        )
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    return history, done


def begin_epoch(dataset, optimizer, cfg: TrainConfig, epoch: int) -> bool:
    """Reseed, set the dataset's epoch and the learning rate; returns whether TSUD is on."""
    torch.manual_seed(cfg.seed * 1_000_003 + epoch)
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    for group in optimizer.param_groups:
        group["lr"] = _lr_for_epoch(cfg, epoch)
    return cfg.tsud_first_epoch is not None and epoch >= cfg.tsud_first_epoch


def epoch_record(epoch, losses, use_tsud, used, valid_total, cfg: TrainConfig, t0) -> dict:
    """One entry of the training history."""
    return {
        "epoch": epoch,
        "loss": float(np.mean(losses)) if losses else float("nan"),
        "tsud": bool(use_tsud),
        "pixels_used": used,
        "pixels_valid": valid_total,
        "lr": _lr_for_epoch(cfg, epoch),
        "seconds": time.perf_counter() - t0,
    }


def save_checkpoint(path, model, optimizer, epoch, history, cfg: TrainConfig, extra_state=None):
    """Write the end-of-epoch checkpoint atomically (overwriting the previous one)."""
    save_checked(
        {
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "epoch": epoch,
            "history": history,
            "train_config": cfg.to_dict(),
            "extra": extra_state or {},
        },
        path,
        kind=CHECKPOINT_KIND,
        overwrite=True,
    )


def epoch_message(record: dict, epochs: int) -> str:
    """The one-line report of a history entry (TSUD share, seconds, processes under DDP)."""
    kept = record["pixels_used"] / max(record["pixels_valid"], 1)
    procs = f", {record['world_size']} processes" if "world_size" in record else ""
    return (f"epoch {record['epoch'] + 1}/{epochs}: loss {record['loss']:.4f}"
            + (f", TSUD kept {kept:.1%} of valid pixels" if record["tsud"] else "")
            + f" ({record['seconds']:.1f} s{procs})")


@dataclass
class FitState:
    """What :func:`fit_loop` shares with its hooks (the role of skorch's ``net`` in callbacks)."""

    module: torch.nn.Module  # the network: optimiser, head weights, checkpoint
    forward: object  # what runs a batch: ``module`` or its DistributedDataParallel wrapper
    optimizer: torch.optim.Optimizer
    config: TrainConfig
    edges: torch.Tensor
    device: torch.device
    head: str = "ordinal"
    verbose: int = 1
    checkpoint_path: object = None
    extra_state: dict | None = None
    history: list = field(default_factory=list)
    epoch: int = 0
    use_tsud: bool = False
    losses: list = field(default_factory=list)
    used: int = 0
    valid_total: int = 0

    @property
    def head_weights(self):
        return getattr(self.module, "heads_weights", None)

    @property
    def tsud_q(self):
        """The TSUD quantile of this epoch (None before ``tsud_first_epoch`` or when off)."""
        return self.config.tsud_quantile if self.use_tsud else None


class TrainHooks:
    """The steps of :func:`fit_loop` that differ between runs; this class is the single-process run.

    The loop calls ``setup`` once, then per epoch ``on_epoch_begin`` and ``batches``, per batch
    ``check_batch``, ``batch_loss`` and ``on_batch_end``, and at the end of the epoch
    ``on_epoch_end`` and ``save_checkpoint``. Subclass to change a step;
    :class:`bayesrisk.scale.distributed.DistributedHooks` is the DDP run.
    """

    def __init__(self):
        self._bar = None

    def setup(self, model, config: TrainConfig):
        """Place ``model`` on its device; returns ``(module, forward, device)``."""
        device = torch.device(config.device)
        model.to(device)
        return model, model, device

    def on_epoch_begin(self, state: FitState, dataset) -> None:
        """Called once the epoch is reseeded and its learning rate set (:func:`begin_epoch`)."""

    def batches(self, state: FitState, dataset):
        """The epoch's batches: :func:`epoch_order` cut into ``batch_size`` batches (progress bar)."""
        from tqdm.auto import tqdm

        cfg = state.config
        order = epoch_order(len(dataset), cfg.seed, state.epoch)
        loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=order, num_workers=cfg.num_workers,
                            drop_last=False)
        self._bar = tqdm(loader, desc=f"epoch {state.epoch + 1}/{cfg.epochs}", disable=not state.verbose,
                         leave=False, unit="batch")
        return self._bar

    def check_batch(self, state: FitState, batch: dict) -> bool:
        """Whether to train on ``batch``: False without valid pixels; bad ground truth raises."""
        if not bool(batch["valid"].any()):
            return False
        check_ground_truth(batch["disparity"], batch["valid"], float(state.edges[-1]),
                           name=f"batch {list(batch['name'])}")
        return True

    def batch_loss(self, state: FitState, outputs, batch: dict):
        """``(loss to backpropagate, its value, pixels used, valid pixels)`` of one batch."""
        loss, n_used, n_valid = stereo_loss(outputs, batch["disparity"], batch["valid"], state.edges,
                                            state.head_weights, head=state.head, tsud_q=state.tsud_q,
                                            pixel_weight=batch.get("weight"))
        return loss, float(loss.detach()), n_used, n_valid

    def on_batch_end(self, state: FitState, loss: float) -> None:
        if self._bar is not None:
            self._bar.set_postfix(loss=f"{loss:.4f}")

    def on_epoch_end(self, state: FitState, record: dict) -> None:
        """Called with the epoch's history entry (already in ``state.history``)."""
        if state.verbose:
            from tqdm.auto import tqdm

            tqdm.write(epoch_message(record, state.config.epochs))

    def save_checkpoint(self, state: FitState) -> None:
        if state.checkpoint_path is not None:
            save_checkpoint(state.checkpoint_path, state.module, state.optimizer, state.epoch, state.history,
                            state.config, state.extra_state)


def _on_device(batch: dict, device) -> dict:
    """The batch's tensors on ``device`` (``weight`` where the dataset gives one) and its names."""
    out = {k: batch[k].to(device) for k in ("left", "right", "disparity", "valid", "weight") if k in batch}
    out["name"] = batch.get("name", [])
    return out


def _train_step(state: FitState, hooks: TrainHooks, batch: dict) -> None:
    """One optimiser step on ``batch``, unless ``hooks.check_batch`` skips it."""
    if not hooks.check_batch(state, batch):
        return
    outputs = state.forward(batch["left"], batch["right"])
    loss, value, n_used, n_valid = hooks.batch_loss(state, outputs, batch)
    if not math.isfinite(value):
        raise FloatingPointError(f"non-finite training loss at epoch {state.epoch + 1}; lower lr "
                                 f"(now {state.config.lr}) or check the data")
    state.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if state.config.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(state.module.parameters(), state.config.grad_clip)
    state.optimizer.step()
    state.losses.append(value)
    state.used += n_used
    state.valid_total += n_valid
    hooks.on_batch_end(state, value)


def fit_loop(model, dataset, edges, config: TrainConfig, *, hooks: TrainHooks | None = None, head="ordinal",
             checkpoint_path=None, resume=False, verbose=1, extra_state=None) -> list[dict]:
    """The training loop of :func:`train_stereo_model` and of the DDP path (skorch's ``fit_loop``).

    Owns what both runs share: resume, the per-epoch reseeding, learning rate and TSUD switch
    (:func:`begin_epoch`), the optimiser step, the non-finite-loss check and the history;
    ``hooks`` (:class:`TrainHooks`, the single-process run by default) supply the batches, the
    ground-truth check, the loss and the checkpoint writing. Arguments as in
    :func:`train_stereo_model`; returns the history.
    """
    hooks = TrainHooks() if hooks is None else hooks
    cfg = config
    module, forward, device = hooks.setup(model, cfg)
    edges = torch.as_tensor(edges, dtype=torch.float32, device=device)
    optimizer = make_optimizer(module, cfg)
    history, start_epoch = resume_state(checkpoint_path, resume, cfg, module, optimizer, device, extra_state)
    if len(dataset) == 0:
        raise ValueError("the training dataset is empty")
    state = FitState(module, forward, optimizer, cfg, edges, device, head=head, verbose=verbose,
                     checkpoint_path=checkpoint_path, extra_state=extra_state, history=history)
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        state.epoch, state.losses, state.used, state.valid_total = epoch, [], 0, 0
        state.use_tsud = begin_epoch(dataset, optimizer, cfg, epoch)
        hooks.on_epoch_begin(state, dataset)
        batches = hooks.batches(state, dataset)
        forward.train()
        for batch in batches:
            _train_step(state, hooks, _on_device(batch, device))
        record = epoch_record(epoch, state.losses, state.use_tsud, state.used, state.valid_total, cfg, t0)
        history.append(record)
        hooks.on_epoch_end(state, record)
        hooks.save_checkpoint(state)
    return history


def train_stereo_model(
    model,
    dataset,
    edges,
    config: TrainConfig,
    *,
    head: str = "ordinal",
    checkpoint_path=None,
    resume: bool = False,
    verbose: int = 1,
    extra_state: dict | None = None,
) -> list[dict]:
    """Train ``model`` on ``dataset`` (items follow the stereo sample contract) in this process.

    Parameters
    ----------
    model : torch.nn.Module
        A stereo model whose forward returns ``{"logits": [...], ...}`` (GwcNet contract).
    dataset : Dataset
        Training samples of equal size within a batch (use :class:`EpochSeededCrops`).
    edges : torch.Tensor of shape (K+1,)
        Bin edges in px for the OR loss.
    config : TrainConfig
    head : {"ordinal", "regression"}
    checkpoint_path : path or None
        Written atomically at the end of every epoch (model, optimiser, history).
    resume : bool
        Continue from ``checkpoint_path`` if it exists.
    extra_state : dict or None
        Plain values stored in the checkpoint (e.g. the pipeline configuration).

    Returns
    -------
    history : list of dict, one per epoch (loss, tsud, pixels used, seconds).
    """
    return fit_loop(model, dataset, edges, config, head=head, checkpoint_path=checkpoint_path, resume=resume,
                    verbose=verbose, extra_state=extra_state)
