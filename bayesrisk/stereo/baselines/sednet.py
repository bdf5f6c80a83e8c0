"""SEDNet's uncertainty head on a frozen stereo backbone, with an optional TSUD fine-tune.

:class:`SEDNetHead` is SEDNet's per-pixel uncertainty MLP on the pairwise differences of the
network's intermediate disparity estimates (every head's PMF mean, from the all-heads forward
of :func:`~bayesrisk.stereo.inference.run_network`), trained on top of a *frozen* backbone with
the KG (Laplace NLL on inliers) or UC (KG + histogram KL) loss; data = 2 sigma**2 (Laplace
variance, px**2). With TSUD, a copy of the backbone is fine-tuned with the high-sigma pixels
removed from its disparity loss (:class:`TSUDWeights`) and the head is refitted.
"""
from __future__ import annotations

import itertools
import math
import time

import numpy as np
import torch
from sklearn.base import clone
from torch import nn
from torch.utils.data import Dataset

from ..._validation import check_confidence_level, check_tsud_quantile
from ...pmf import pmf_interval
from ...losses import laplace_nll_loss
from ..evaluation import StereoEvaluation, evaluate_predictor
from ..inference import head_means, run_network
from ..prediction import StereoPrediction, to_image_tensor

__all__ = ["TSUDWeights", "SEDNetHead"]


def _all_head_means(backbone, left, right):
    """Every head's PMF mean (B, n_heads, H, W) px and the final head's logits (B, K, H, W) of a
    fitted pipeline on (B, 3, H, W) images of any size (its device and ``max_forward_pixels``)."""
    out = run_network(backbone.model_, left, right, device=backbone.device, all_heads=True,
                      max_forward_pixels=backbone.max_forward_pixels)
    return head_means(out.logits, backbone.bin_edges_), out.logits[-1]


def _soft_histogram(x, centers, bandwidth):
    """Normalised Gaussian soft histogram of the values ``x`` (n,) over ``centers`` (J,)."""
    w = torch.exp(-0.5 * ((x[:, None] - centers[None, :]) / bandwidth) ** 2)
    h = w.sum(0) + 1e-8
    return h / h.sum()


class _SigmaMLP(nn.Module):
    def __init__(self, n_in, hidden):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

    def forward(self, x):
        return self.net(x).squeeze(-1)


class TSUDWeights(Dataset):
    """Add a 0/1 TSUD loss ``weight`` map (H, W) that drops the most uncertain valid pixels.

    For every item, ``score(left, right)`` (an (H, W) uncertainty map on the full image, e.g.
    SEDNet's sigma in px) is computed once, here in the constructor; the ``ceil(quantile *
    n_valid)`` valid pixels with the lowest score get weight 1 (the per-image ``quantile`` of
    the score over valid pixels, ties broken by pixel order so that the kept fraction is
    exact), the other valid pixels and the invalid ones get 0. An existing ``weight`` is
    multiplied. :class:`~bayesrisk.stereo.training.EpochSeededCrops` crops the map with the
    sample, and the training loss multiplies each pixel's loss by it.

    Attributes
    ----------
    dropped_fraction : float
        Fraction of all valid pixels with weight 0.
    """

    def __init__(self, dataset, score, quantile):
        check_tsud_quantile(quantile, "quantile", allow_none=False)
        self.dataset, self.quantile = dataset, float(quantile)
        self._keep = []
        n_valid = n_dropped = 0
        for i in range(len(dataset)):
            s = dataset[i]
            valid = torch.as_tensor(s["valid"]).bool()
            u = torch.as_tensor(score(s["left"], s["right"])).float()
            if u.shape != valid.shape:
                raise ValueError(f"score returned shape {tuple(u.shape)} for an item of shape {tuple(valid.shape)}")
            keep = torch.zeros(valid.numel(), dtype=torch.bool)
            idx = torch.nonzero(valid.flatten()).squeeze(1)
            n_keep = math.ceil(self.quantile * len(idx) - 1e-9)
            order = torch.argsort(u.flatten()[idx], stable=True)
            keep[idx[order[:n_keep]]] = True
            self._keep.append(keep.reshape(valid.shape))
            n_valid += len(idx)
            n_dropped += len(idx) - n_keep
        self.dropped_fraction = n_dropped / max(n_valid, 1)

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        sample = dict(self.dataset[index])
        weight = self._keep[index].float()
        if "weight" in sample:
            weight = weight * torch.as_tensor(sample["weight"]).float()
        sample["weight"] = weight
        return sample


