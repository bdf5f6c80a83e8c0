"""StereoUncertaintyPipeline: GwcNet with an ordinal head + NUQ on its embeddings.

For every pixel it returns a disparity (px), its data uncertainty (PMF variance, px**2), its
model uncertainty (NUQ's tau**2, px**2, and the paper's bound U_m = 2 sqrt(2/pi) tau, px) and
their total as a variance, data + tau**2 (px**2). See ALGORITHMS.md sections 2-4.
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
from .training import EpochSeededCrops, TrainConfig, check_ground_truth, train_stereo_model

__all__ = ["StereoUncertaintyPipeline", "StereoPrediction", "PIPELINE_KIND"]

PIPELINE_KIND = "stereo-pipeline"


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
        Model-uncertainty estimator (cloned in fit). None: ``NUQKernelRegressor()`` with
        ``bandwidth="scott"``. A ``GridSearchCV(NUQKernelRegressor(), {"bandwidth": [...]},
        scoring=make_ause_scorer(kind="model"))`` selects the bandwidth on the training
        embeddings; its ``best_estimator_`` becomes ``nuq_``.
    nuq_pixels_per_image : int
        Valid 1/4-grid cells sampled per training image for NUQ.
    nuq_max_pixels : int
        Upper bound on NUQ's training set (uniform subsample beyond it).
    max_forward_pixels : int or None
        Images with more padded pixels are processed in horizontal strips (bounded memory).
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
        max_forward_pixels=None,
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
        self.max_forward_pixels = max_forward_pixels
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
            return NUQKernelRegressor(bandwidth="scott")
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

    def fit(self, dataset, *, nuq_dataset=None, checkpoint_path=None, resume=False, initial_state_dict=None):
        """Train the OR network on ``dataset`` and fit NUQ on its embeddings.

        Parameters
        ----------
        dataset : torch Dataset of stereo samples (left, right, disparity, valid).
        nuq_dataset : Dataset or None
            Samples whose embeddings train NUQ (default: ``dataset``). Pass the distinct
            training images when ``dataset`` repeats samples, since duplicates inflate the
            kernel mass and shrink the model uncertainty.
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
        check_ground_truth(first["disparity"], first["valid"], float(self.max_disp),
                           name=f"sample {first.get('name', 0)!r}")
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
            extra_state={"model_config": config.to_dict()},
        )
        self.train_seconds_ = time.perf_counter() - t0
        self.model_ = model.to("cpu").eval()
        self.model_config_ = config
        self.bin_edges_ = np.asarray(edges, dtype=np.float64)
        t1 = time.perf_counter()
        self.nuq_ = self.nuq_train_embeddings_ = self.nuq_train_targets_ = self.nuq_search_ = None
        if self.model_uncertainty == "nuq":
            self.nuq_train_embeddings_, self.nuq_train_targets_ = self.extract_embeddings(
                dataset if nuq_dataset is None else nuq_dataset)
            self._fit_nuq()
        self.nuq_seconds_ = time.perf_counter() - t1
        return self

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
            disp = F.pad(disp * valid, (0, pw, 0, ph))[None, None]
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
    def predict(self, left, right, *, confidence_level=0.95, return_pmf=False) -> StereoPrediction:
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
        logits, emb = self._forward(lt, rt)
        mean, data = self._data_maps(logits, centers)
        model = None
        if self.model_uncertainty == "nuq":
            model = self._nuq_maps(emb, (h, w))
        elif self.model_uncertainty == "mc_dropout":
            mean, data, model, logits = self._mc_dropout_maps(lt, rt, centers)
        lo, hi = pmf_interval(logits, edges, confidence_level, dim=1)

        def out(t, dtype=np.float32):
            if t is None:
                return None
            a = t.numpy().astype(dtype, copy=False)
            return a[0] if single else a

        return StereoPrediction(
            disparity=out(mean), data_uncertainty=out(data), model_uncertainty=out(model, np.float64),
            lower=out(lo), upper=out(hi), confidence_level=float(confidence_level),
            pmf=out(torch.softmax(logits, dim=1)) if return_pmf else None,
        )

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
        b, e, gh, gw = emb.shape
        flat = emb.permute(0, 2, 3, 1).reshape(-1, e).numpy()
        # float64: with d-dimensional RBF embeddings tau**2 carries a 2**(-d/2) constant and
        # would underflow float32 (ranking ties at 0) for d >= ~250
        tau2 = np.asarray(self.nuq_.predict_uncertainty(flat).model, dtype=np.float64)
        tau2 = torch.from_numpy(tau2).reshape(b, 1, gh, gw)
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

    def evaluate(self, dataset, *, keep_predictions=False) -> StereoEvaluation:
        """EPE, D1, AUSE (data/model/total), 95CI and mean uncertainties per image and overall."""
        check_is_fitted(self, "model_")
        from tqdm.auto import tqdm

        evaluation = StereoEvaluation()
        for i in tqdm(range(len(dataset)), desc="evaluate", disable=not self.verbose, leave=False):
            sample = dataset[i]
            if "disparity" not in sample:
                raise ValueError(f"sample {i} has no ground truth; evaluate needs 'disparity' and 'valid'")
            t0 = time.perf_counter()
            pred = self.predict(sample["left"], sample["right"])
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
        }
        if self.nuq_ is not None:
            payload.update({
                "nuq_class": type(self.nuq_).__name__,
                "nuq_params": nuq_json,
                "nuq_X": torch.from_numpy(np.ascontiguousarray(self.nuq_train_embeddings_)),
                "nuq_y": torch.from_numpy(np.ascontiguousarray(self.nuq_train_targets_)),
            })
        return save_checked(payload, path, kind=PIPELINE_KIND, overwrite=overwrite)

    @classmethod
    def load(cls, path, *, device=None) -> "StereoUncertaintyPipeline":
        """Load a pipeline written by :meth:`save` (``torch.load(weights_only=True)`` only)."""
        payload = load_checked(path, kind=PIPELINE_KIND)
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
        model.load_state_dict(payload["state_dict"])
        pipe.model_ = model.eval()
        pipe.model_config_ = config
        pipe.bin_edges_ = payload["bin_edges"].numpy().astype(np.float64)
        # files written before n_bins/bin_spacing existed have neither (defaults: K = max_disp, uniform)
        expected = config.bin_edges()
        if pipe.bin_edges_.shape != expected.shape or not np.allclose(pipe.bin_edges_, expected, rtol=1e-9, atol=1e-9):
            raise ValueError(f"{path}: the stored bin edges do not match the model configuration "
                             f"(n_bins={config.n_bins}, bin_spacing={config.bin_spacing!r})")
        pipe.nuq_ = pipe.nuq_train_embeddings_ = pipe.nuq_train_targets_ = pipe.nuq_search_ = None
        if nuq is not None:
            pipe.nuq_train_embeddings_ = payload["nuq_X"].numpy()
            pipe.nuq_train_targets_ = payload["nuq_y"].numpy()
            with warnings.catch_warnings():
                # the truncation diagnostic was reported when the pipeline was fitted; a
                # load only rebuilds the same index, so it does not repeat the warning
                warnings.simplefilter("ignore", TruncationWarning)
                pipe.nuq_ = clone(nuq).fit(pipe.nuq_train_embeddings_, pipe.nuq_train_targets_)
        pipe.history_ = json.loads(payload["history"])
        pipe.saved_with_version_ = payload.get("_library_version", __version__)
        return pipe
