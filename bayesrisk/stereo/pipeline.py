"""StereoUncertaintyPipeline: GwcNet with an ordinal head + NUQ on its embeddings.

For every pixel it returns a disparity (px), its data uncertainty (PMF variance, px**2), its
model uncertainty (NUQ's tau**2, px**2, and the paper's bound U_m = 2 sqrt(2/pi) tau, px) and
their total as a variance, data + tau**2 (px**2). See docs/algorithms.md sections 2-4.
"""
from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.base import BaseEstimator, clone
from sklearn.utils.validation import check_is_fitted

from .. import __version__
from ..bins import SPACINGS
from ..distribution import pmf_confidence, pmf_entropy, pmf_interval, pmf_moments
from ..nuq import NUQKernelRegressor, TruncationWarning
from ..persistence import load_checked, save_checked
from .evaluation import StereoEvaluation, evaluate_prediction
from .prediction import StereoPrediction, is_grayscale, to_image_tensor
from .models.gwcnet import GwcNet, GwcNetConfig
from .training import (EpochSeededCrops, TrainConfig, check_training_samples, dataset_fingerprint,
                       train_stereo_model)

__all__ = ["StereoUncertaintyPipeline", "StereoPrediction", "PIPELINE_KIND"]

PIPELINE_KIND = "stereo-pipeline"
#: Folder of the shipped pretrained models (``<name>.bayesrisk``; docs/pretrained.md).
PRETRAINED_DIR = Path(__file__).resolve().parent / "data" / "pretrained"
#: Calibration scores kept (as evenly spaced order statistics) by :meth:`StereoUncertaintyPipeline.calibrate`.
_MAX_STORED_SCORES = 100_000
#: The model :meth:`StereoUncertaintyPipeline.pretrained` loads by default.
DEFAULT_PRETRAINED = "real-v1"