class SEDNetHead:
    """SEDNet-style uncertainty on top of a fitted regression (or ordinal) pipeline.

    Features per pixel: the signed and absolute pairwise differences of the heads' disparity
    estimates (soft-argmin / PMF means of ``forward(all_heads=True)``; ``n_heads =
    num_hourglasses + 1``). A small MLP predicts ``log sigma`` (px). Without TSUD the
    backbone is frozen (SEDNet trains jointly; here only the uncertainty head is learnt, so
    those SEDNet rows share the disparity of their backbone).

    Parameters
    ----------
    loss : {"smooth_l1", "kg", "uc"}
        "smooth_l1": no uncertainty head (SEDNet's smooth-L1 row: disparity only, data=None).
        "kg": Laplace NLL ``|y_hat - y| / sigma + log sigma`` on inliers (errors within the
        ``inlier_quantile`` of the batch). "uc": KG + ``uc_weight`` * KL(hist(|e|) || hist(sigma))
        between soft histograms of the absolute errors and of sigma over ``n_hist_bins`` bins.
    hidden : int, epochs : int, lr : float, batch_pixels : int
        MLP width, passes over the collected pixels, Adam step size, pixels per step.
    pixels_per_image : int
        Valid pixels sampled per training image (seeded).
    tsud_quantile : float in (0, 1] or None
        TSUD on the *disparity* loss, a three-stage approximation of SEDNet's joint training:
        (1) fit the sigma head on the frozen backbone; (2) fine-tune a copy of the backbone
        (the passed pipeline is never modified) for ``tsud_finetune_epochs`` with its own
        training recipe (smooth-L1 for the regression head), each pixel's loss weighted by
        :class:`TSUDWeights`: 1 where the stage-1 sigma is within this per-image quantile of
        sigma over the valid pixels, 0 elsewhere; (3) refit the sigma head on the fine-tuned
        backbone, which then gives the disparity. The sigma head's own loss is never masked.
        Needs ``loss`` "kg" or "uc".
    tsud_finetune_epochs : int, default=1
        Epochs of the TSUD fine-tune (no learning-rate decay).
    tsud_finetune_lr : float or None, default=None
        Learning rate of the fine-tune (None: the backbone's ``lr``).
    random_state : int

    Attributes
    ----------
    backbone_ : the pipeline giving the disparity (the fine-tuned copy with TSUD)
    mlp_ : the sigma MLP (None for "smooth_l1")
    loss_curve_ : list of float, the final head's mean loss per epoch
    tsud_dropped_ : float, fraction of the fine-tune's valid pixels with weight 0 (TSUD only)
    finetune_seconds_ : float, wall time of stage 2 (0.0 without TSUD)
    fit_seconds_ : float, wall time of :meth:`fit` (all stages, backbone training excluded)

    Notes
    -----
    Data uncertainty = ``2 sigma**2``, the variance of a Laplace law of scale sigma (px**2).
    """

    def __init__(self, loss="uc", hidden=32, epochs=20, lr=1e-2, batch_pixels=4096, pixels_per_image=2000,
                 inlier_quantile=0.95, uc_weight=1.0, n_hist_bins=32, tsud_quantile=None, tsud_finetune_epochs=1,
                 tsud_finetune_lr=None, random_state=0):
        self.loss, self.hidden, self.epochs, self.lr = loss, hidden, epochs, lr
        self.batch_pixels, self.pixels_per_image = batch_pixels, pixels_per_image
        self.inlier_quantile, self.uc_weight, self.n_hist_bins = inlier_quantile, uc_weight, n_hist_bins
        self.tsud_quantile, self.tsud_finetune_epochs = tsud_quantile, tsud_finetune_epochs
        self.tsud_finetune_lr, self.random_state = tsud_finetune_lr, random_state

    @staticmethod
    def features(head_means):
        """(B, n_heads, H, W) head estimates -> (B, F, H, W), F = 2 * C(n_heads, 2) (>= 1)."""
        n = head_means.shape[1]
        pairs = list(itertools.combinations(range(n), 2))
        if not pairs:
            return head_means.new_zeros(head_means.shape[0], 1, *head_means.shape[2:])
        diffs = torch.stack([head_means[:, i] - head_means[:, j] for i, j in pairs], dim=1)
        return torch.cat([diffs, diffs.abs()], dim=1)

    def _check_params(self):
        if self.loss not in ("smooth_l1", "kg", "uc"):
            raise ValueError(f"loss must be 'smooth_l1', 'kg' or 'uc', got {self.loss!r}")
        if self.tsud_quantile is not None:
            check_tsud_quantile(self.tsud_quantile)
            if self.loss == "smooth_l1":
                raise ValueError("tsud_quantile needs a sigma head: use loss='kg' or 'uc' (smooth_l1 has none)")
            epochs = self.tsud_finetune_epochs
            if isinstance(epochs, bool) or not isinstance(epochs, (int, np.integer)) or epochs < 1:
                raise ValueError(f"tsud_finetune_epochs must be a positive integer, got {epochs!r}")
            if self.tsud_finetune_lr is not None and not float(self.tsud_finetune_lr) > 0:
                raise ValueError(f"tsud_finetune_lr must be > 0 or None, got {self.tsud_finetune_lr}")
        for name in ("epochs", "hidden", "batch_pixels", "pixels_per_image"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

    def _collect(self, backbone, dataset):
        """Features (N, F) and absolute final-head errors (N,) px of sampled valid pixels."""
        feats, errs = [], []
        for i in range(len(dataset)):
            s = dataset[i]
            means, _ = _all_head_means(backbone, s["left"][None], s["right"][None])
            f = self.features(means)[0]
            err = (means[0, -1] - s["disparity"]).abs()
            idx = torch.nonzero(s["valid"].flatten()).squeeze(1)
            if len(idx) == 0:
                continue
            rng = np.random.default_rng([int(self.random_state), i])
            pick = torch.from_numpy(rng.choice(len(idx), min(int(self.pixels_per_image), len(idx)), replace=False))
            idx = idx[pick]
            feats.append(f.flatten(1)[:, idx].T)
            errs.append(err.flatten()[idx])
        if not feats:
            raise ValueError("dataset has no valid pixels to train the sigma head on")
        return torch.cat(feats), torch.cat(errs)

    def _fit_head(self, backbone, dataset):
        """Train the sigma MLP on the frozen ``backbone``; returns (mlp, x_scale, loss_curve)."""
        X, e = self._collect(backbone, dataset)
        x_scale = X.std(0).clamp_min(1e-3)
        X = X / x_scale
        gen = torch.Generator().manual_seed(int(self.random_state))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self.random_state))
            mlp = _SigmaMLP(X.shape[1], int(self.hidden))
        opt = torch.optim.Adam(mlp.parameters(), lr=float(self.lr))
        hist_centers = torch.linspace(0, float(torch.quantile(e, 0.99)) + 1e-3, int(self.n_hist_bins))
        bw = float(hist_centers[1] - hist_centers[0]) if len(hist_centers) > 1 else 1.0
        curve = []
        for _ in range(int(self.epochs)):
            perm = torch.randperm(len(e), generator=gen)
            total = 0.0
            for start in range(0, len(e), int(self.batch_pixels)):
                b = perm[start:start + int(self.batch_pixels)]
                log_sigma = mlp(X[b])
                eb = e[b]
                mask = eb <= torch.quantile(eb, float(self.inlier_quantile))
                # Laplace NLL of the fixed prediction: only |e| matters, so pred = e, target = 0
                loss = laplace_nll_loss(eb, log_sigma, torch.zeros_like(eb), mask=mask)
                if self.loss == "uc":
                    h_err = _soft_histogram(eb[mask], hist_centers, bw)
                    h_sig = _soft_histogram(torch.exp(log_sigma[mask]), hist_centers, bw)
                    loss = loss + float(self.uc_weight) * torch.sum(h_err * (torch.log(h_err) - torch.log(h_sig)))
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(b)
            curve.append(total / len(e))
        return mlp.eval(), x_scale, curve

    @staticmethod
    @torch.no_grad()
    def _sigma_map(backbone, mlp, x_scale, left, right):
        """Final-head disparity, sigma (both (H, W) px) and final logits (1, K, H, W) of one pair."""
        lt, rt = to_image_tensor(left, "left"), to_image_tensor(right, "right")
        means, logits = _all_head_means(backbone, lt, rt)
        disp = means[0, -1]
        if mlp is None:
            return disp, None, logits
        x = SEDNetHead.features(means)[0].flatten(1).T / x_scale
        return disp, torch.exp(mlp(x)).reshape(disp.shape), logits

    def fit(self, backbone, dataset, train_dataset=None):
        """Fit the sigma head on ``dataset`` (with TSUD: the three stages of ``tsud_quantile``).

        Parameters
        ----------
        backbone : fitted StereoUncertaintyPipeline
            Never modified.
        dataset : Dataset of stereo samples
            Images the sigma head is fitted on (the distinct training images).
        train_dataset : Dataset or None
            TSUD only: the fine-tune's training set (e.g. the repeated training set; the
            backbone's ``crop_size`` applies); None: ``dataset``.
        """
        self._check_params()
        if len(dataset) == 0:
            raise ValueError("dataset is empty")
        t0 = time.perf_counter()
        self.backbone_, self.mlp_, self.loss_curve_ = backbone, None, []
        self.finetune_seconds_, self.tsud_dropped_ = 0.0, None
        if self.loss == "smooth_l1":
            self.fit_seconds_ = time.perf_counter() - t0
            return self
        mlp, scale, curve = self._fit_head(backbone, dataset)
        if self.tsud_quantile is not None:
            t1 = time.perf_counter()
            ft_data = dataset if train_dataset is None else train_dataset
            weighted = TSUDWeights(ft_data, lambda lt, rt: self._sigma_map(backbone, mlp, scale, lt, rt)[1],
                                   float(self.tsud_quantile))
            tuned = clone(backbone).set_params(epochs=int(self.tsud_finetune_epochs), lr_decay_epochs=(),
                                               tsud_quantile=None, model_uncertainty=None,
                                               random_state=int(self.random_state))
            if self.tsud_finetune_lr is not None:
                tuned.set_params(lr=float(self.tsud_finetune_lr))
            state = {k: v.detach().clone() for k, v in backbone.model_.state_dict().items()}
            tuned.fit(weighted, initial_state_dict=state)
            self.finetune_seconds_ = time.perf_counter() - t1
            self.tsud_dropped_ = float(weighted.dropped_fraction)
            self.backbone_ = tuned
            mlp, scale, curve = self._fit_head(tuned, dataset)
        self.mlp_, self.x_scale_, self.loss_curve_ = mlp, scale, curve
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    @torch.no_grad()
    def predict(self, left, right, *, confidence_level=0.95) -> StereoPrediction:
        """Backbone disparity (px), data = 2 sigma**2 (px**2), Laplace interval; model=None."""
        check_confidence_level(confidence_level, scalar=True)
        disp, sigma, logits = self._sigma_map(self.backbone_, self.mlp_, getattr(self, "x_scale_", None), left, right)
        if sigma is None:
            edges = torch.as_tensor(self.backbone_.bin_edges_, dtype=torch.float32)
            lo, hi = pmf_interval(logits, edges, confidence_level, dim=1)
            return StereoPrediction(disparity=disp.numpy(), data_uncertainty=None, model_uncertainty=None,
                                    lower=lo[0].numpy(), upper=hi[0].numpy(), confidence_level=confidence_level)
        half = -sigma * math.log(1.0 - float(confidence_level))  # Laplace central interval
        return StereoPrediction(disparity=disp.numpy(), data_uncertainty=(2 * sigma**2).numpy(),
                                model_uncertainty=None, lower=(disp - half).numpy(), upper=(disp + half).numpy(),
                                confidence_level=float(confidence_level))

    def evaluate(self, dataset) -> StereoEvaluation:
        """Per-image metrics (:func:`~bayesrisk.stereo.evaluation.evaluate_maps`)."""
        return evaluate_predictor(self.predict, dataset)