def _resize(images: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, 3, H, W) images resized by ``scale`` (antialiased bilinear), at least 16x16."""
    h, w = images.shape[-2:]
    size = (max(16, round(h * scale)), max(16, round(w * scale)))
    return F.interpolate(images, size=size, mode="bilinear", antialias=True, align_corners=False).clamp_(0, 1)


def _resize_map(maps: torch.Tensor, size) -> torch.Tensor:
    """(B, h, w) maps bilinearly resampled to ``size`` (values unchanged: rescale them yourself)."""
    return F.interpolate(maps[:, None].double() if maps.dtype == torch.float64 else maps[:, None].float(),
                         size=tuple(size), mode="bilinear", align_corners=False)[:, 0].to(maps.dtype)


class StereoUncertaintyPipeline(BaseEstimator):
    """Disparity with data and model uncertainty for rectified stereo pairs.

    Trains a GwcNet with an ordinal head by the OR loss (TSUD after ``tsud_start`` of the
    epochs), then fits a :class:`~bayesrisk.nuq.NUQKernelRegressor` on the network's
    embeddings of a budget of valid training pixels on the native 1/4 grid.

    Parameters
    ----------
    preset : {"small", "paper"}
        Backbone size: "small" trains in minutes on a CPU, "paper" is GwcNet-gc for GPUs.
    max_disp : int
        Largest disparity in px; the bins cover [0, max_disp]. By default the ordinal head has
        K = max_disp one-pixel bins (k, k+1], centres k + 0.5.
    n_bins : int or None
        Number of bins K >= 2 (None: K = max_disp). With other bins than the default the
        head samples the interpolated cost volume at the bin centres (docs/stereo_model.md).
    bin_spacing : {"uniform", "log"}
        Bin spacing, as in :func:`bayesrisk.bins.make_bin_edges` ("log": offset 1, narrow bins
        at small disparities). ``bin_edges_`` holds the edges in use. ``head="regression"``
        supports only the default bins.
    model_params : dict or None
        Overrides of :class:`~bayesrisk.stereo.models.gwcnet.GwcNetConfig` fields.
    head : {"ordinal", "regression"}
        "ordinal" trains the PMF with the OR loss (the paper's method); "regression" is the
        GwcNet baseline: soft-argmin trained with smooth-L1 (its softmax still gives a PMF).
    data_uncertainty : {"variance", "entropy", "confidence"}
        Data-uncertainty map from the PMF: variance (px**2, default), entropy (nats) or
        1 - max probability. Only "variance" is in px**2 and makes ``total`` a variance.
    model_uncertainty : {"nuq", "mc_dropout", None}
        "nuq" (kernel regression on embeddings, default), "mc_dropout" (``mc_samples``
        stochastic passes; needs ``model_params={"dropout": p}``: model = variance of the
        passes' means, data = mean of their data maps) or None.
    mc_samples : int
        Passes for MC dropout.
    epochs, batch_size, lr, lr_decay_epochs, optimizer, weight_decay : training settings.
    crop_size : (int, int) or None
        Random training crop (H, W); None trains on whole samples.
    tsud_quantile : float or None
        TSUD keeps the pixels whose data variance is within this batch quantile (None: off).
    tsud_start : float
        Fraction of the epochs trained on all pixels before TSUD starts.
    nuq : NUQKernelRegressor, a search over one, or None
        Model-uncertainty estimator (cloned in fit). None: ``NUQKernelRegressor()`` (its adaptive
        default bandwidth, docs/algorithms.md). A ``GridSearchCV(NUQKernelRegressor(), {"bandwidth": [...]},
        scoring=make_ause_scorer(kind="model"))`` selects the bandwidth on the training
        embeddings; its ``best_estimator_`` becomes ``nuq_``.
    nuq_pixels_per_image : int
        Valid 1/4-grid cells sampled per training image for NUQ.
    nuq_max_pixels : int
        Upper bound on NUQ's training set (uniform subsample beyond it).
    nuq_components : int or None
        Project the embeddings on their first principal components (PCA fitted on NUQ's
        training embeddings) before NUQ, and keep the projected training set in float16: a
        compact model file and a faster neighbour search. None: the raw E-dim embeddings.
    nuq_query_stride : int
        Query NUQ on every ``stride``-th cell of the 1/4 grid in each direction and upsample
        tau**2 bilinearly (1: every cell). tau**2 varies slowly; 2 queries 4x fewer points.
    max_forward_pixels : int or None
        Images with more padded pixels are processed in horizontal strips (bounded memory).
    inference_scale : float in (0, 1] or "auto"
        Predict on the pair resized by this factor, then bring every map back to the input
        size: disparities and interval bounds are divided by the horizontal factor, variances
        by its square, so outputs are always in px (px**2) of the input. Use it when the
        scene's disparities exceed ``max_disp`` or to trade accuracy for speed. "auto" runs a
        coarse pass at half size, estimates the 98th percentile of the disparity and picks the
        largest factor <= 1 that brings it to 80 % of ``max_disp``
        (``prediction.inference_scale`` reports the factor used).
    device : str
        Torch device for training and inference ("cpu", "cuda").
    random_state : int
        Seeds weight init, sample order, crops and pixel sampling.
    verbose : int
        0 silent, 1 progress bars and one line per epoch.

    Examples
    --------
    >>> from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo
    >>> pipe = StereoUncertaintyPipeline(epochs=1, max_disp=32, crop_size=None, verbose=0)
    >>> pipe = pipe.fit(SyntheticStereo(4, height=64, width=96, max_disp=32))  # doctest: +SKIP
    >>> pred = pipe.predict(left_image, right_image)  # doctest: +SKIP
    >>> pred.disparity.shape, pred.total_uncertainty.dtype  # doctest: +SKIP
    """

    def __init__(
        self,
        preset="small",
        max_disp=64,
        n_bins=None,
        bin_spacing="uniform",
        model_params=None,
        head="ordinal",
        data_uncertainty="variance",
        model_uncertainty="nuq",
        mc_samples=8,
        epochs=10,
        batch_size=2,
        crop_size=(128, 160),
        lr=1e-3,
        lr_decay_epochs=(),
        optimizer="adam",
        weight_decay=0.0,
        tsud_quantile=0.95,
        tsud_start=0.5,
        nuq=None,
        nuq_pixels_per_image=2000,
        nuq_max_pixels=200_000,
        nuq_components=None,
        nuq_query_stride=1,
        max_forward_pixels=None,
        inference_scale=1.0,
        device="cpu",
        random_state=0,
        verbose=1,
    ):
        self.preset = preset
        self.max_disp = max_disp
        self.n_bins = n_bins
        self.bin_spacing = bin_spacing
        self.model_params = model_params
        self.head = head
        self.data_uncertainty = data_uncertainty
        self.model_uncertainty = model_uncertainty
        self.mc_samples = mc_samples
        self.epochs = epochs
        self.batch_size = batch_size
        self.crop_size = crop_size
        self.lr = lr
        self.lr_decay_epochs = lr_decay_epochs
        self.optimizer = optimizer
        self.weight_decay = weight_decay
        self.tsud_quantile = tsud_quantile
        self.tsud_start = tsud_start
        self.nuq = nuq
        self.nuq_pixels_per_image = nuq_pixels_per_image
        self.nuq_max_pixels = nuq_max_pixels
        self.nuq_components = nuq_components
        self.nuq_query_stride = nuq_query_stride
        self.max_forward_pixels = max_forward_pixels
        self.inference_scale = inference_scale
        self.device = device
        self.random_state = random_state
        self.verbose = verbose

    # ------------------------------------------------------------------ configuration
    def _model_config(self) -> GwcNetConfig:
        if int(self.max_disp) < 16 or int(self.max_disp) % 16:
            raise ValueError(f"max_disp must be a positive multiple of 16 (the hourglasses halve D/4 twice), got {self.max_disp}")
        if self.head not in ("ordinal", "regression"):
            raise ValueError(f"head must be 'ordinal' or 'regression', got {self.head!r}")
        n_bins = self.n_bins
        if n_bins is not None:
            if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 2:
                raise ValueError(f"n_bins must be None (K = max_disp) or an integer >= 2, got {n_bins!r}")
            n_bins = int(n_bins)
        if self.bin_spacing not in SPACINGS:
            raise ValueError(f"bin_spacing must be one of {SPACINGS}, got {self.bin_spacing!r}")
        if self.head == "regression" and not (self.bin_spacing == "uniform" and n_bins in (None, int(self.max_disp))):
            raise ValueError(f"head='regression' (soft-argmin, smooth-L1) supports only the default bins: "
                             f"n_bins=None (or max_disp) and bin_spacing='uniform', got n_bins={self.n_bins!r}, "
                             f"bin_spacing={self.bin_spacing!r}")
        overrides = dict(self.model_params or {})
        for key in ("max_disp", "head", "n_bins", "bin_spacing"):
            if key in overrides:
                raise ValueError(f"set {key!r} as a pipeline parameter, not in model_params")
        return GwcNetConfig.preset(self.preset, max_disp=int(self.max_disp), head=self.head, n_bins=n_bins,
                                   bin_spacing=self.bin_spacing, **overrides)

    def _train_config(self) -> TrainConfig:
        return TrainConfig(
            epochs=int(self.epochs),
            batch_size=int(self.batch_size),
            lr=float(self.lr),
            weight_decay=float(self.weight_decay),
            optimizer=self.optimizer,
            lr_decay_epochs=tuple(self.lr_decay_epochs or ()),
            tsud_quantile=self.tsud_quantile,
            tsud_start=float(self.tsud_start),
            seed=int(self.random_state),
            device=self.device,
        )

    def _make_nuq(self):
        if self.nuq is None:
            return NUQKernelRegressor()
        inner = getattr(self.nuq, "estimator", self.nuq)  # a GridSearchCV over a NUQ estimator
        if not hasattr(inner, "predict_uncertainty"):
            raise TypeError("nuq must be an estimator with fit and predict_uncertainty (e.g. NUQKernelRegressor), "
                            "or a GridSearchCV/RandomizedSearchCV over one")
        return clone(self.nuq)

    # ------------------------------------------------------------------ fitting
    def _check_strategies(self, config):
        if self.data_uncertainty not in ("variance", "entropy", "confidence"):
            raise ValueError(f"data_uncertainty must be 'variance', 'entropy' or 'confidence', got {self.data_uncertainty!r}")
        if self.model_uncertainty not in ("nuq", "mc_dropout", None):
            raise ValueError(f"model_uncertainty must be 'nuq', 'mc_dropout' or None, got {self.model_uncertainty!r}")
        if self.model_uncertainty == "mc_dropout":
            if not config.dropout > 0:
                raise ValueError("model_uncertainty='mc_dropout' needs dropout: pass model_params={'dropout': 0.2}")
            if int(self.mc_samples) < 2:
                raise ValueError(f"mc_samples must be >= 2, got {self.mc_samples}")

    def fit(self, dataset, *, nuq_dataset=None, calibration_dataset=None, checkpoint_path=None, resume=False,
            initial_state_dict=None):
        """Train the OR network on ``dataset`` and fit NUQ on its embeddings.

        Parameters
        ----------
        dataset : torch Dataset of stereo samples (left, right, disparity, valid).
        nuq_dataset : Dataset or None
            Samples whose embeddings train NUQ (default: ``dataset``). Pass the distinct
            training images when ``dataset`` repeats samples, since duplicates inflate the
            kernel mass and shrink the model uncertainty.
        calibration_dataset : Dataset or None
            Held-out training scenes (not in ``dataset``, never the evaluation scenes) on which
            :meth:`calibrate` fits the risk scales and the conformal interval. None: uncalibrated.
        checkpoint_path : path or None
            Training checkpoint written atomically after every epoch.
        resume : bool
            Continue the run stored at ``checkpoint_path``.
        initial_state_dict : dict or None
            Start from these weights instead of a random init (fine-tuning, bootstrap members).
        """
        if len(dataset) == 0:
            raise ValueError("dataset is empty")
        first = dataset[0]
        for key in ("left", "right", "disparity", "valid"):
            if key not in first:
                raise ValueError(f"training samples need a {key!r} entry (stereo sample contract); got {sorted(first)}")
        for name in ("nuq_pixels_per_image", "nuq_max_pixels"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.crop_size is not None:
            crop = tuple(self.crop_size)
            if len(crop) != 2 or any(int(c) < 16 or int(c) % 16 for c in crop):
                raise ValueError(f"crop_size must be two positive multiples of 16 (H, W), got {self.crop_size!r}")
        config = self._model_config()
        self._check_strategies(config)
        train_cfg = self._train_config()
        check_training_samples(dataset, nuq_dataset, float(self.max_disp))
        torch.manual_seed(int(self.random_state))
        model = GwcNet(config)
        if initial_state_dict is not None:
            model.load_state_dict(initial_state_dict)
        edges = config.bin_edges()  # default: make_bin_edges(max_disp, 0, max_disp), one-pixel bins
        train_set = dataset if self.crop_size is None else EpochSeededCrops(dataset, self.crop_size, int(self.random_state))
        t0 = time.perf_counter()
        self.history_ = train_stereo_model(
            model,
            train_set,
            torch.as_tensor(edges, dtype=torch.float32),
            train_cfg,
            head=config.head,
            checkpoint_path=checkpoint_path,
            resume=resume,
            verbose=self.verbose,
            extra_state={"model_config": config.to_dict(), "dataset": dataset_fingerprint(dataset),
                         "crop_size": None if self.crop_size is None else [int(c) for c in self.crop_size]},
        )
        self.train_seconds_ = time.perf_counter() - t0
        names = getattr(dataset, "names", None)
        self.train_data_ = {"dataset": type(dataset).__name__,
                            "names": [str(n) for n in names] if isinstance(names, (list, tuple)) else None}
        self.model_ = model.to("cpu").eval()
        self.model_config_ = config
        self.bin_edges_ = np.asarray(edges, dtype=np.float64)
        t1 = time.perf_counter()
        self.fit_uncertainty(dataset if nuq_dataset is None else nuq_dataset)
        self.nuq_seconds_ = time.perf_counter() - t1
        if calibration_dataset is not None:
            self.calibrate(calibration_dataset)
        return self

    def fit_uncertainty(self, nuq_dataset):
        """Fit the model-uncertainty stage (NUQ on embeddings of ``nuq_dataset``) on the trained
        network; the network is not changed. Returns self."""
        check_is_fitted(self, "model_")
        self.nuq_ = self.nuq_train_embeddings_ = self.nuq_train_targets_ = self.nuq_search_ = None
        self.embedding_projection_ = self.calibration_ = None
        if self.model_uncertainty == "nuq":
            X, self.nuq_train_targets_ = self.extract_embeddings(nuq_dataset)
            if self.nuq_components is not None:
                X = self._fit_projection(X)
            self.nuq_train_embeddings_ = X
            self._fit_nuq()
        return self

    def _fit_projection(self, X):
        """Fit the PCA of ``nuq_components`` on X; returns X projected and rounded to float16."""
        from sklearn.decomposition import PCA

        n = self.nuq_components
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= X.shape[1]:
            raise ValueError(f"nuq_components must be None or an integer in [1, {X.shape[1]}] (the "
                             f"embedding dimension), got {n!r}")
        pca = PCA(n_components=int(n), random_state=int(self.random_state)).fit(X)
        self.embedding_projection_ = {"mean": pca.mean_.astype(np.float32),
                                      "components": pca.components_.astype(np.float32)}
        return self._project(X)

    def _project(self, X):
        """Embeddings (n, E) -> NUQ features: PCA-projected and float16-rounded when configured."""
        proj = getattr(self, "embedding_projection_", None)
        if proj is None:
            return X
        # torch, not numpy: numpy's BLAS threads spin after the call and slow the NUQ search
        X = np.asarray(X, np.float32)
        Xt = torch.from_numpy(X) if X.flags.writeable else torch.tensor(X)
        Z = (Xt - torch.from_numpy(proj["mean"])) @ torch.from_numpy(proj["components"]).T
        return Z.numpy().astype(np.float16).astype(np.float32)

    @classmethod
    def from_checkpoint(cls, path, **params) -> "StereoUncertaintyPipeline":
        """A pipeline around the network of a training checkpoint (:func:`train_stereo_model`).

        ``params`` are pipeline parameters (the network configuration comes from the
        checkpoint). Call :meth:`fit_uncertainty` next to fit NUQ.
        """
        from .training import CHECKPOINT_KIND

        state = load_checked(path, kind=CHECKPOINT_KIND)
        extra = state.get("extra") or {}
        if "model_config" not in extra:
            raise ValueError(f"{path}: the checkpoint does not record its model configuration")
        config = GwcNetConfig.from_dict(extra["model_config"])
        pipe = cls(**{"max_disp": config.max_disp, "head": config.head, **params})
        model = GwcNet(config)
        model.load_state_dict(state["model"])
        pipe.model_ = model.eval()
        pipe.model_config_ = config
        pipe.bin_edges_ = np.asarray(config.bin_edges(), dtype=np.float64)
        pipe.history_ = list(state["history"])
        pipe.nuq_ = pipe.nuq_train_embeddings_ = pipe.nuq_train_targets_ = pipe.nuq_search_ = None
        pipe.embedding_projection_ = pipe.calibration_ = pipe.training_info_ = None
        return pipe

    def refit_nuq(self, nuq=None):
        """Refit the model-uncertainty estimator on the stored training embeddings.

        The network is kept; only ``nuq_`` (and ``nuq`` / ``nuq_search_``) change, e.g. to try
        another kernel, bandwidth or neighbour backend without retraining. ``nuq``: a
        :class:`~bayesrisk.nuq.NUQKernelRegressor` or a search over one (cloned), None = the
        current ``nuq`` parameter. Returns self.
        """
        check_is_fitted(self, "model_")
        if self.nuq_train_embeddings_ is None:
            raise ValueError("refit_nuq needs a pipeline fitted with model_uncertainty='nuq' (no stored embeddings)")
        if nuq is not None:
            self.set_params(nuq=nuq)
        t0 = time.perf_counter()
        self._fit_nuq()
        self.nuq_seconds_ = time.perf_counter() - t0
        self.calibration_ = None  # its scales were fitted to the previous tau**2: calibrate again
        return self

    def _fit_nuq(self):
        """Fit ``nuq_`` on the stored embeddings; a hyper-parameter search is replaced by its
        refitted best estimator (kept as ``nuq_search_``)."""
        fitted = self._make_nuq().fit(self.nuq_train_embeddings_, self.nuq_train_targets_)
        self.nuq_ = getattr(fitted, "best_estimator_", fitted)
        self.nuq_search_ = fitted if fitted is not self.nuq_ else None

    @torch.no_grad()
    def extract_embeddings(self, dataset, *, pixels_per_image=None):
        """Embeddings and target disparities of valid 1/4-grid cells of ``dataset``.

        A cell's target is the mean ground truth of its valid full-resolution pixels; cells
        with under half of their 16 pixels valid are skipped. ``pixels_per_image`` cells
        (default ``nuq_pixels_per_image``) are drawn per image, seeded by ``random_state``
        and the image index; the total is capped at ``nuq_max_pixels``.

        Returns
        -------
        embeddings : ndarray (n, E) float32
        targets : ndarray (n,) float32, px
        """
        budget = int(self.nuq_pixels_per_image if pixels_per_image is None else pixels_per_image)
        if budget < 1:
            raise ValueError(f"nuq_pixels_per_image must be >= 1, got {budget}")
        feats, ys = [], []
        from tqdm.auto import tqdm

        for i in tqdm(range(len(dataset)), desc="NUQ embeddings", disable=not self.verbose, leave=False):
            sample = dataset[i]
            left = sample["left"].unsqueeze(0)
            right = sample["right"].unsqueeze(0)
            _, emb = self._forward(left, right)  # (1, E, ceil(H/4), ceil(W/4))
            disp = sample["disparity"].float()
            valid = sample["valid"].float()
            h, w = disp.shape
            ph, pw = (-h) % 4, (-w) % 4
            disp = F.pad(torch.where(valid > 0, disp, 0.0), (0, pw, 0, ph))[None, None]  # NaN * 0 is NaN
            valid = F.pad(valid, (0, pw, 0, ph))[None, None]
            frac = F.avg_pool2d(valid, 4)[0, 0]
            mean = (F.avg_pool2d(disp, 4)[0, 0] / frac.clamp_min(1e-6))
            emb = emb[0, :, : frac.shape[0], : frac.shape[1]]
            cells = torch.nonzero(frac >= 0.5, as_tuple=False)
            if len(cells) == 0:
                continue
            rng = np.random.default_rng([int(self.random_state), i])
            pick = rng.choice(len(cells), size=min(budget, len(cells)), replace=False)
            cells = cells[torch.from_numpy(np.sort(pick))]
            feats.append(emb[:, cells[:, 0], cells[:, 1]].T.numpy().astype(np.float32))
            ys.append(mean[cells[:, 0], cells[:, 1]].numpy().astype(np.float32))
        if not feats:
            raise ValueError("no valid ground-truth pixels in the dataset: cannot fit the model-uncertainty estimator")
        X = np.concatenate(feats)
        y = np.concatenate(ys)
        if len(X) > int(self.nuq_max_pixels):
            keep = np.random.default_rng([int(self.random_state), 1 << 20]).choice(len(X), int(self.nuq_max_pixels), replace=False)
            keep.sort()
            X, y = X[keep], y[keep]
        return X, y

    # ------------------------------------------------------------------ inference
    def _forward(self, left: torch.Tensor, right: torch.Tensor):
        """Final-head logits (B, K, H, W), K = len(bin_edges_) - 1, and embeddings
        (B, E, ceil(H/4), ceil(W/4)) on CPU.

        The pair is padded at the bottom and on the right (replicated edge) to the network's
        size multiple, so image pixel (y, x) lies in embedding cell (y // 4, x // 4).
        """
        model = self.model_
        model.to(torch.device(self.device)).eval()
        mult = int(model.size_multiple)
        h, w = left.shape[-2:]
        pad = (0, (-w) % mult, 0, (-h) % mult)
        lp = F.pad(left, pad, mode="replicate")
        rp = F.pad(right, pad, mode="replicate")
        hp, wp = lp.shape[-2:]
        limit = self.max_forward_pixels
        if limit is None or hp * wp <= int(limit):
            logits, emb = self._run_model(lp, rp)
        else:
            logits, emb = self._forward_strips(lp, rp, int(limit))
        return logits[:, :, :h, :w], emb[:, :, : (h + 3) // 4, : (w + 3) // 4]

    def _run_model(self, left, right):
        device = torch.device(self.device)
        out = self.model_(left.to(device), right.to(device))
        return out["logits"][-1].cpu(), out["embedding"].cpu()

    def _forward_strips(self, lp, rp, limit):
        """Run the network on overlapping horizontal strips of a padded pair (bounded memory)."""
        mult = int(self.model_.size_multiple)
        hp, wp = lp.shape[-2:]
        overlap = 2 * mult
        rows = (limit // wp) // mult * mult
        if rows < 4 * mult:
            raise ValueError(
                f"max_forward_pixels={limit} is too small for images {wp} px wide: "
                f"need at least {4 * mult * wp}"
            )
        if rows >= hp:
            return self._run_model(lp, rp)
        logits_parts, emb_parts = [], []
        covered, top = 0, 0
        while covered < hp:
            top = min(top, hp - rows)
            logits, emb = self._run_model(lp[..., top : top + rows, :], rp[..., top : top + rows, :])
            end = hp if top + rows >= hp else top + rows - overlap
            logits_parts.append(logits[:, :, covered - top : end - top])
            emb_parts.append(emb[:, :, (covered - top) // 4 : (end - top) // 4])
            covered, top = end, end - overlap
        return torch.cat(logits_parts, dim=2), torch.cat(emb_parts, dim=2)

    @torch.no_grad()
    def predict(self, left, right, *, confidence_level=0.95, return_pmf=False, calibrated=True) -> StereoPrediction:
        """Disparity and uncertainty maps for one pair or a batch.

        Parameters
        ----------
        left, right : ndarray (H, W[, 3]) uint8 or float in [0, 1], or tensor (3, H, W) / (B, 3, H, W)
            Rectified pair, same shape; grayscale is expanded to three channels.
        confidence_level : float in (0, 1)
            Level of the ``lower``/``upper`` interval.
        return_pmf : bool
            Also return the (K, H, W) probabilities over the bins ``bin_edges_`` (memory: 4*K
            bytes per pixel).
        calibrated : bool
            With a calibrated pipeline (:meth:`calibrate`), return the calibrated parts
            ``a U_d`` and ``b tau**2`` and the conformal interval ``mean -/+ q sqrt(total)``;
            False gives the raw PMF variance, tau**2 and the PMF's central interval.
        """
        check_is_fitted(self, "model_")
        if not 0 < confidence_level < 1:
            raise ValueError(f"confidence_level must be in (0, 1), got {confidence_level}")
        single = not (torch.is_tensor(left) and left.ndim == 4)
        if is_grayscale(left) != is_grayscale(right):
            warnings.warn(f"{'left' if is_grayscale(left) else 'right'} image is grayscale and the other is colour; "
                          "the grayscale one is expanded to three channels", UserWarning, stacklevel=2)
        lt, rt = to_image_tensor(left, "left"), to_image_tensor(right, "right")
        if lt.shape != rt.shape:
            raise ValueError(f"left and right images differ in shape: {tuple(lt.shape)} vs {tuple(rt.shape)}")
        h, w = lt.shape[-2:]
        if min(h, w) < 16:
            raise ValueError(f"images must be at least 16x16 px, got {h}x{w}")
        edges = torch.as_tensor(self.bin_edges_, dtype=torch.float32)
        centers = 0.5 * (edges[1:] + edges[:-1])
        scale = self._resolve_scale(lt, rt, centers)
        if scale != 1.0 and return_pmf:
            raise ValueError("return_pmf=True needs inference_scale=1 (the PMF lives on the bins of the "
                             f"resized pair); this prediction used inference_scale={scale:.3g}")
        if scale != 1.0:
            lt, rt = _resize(lt, scale), _resize(rt, scale)
        logits, emb = self._forward(lt, rt)
        mean, data = self._data_maps(logits, centers)
        model = None
        if self.model_uncertainty == "nuq":
            if self.nuq_ is None:
                raise ValueError("the model-uncertainty stage is not fitted: call fit_uncertainty(dataset) first "
                                 "(or set model_uncertainty=None for disparity and data uncertainty only)")
            model = self._nuq_maps(emb, tuple(lt.shape[-2:]))
        elif self.model_uncertainty == "mc_dropout":
            mean, data, model, logits = self._mc_dropout_maps(lt, rt, centers)
        calibration = getattr(self, "calibration_", None) if calibrated else None
        # a calibrated pipeline returns the conformal interval below: the PMF's is not needed
        bounds = [] if calibration is not None else list(pmf_interval(logits, edges, confidence_level, dim=1))
        if scale != 1.0:
            factor = w / lt.shape[-1]  # px of the input per px of the resized pair, horizontally
            mean, *bounds = (_resize_map(t, (h, w)) * factor for t in (mean, *bounds))
            data = _resize_map(data, (h, w)) * (factor ** 2 if self.data_uncertainty == "variance" else 1.0)
            model = None if model is None else _resize_map(model, (h, w)) * factor ** 2
        if calibration is not None:
            data = data * calibration["data_scale"]
            if model is not None:
                model = model * calibration["model_scale"]
            q = self._conformal_quantile(confidence_level)
            half = q * torch.sqrt(data.double() + (0.0 if model is None else model.double())).float()
            bounds = [(mean - half).clamp_min(0), mean + half]
        lo, hi = bounds

        def out(t, dtype=np.float32):
            if t is None:
                return None
            a = t.numpy().astype(dtype, copy=False)
            return a[0] if single else a

        return StereoPrediction(
            disparity=out(mean), data_uncertainty=out(data), model_uncertainty=out(model, np.float64),
            lower=out(lo), upper=out(hi), confidence_level=float(confidence_level),
            pmf=out(torch.softmax(logits, dim=1)) if return_pmf else None, inference_scale=scale,
        )

    def _resolve_scale(self, lt, rt, centers) -> float:
        """The resize factor of this prediction (``inference_scale``; "auto": see the class doc)."""
        s = self.inference_scale
        if isinstance(s, str):
            if s != "auto":
                raise ValueError(f"inference_scale must be a number in (0, 1] or 'auto', got {s!r}")
            h, w = lt.shape[-2:]
            coarse = 0.5
            if min(h, w) * coarse < 32:
                return 1.0
            logits, _ = self._forward(_resize(lt, coarse), _resize(rt, coarse))
            mean, _ = pmf_moments(logits, centers, dim=1)
            p98 = float(torch.quantile(mean.flatten()[:: max(1, mean.numel() // 200_000)], 0.98)) / coarse
            s = min(1.0, 0.8 * float(self.max_disp) / max(p98, 1e-6))
            s = max(s, 32.0 / min(h, w), 0.2)
            return 1.0 if s >= 0.9 else float(s)
        if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)) or not 0 < s <= 1:
            raise ValueError(f"inference_scale must be a number in (0, 1] or 'auto', got {s!r}")
        return float(s)

    def _data_maps(self, logits, centers):
        """PMF mean (px) and the data-uncertainty map chosen by ``data_uncertainty``."""
        mean, var = pmf_moments(logits, centers, dim=1)
        if self.data_uncertainty == "entropy":
            return mean, pmf_entropy(logits, dim=1)
        if self.data_uncertainty == "confidence":
            return mean, 1.0 - pmf_confidence(logits, dim=1)
        return mean, var

    def _nuq_maps(self, emb, size):
        """NUQ model variance tau**2 (px**2) on the 1/4 grid, bilinearly upsampled to ``size``."""
        stride = self.nuq_query_stride
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"nuq_query_stride must be a positive integer, got {stride!r}")
        _, _, gh, gw = emb.shape
        emb = emb[:, :, :: int(stride), :: int(stride)]
        b, e, qh, qw = emb.shape
        flat = self._project(emb.permute(0, 2, 3, 1).reshape(-1, e).numpy())
        tau2 = np.asarray(self.nuq_.predict_uncertainty(flat).model, dtype=np.float64)
        tau2 = torch.from_numpy(tau2).reshape(b, 1, qh, qw)
        if stride > 1:
            tau2 = F.interpolate(tau2, size=(gh, gw), mode="bilinear", align_corners=False)
        tau2 = F.interpolate(tau2, size=(gh * 4, gw * 4), mode="bilinear", align_corners=False)
        return tau2[:, 0, : size[0], : size[1]].clamp_min(0)

    def _mc_dropout_maps(self, left, right, centers):
        """MC dropout: mean of the passes' means, mean of their data maps, variance of their means."""
        means, datas, logit_sum = [], [], None
        gen_state = torch.get_rng_state()
        self.model_.set_mc_dropout(True)
        try:
            for t in range(int(self.mc_samples)):
                torch.manual_seed(int(self.random_state) * 7_919 + t)
                logits, _ = self._forward(left, right)
                m, d = self._data_maps(logits, centers)
                means.append(m)
                datas.append(d)
                logit_sum = torch.softmax(logits, 1) if logit_sum is None else logit_sum + torch.softmax(logits, 1)
        finally:
            self.model_.set_mc_dropout(False)
            torch.set_rng_state(gen_state)
        means = torch.stack(means)
        mixture_log = torch.log((logit_sum / len(datas)).clamp_min(1e-30))
        return means.mean(0), torch.stack(datas).mean(0), means.var(0, unbiased=False), mixture_log

    @torch.no_grad()
    def calibrate(self, dataset, *, pixels_per_image=20_000, test_level=0.05):
        """Calibrate the uncertainty on held-out scenes (never the evaluation scenes).

        On the valid pixels of ``dataset`` (``pixels_per_image`` drawn per image, seeded) the
        raw predictions give errors e, data variances U_d and tau**2. Risk scales a, b >= 0 with
        total = a U_d + b tau**2 are fitted by Gaussian maximum likelihood
        (:func:`bayesrisk.calibration.fit_risk_scales`; b = 0 means the model part carried no
        information there), and the normalised scores |e| / sqrt(total) are kept for the
        split-conformal interval of any level (docs/calibration.md). Needs
        ``data_uncertainty="variance"``. Sets ``calibration_`` and returns self.
        """
        from ..calibration import fit_risk_scales

        check_is_fitted(self, "model_")
        if self.data_uncertainty != "variance":
            raise ValueError("calibrate needs data_uncertainty='variance' (a variance in px**2 to scale), "
                             f"got {self.data_uncertainty!r}")
        if len(dataset) == 0:
            raise ValueError("the calibration dataset is empty")
        errors, parts, names = [], [], []
        for i in range(len(dataset)):
            sample = dataset[i]
            if "disparity" not in sample:
                raise ValueError(f"calibration sample {i} has no ground truth ('disparity', 'valid')")
            pred = self.predict(sample["left"], sample["right"], calibrated=False)
            valid = sample["valid"].numpy()
            idx = np.flatnonzero(valid.ravel())
            if len(idx) == 0:
                continue
            rng = np.random.default_rng([int(self.random_state), 7, i])
            if len(idx) > pixels_per_image:
                idx = np.sort(rng.choice(idx, int(pixels_per_image), replace=False))
            errors.append(pred.disparity.ravel()[idx].astype(np.float64) - sample["disparity"].numpy().ravel()[idx])
            cols = [pred.data_uncertainty.ravel()[idx]]
            if pred.model_uncertainty is not None:
                cols.append(pred.model_uncertainty.ravel()[idx])
            parts.append(np.stack(cols, axis=1).astype(np.float64))
            names.append(str(sample.get("name", i)))
        if not errors:
            raise ValueError("no valid ground-truth pixels in the calibration dataset")
        e = np.concatenate(errors)
        Z = np.concatenate(parts)
        scales, info = fit_risk_scales(Z, e ** 2, test_level=test_level)
        total = Z @ scales
        scores = np.sort(np.abs(e) / np.sqrt(np.maximum(total, 1e-12)))
        if len(scores) > _MAX_STORED_SCORES:  # evenly spaced order statistics: the same quantiles, a small file
            scores = scores[np.linspace(0, len(scores) - 1, _MAX_STORED_SCORES).round().astype(np.int64)]
        self.calibration_ = {
            "data_scale": float(scales[0]),
            "model_scale": float(scales[1]) if len(scales) > 1 else 0.0,
            "scores": scores.astype(np.float32),
            "n_pixels": int(len(e)), "scenes": names, "nll": float(info["nll"]),
            "coverage_before": float(np.mean(np.abs(e) <= 1.959964 * np.sqrt(Z.sum(axis=1)))),
        }
        return self

    def _conformal_quantile(self, confidence_level: float) -> float:
        """Split-conformal quantile of the stored calibration scores (inf if too few)."""
        from ..calibration import conformal_rank

        scores = self.calibration_["scores"]
        k = conformal_rank(len(scores), confidence_level)
        return float("inf") if k > len(scores) else float(scores[k - 1])

    def evaluate(self, dataset, *, keep_predictions=False, calibrated=True) -> StereoEvaluation:
        """EPE, D1, AUSE (data/model/total), 95CI and mean uncertainties per image and overall
        (``calibrated``: see :meth:`predict`)."""
        check_is_fitted(self, "model_")
        from tqdm.auto import tqdm

        evaluation = StereoEvaluation()
        for i in tqdm(range(len(dataset)), desc="evaluate", disable=not self.verbose, leave=False):
            sample = dataset[i]
            if "disparity" not in sample:
                raise ValueError(f"sample {i} has no ground truth; evaluate needs 'disparity' and 'valid'")
            t0 = time.perf_counter()
            pred = self.predict(sample["left"], sample["right"], calibrated=calibrated)
            seconds = time.perf_counter() - t0
            evaluation.add(
                evaluate_prediction(pred, sample["disparity"].numpy(), sample["valid"].numpy(),
                                    name=sample.get("name", str(i)), seconds=seconds),
                pred if keep_predictions else None,
            )
        return evaluation

    # ------------------------------------------------------------------ persistence
    def save(self, path, *, overwrite=False) -> Path:
        """Write configuration, weights and the fitted NUQ to one checked file (atomic)."""
        check_is_fitted(self, "model_")
        params = self.get_params(deep=False)
        params.pop("nuq")
        nuq_params = self.nuq_.get_params(deep=False) if self.nuq_ is not None else {}
        for name, value in list(nuq_params.items()):
            if isinstance(value, np.ndarray):
                nuq_params[name] = value.tolist()
        try:
            params_json = json.dumps(params)
            nuq_json = json.dumps(nuq_params)
        except TypeError as exc:
            raise TypeError(
                f"cannot save: a parameter is not a plain value ({exc}); callables and custom "
                "neighbour objects cannot be stored without pickle"
            ) from exc
        payload = {
            "pipeline_params": params_json,
            "model_config": json.dumps(self.model_config_.to_dict()),
            "state_dict": {k: v.detach().cpu() for k, v in self.model_.state_dict().items()},
            "bin_edges": torch.from_numpy(self.bin_edges_),
            "history": json.dumps(self.history_),
            "train_data": json.dumps(getattr(self, "train_data_", None)),
        }
        if self.nuq_ is not None:
            projection = getattr(self, "embedding_projection_", None)
            X = np.ascontiguousarray(self.nuq_train_embeddings_)
            payload.update({
                "nuq_class": type(self.nuq_).__name__,
                "nuq_params": nuq_json,
                # projected embeddings are float16-exact by construction: stored losslessly in half
                "nuq_X": torch.from_numpy(X.astype(np.float16) if projection is not None else X),
                "nuq_y": torch.from_numpy(np.ascontiguousarray(self.nuq_train_targets_)),
            })
            if projection is not None:
                payload["embedding_projection"] = {k: torch.from_numpy(v) for k, v in projection.items()}
        calibration = getattr(self, "calibration_", None)
        if calibration is not None:
            payload["calibration"] = json.dumps({k: v for k, v in calibration.items() if k != "scores"})
            payload["calibration_scores"] = torch.from_numpy(calibration["scores"])
        if getattr(self, "training_info_", None) is not None:
            payload["training_info"] = json.dumps(self.training_info_)
        return save_checked(payload, path, kind=PIPELINE_KIND, overwrite=overwrite)

    @classmethod
    def pretrained(cls, name=DEFAULT_PRETRAINED, *, device=None) -> "StereoUncertaintyPipeline":
        """The model shipped with the package (trained on real + synthetic scenes, NUQ fitted,
        uncertainty calibrated; recipe and data in docs/pretrained.md and in ``training_info_``)."""
        path = PRETRAINED_DIR / f"{name}.bayesrisk"
        if not path.is_file():
            available = sorted(p.stem for p in PRETRAINED_DIR.glob("*.bayesrisk")) if PRETRAINED_DIR.is_dir() else []
            raise FileNotFoundError(f"no pretrained model {name!r} in {PRETRAINED_DIR} (available: {available or 'none'})")
        return cls.load(path, device=device)

    @classmethod
    def load(cls, path, *, device=None) -> "StereoUncertaintyPipeline":
        """Load a pipeline written by :meth:`save` (``torch.load(weights_only=True)`` only)."""
        payload = load_checked(path, kind=PIPELINE_KIND)
        _check_payload(payload, path, cls)
        if payload.get("nuq_class", "NUQKernelRegressor") != "NUQKernelRegressor":
            raise ValueError(f"{path}: unsupported model-uncertainty estimator {payload['nuq_class']!r}")
        params = json.loads(payload["pipeline_params"])
        if device is not None:
            params["device"] = device
        for key in ("crop_size", "lr_decay_epochs"):
            if isinstance(params.get(key), list):
                params[key] = tuple(params[key])
        nuq = NUQKernelRegressor(**json.loads(payload["nuq_params"])) if "nuq_params" in payload else None
        pipe = cls(**params, nuq=nuq)
        config = GwcNetConfig.from_dict(json.loads(payload["model_config"]))
        model = GwcNet(config)
        try:
            model.load_state_dict(payload["state_dict"])
        except RuntimeError as exc:  # missing/unexpected keys, size mismatch
            raise ValueError(f"{path}: the stored weights do not fit the stored model configuration: "
                             f"{str(exc).splitlines()[0]} ...") from None
        pipe.model_ = model.eval()
        pipe.model_config_ = config
        pipe.bin_edges_ = payload["bin_edges"].numpy().astype(np.float64)
        # files written before n_bins/bin_spacing existed have neither (defaults: K = max_disp, uniform)
        expected = config.bin_edges()
        if pipe.bin_edges_.shape != expected.shape or not np.allclose(pipe.bin_edges_, expected, rtol=1e-9, atol=1e-9):
            raise ValueError(f"{path}: the stored bin edges do not match the model configuration "
                             f"(n_bins={config.n_bins}, bin_spacing={config.bin_spacing!r})")
        pipe.nuq_ = pipe.nuq_train_embeddings_ = pipe.nuq_train_targets_ = pipe.nuq_search_ = None
        pipe.embedding_projection_ = None
        if "embedding_projection" in payload:
            pipe.embedding_projection_ = {k: v.numpy().astype(np.float32) for k, v in payload["embedding_projection"].items()}
        if nuq is not None:
            pipe.nuq_train_embeddings_ = payload["nuq_X"].numpy().astype(np.float32)
            pipe.nuq_train_targets_ = payload["nuq_y"].numpy()
            with warnings.catch_warnings():
                # the truncation diagnostic was reported when the pipeline was fitted; a
                # load only rebuilds the same index, so it does not repeat the warning
                warnings.simplefilter("ignore", TruncationWarning)
                pipe.nuq_ = clone(nuq).fit(pipe.nuq_train_embeddings_, pipe.nuq_train_targets_)
        pipe.history_ = json.loads(payload["history"])
        pipe.calibration_ = None
        if "calibration" in payload:
            pipe.calibration_ = dict(json.loads(payload["calibration"]),
                                     scores=payload["calibration_scores"].numpy().astype(np.float32))
        pipe.training_info_ = json.loads(payload["training_info"]) if "training_info" in payload else None
        pipe.train_data_ = json.loads(payload.get("train_data", "null"))  # None in files before 0.1.1
        pipe.saved_with_version_ = payload.get("_library_version", __version__)
        return pipe


def _check_payload(payload: dict, path, cls) -> None:
    """Validate the schema of a stereo-pipeline payload, naming the file and the bad entry.

    A file with a valid checksum can still hold a payload another program wrote: every entry
    :meth:`StereoUncertaintyPipeline.load` reads is checked for presence and type, and the
    JSON ones are decoded and checked (parameters known to the class, model configuration
    accepted by :class:`GwcNetConfig`) before anything is built.
    """
    def bad(key, what):
        return ValueError(f"{path}: malformed stereo-pipeline file: {key!r} {what}")

    def json_entry(key, kind, required=True):
        if key not in payload:
            if required:
                raise bad(key, "is missing")
            return None
        if not isinstance(payload[key], str):
            raise bad(key, f"must be a JSON string, got {type(payload[key]).__name__}")
        try:
            value = json.loads(payload[key])
        except json.JSONDecodeError as exc:
            raise bad(key, f"is not valid JSON ({exc})") from None
        if not isinstance(value, kind):
            expected = {dict: "object", list: "list"}.get(kind, "object or null")
            raise bad(key, f"must hold a JSON {expected}, got {type(value).__name__}")
        return value

    params = json_entry("pipeline_params", dict)
    unknown = sorted(set(params) - set(cls().get_params(deep=False)))
    if unknown:
        raise bad("pipeline_params", f"has parameters this bayesrisk does not know: {unknown}")
    try:
        GwcNetConfig.from_dict(json_entry("model_config", dict))
    except (TypeError, ValueError) as exc:
        raise bad("model_config", f"is not a valid model configuration ({exc})") from None
    json_entry("history", list)
    if not isinstance(payload.get("state_dict"), dict) or not all(
            isinstance(k, str) and torch.is_tensor(v) for k, v in payload["state_dict"].items()):
        raise bad("state_dict", "must be a dict of named tensors")
    if not torch.is_tensor(payload.get("bin_edges")) or payload["bin_edges"].ndim != 1:
        raise bad("bin_edges", "must be a 1-D tensor")
    if "nuq_params" in payload:
        nuq_params = json_entry("nuq_params", dict)
        unknown = sorted(set(nuq_params) - set(NUQKernelRegressor().get_params(deep=False)))
        if unknown:
            raise bad("nuq_params", f"has parameters this bayesrisk does not know: {unknown}")
        for key in ("nuq_X", "nuq_y"):
            if not torch.is_tensor(payload.get(key)):
                raise bad(key, "must be a tensor")
        if payload["nuq_X"].ndim != 2 or payload["nuq_y"].ndim != 1 or len(payload["nuq_X"]) != len(payload["nuq_y"]):
            raise bad("nuq_X", f"must be (n, E) with nuq_y (n,), got {tuple(payload['nuq_X'].shape)} and "
                               f"{tuple(payload['nuq_y'].shape)}")
    train_data = json_entry("train_data", (dict, type(None)), required=False)
    if train_data is not None and not isinstance(train_data.get("names", []) or [], list):
        raise bad("train_data", "names must be a list")
    json_entry("training_info", (dict, type(None)), required=False)
    calibration = json_entry("calibration", dict, required=False)
    if calibration is not None:
        for key in ("data_scale", "model_scale"):
            if not isinstance(calibration.get(key), (int, float)) or not calibration[key] >= 0:
                raise bad("calibration", f"needs a non-negative number {key!r}")
        if not torch.is_tensor(payload.get("calibration_scores")) or payload["calibration_scores"].ndim != 1:
            raise bad("calibration_scores", "must be a 1-D tensor")
    projection = payload.get("embedding_projection")
    if projection is not None:
        if not isinstance(projection, dict) or not all(torch.is_tensor(projection.get(k)) for k in ("mean", "components")):
            raise bad("embedding_projection", "must hold tensors 'mean' and 'components'")
        if "nuq_X" in payload and projection["components"].shape[0] != payload["nuq_X"].shape[1]:
            raise bad("embedding_projection", f"has {projection['components'].shape[0]} components but nuq_X has "
                                              f"{payload['nuq_X'].shape[1]} columns")
