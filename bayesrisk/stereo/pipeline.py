"""StereoUncertaintyPipeline: GwcNet with an ordinal head + NUQ on its embeddings.

For every pixel it returns a disparity (px), its data uncertainty (PMF variance, px**2), its
model uncertainty (NUQ's tau**2, px**2, and the paper's bound U_m = 2 sqrt(2/pi) tau, px) and
their total as a variance, data + tau**2 (px**2). See docs/algorithms.md sections 2-4.

The class composes one module per step (docs/architecture.md): ``config`` routes the
parameters to ``GwcNetConfig`` / ``TrainConfig``, ``training`` trains the network,
``embeddings`` samples NUQ's training set, ``uncertainty`` holds the data and model strategies,
``inference_scale`` resizes, ``calibration`` fits the risk scales and the conformal interval,
``evaluation`` scores, ``model_file`` saves and loads.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted

from .._validation import (Checked, Constraint, Interval, StrOptions, check_confidence_level, check_device,
                           check_tsud_quantile, validate_params)
from ..bins import SPACINGS
from ..distribution import POINT_ESTIMATES
from ..pmf import pmf_interval
from .calibration import (calibrated_maps, calibration_parts, calibration_pixels, check_calibration_fits,
                          check_score_exponent, fit_calibration)
from .config import PipelineConfig, route_params
from .embeddings import extract_embeddings
from .evaluation import StereoEvaluation, evaluate_prediction, ground_truth
from .inference import run_network
from .left_right import LEFT_RIGHT_WINDOW
from .inference_scale import (check_max_auto_scale, disparity_to_input, maps_to_input, resize_images, resolve_scale,
                              variance_to_input)
from .model_file import (DEFAULT_PRETRAINED, PIPELINE_KIND, PRETRAINED_DIR, load_pipeline,  # noqa: F401
                         pipeline_from_checkpoint, pretrained_path, record_part, save_pipeline, training_record)
from .models.gwcnet import GwcNet
from .prediction import StereoPrediction, image_pair
from .training import EpochSeededCrops, check_training_samples, dataset_fingerprint, train_stereo_model
from .uncertainty import (DATA_UNCERTAINTIES, NUQ_TARGETS, LeftRightMaps, check_nuq_target, fit_nuq, fit_projection,
                          make_data_uncertainty, make_model_uncertainty, make_nuq, project)
from .inference_scale import MAX_SCALE

_POSITIVE_INT = Interval("int", 1, None)
#: the values of ``inference_path``
INFERENCE_PATHS = ("reference", "fast")
_INT_SEQUENCE = Constraint(lambda v: not isinstance(v, (str, bytes)) and np.iterable(v)
                           and all(isinstance(e, (int, np.integer)) and not isinstance(e, bool) for e in v),
                           "a sequence of integers")


__all__ = ["StereoUncertaintyPipeline", "StereoPrediction", "PIPELINE_KIND"]


class StereoUncertaintyPipeline(BaseEstimator):
    """Disparity with data and model uncertainty for rectified stereo pairs.

    Trains a GwcNet with an ordinal head by the OR loss (TSUD after ``tsud_start`` of the
    epochs), then fits a :class:`~bayesrisk.nuq.NUQKernelRegressor` on the network's
    embeddings of a budget of valid training pixels on the native 1/4 grid. The parameters
    are flat (scikit-learn style); :mod:`bayesrisk.stereo.config` routes them to the network
    and training configurations that validate them (:meth:`check_params`).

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
        Overrides of the other :class:`~bayesrisk.stereo.models.gwcnet.GwcNetConfig` fields.
    head : {"ordinal", "regression"}
        "ordinal" trains the PMF with the OR loss (the paper's method); "regression" is the
        GwcNet baseline: soft-argmin trained with smooth-L1 (its softmax still gives a PMF).
    data_uncertainty : {"variance", "entropy", "confidence"}
        Data-uncertainty map from the PMF: variance (px**2, default), entropy (nats) or
        1 - max probability. Only "variance" is in px**2 and makes ``total`` a variance.
    point_estimate : {"mean", "median", "mode"}
        Disparity read from the PMF (:func:`bayesrisk.pmf.pmf_point_estimate`):
        "mean" (the paper's; Bayes estimate under the squared error), "median" (absolute
        error) or "mode": the PMF's mean over the ``mode_radius`` bins on each side of its most
        probable bin (a point on the main mode; on a depth edge the mean lies between the two
        surfaces). The variance data map is then the PMF's expected squared error of that
        point, ``var + (mean - point)**2`` px**2. Recalibrate after changing it.
    mode_radius : int >= 0
        Half-width of the "mode" window, in bins (px with the default bins, at the inference
        scale).
    model_uncertainty : {"nuq", "mc_dropout", None}
        "nuq" (kernel regression on embeddings, default), "mc_dropout" (``mc_samples``
        stochastic passes; needs ``model_params={"dropout": p}``: model = variance of the
        passes' means, data = mean of their data maps) or None.
    mc_samples : int
        Passes for MC dropout.
    left_right : bool
        Also estimate the model part from the network's disagreement with itself on the
        mirrored pair (:mod:`bayesrisk.stereo.left_right`): a second pass, twice the network's
        time. With ``model_uncertainty="nuq"`` the model map is the mean of NUQ's map and the
        left-right one, and ``calibrate`` scales each (recalibrate after changing it); with None
        the left-right map is the model part. Not with "mc_dropout".
    left_right_window : odd int
        Side of the box (px of the network's input) the left-right map is averaged over.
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
        the model map bilinearly (1: every cell). It varies slowly; 2 queries 4x fewer points.
    nuq_target : {"disparity", "residual"}
        What NUQ regresses on the training cells. "disparity" (the paper's NUQ): the ground
        truth; the model map is NUQ's tau**2. "residual": the network's residual (its disparity,
        predicted as :meth:`predict` does, at the inference scale, minus the ground truth);
        the model map is the excess-risk estimate ``b_hat**2`` (px**2), with ``b_hat`` the
        residuals' kernel mean, the network's local bias (docs/algorithms.md).
        "scaled_residual" (the shipped model's): the residuals divided by the square root of
        their cell's data variance, the map ``b_hat**2`` times the cell's data variance (a bias
        measured in units of the PMF's own spread; needs ``data_uncertainty="variance"``).
        Refit the model-uncertainty stage and recalibrate after changing it.
    max_forward_pixels : int or None
        Images with more padded pixels are processed in horizontal strips (bounded memory).
    inference_scale : float in (0, 4] or "auto"
        Predict on the pair resized by this factor, then bring every map back to the input
        size, in px (px**2) of the input (:mod:`bayesrisk.stereo.inference_scale`). Below 1
        when the scene's disparities exceed ``max_disp`` or to trade accuracy for speed; above
        1 for scenes with small disparities (s**2 the time). "auto" picks the factor from a
        coarse pass (``prediction.inference_scale`` reports it).
    max_auto_scale : float in [1, 4]
        The largest factor "auto" may pick (1: it only shrinks). The shipped model uses 2.
    inference_path : {"reference", "fast"}
        How the trained network runs at inference. "reference": the network as trained.
        "fast": a cached inference copy with the batch norms folded into the convolutions, the
        3-D convolutions on oneDNN and the x4 cost upsampling in separable passes
        (:func:`~bayesrisk.stereo.inference.inference_copy`): the same maps up to float rounding
        (disparity within 1e-3 px but where a mode window's argmax flips between near-equal
        bins); the network forward about 20 % faster on a CPU (docs/performance.md).
        Training always uses the network itself.
    device : str
        Torch device for training and inference ("cpu", "cuda").
    random_state : int or None, default=None
        Seeds weight init, sample order, crops, pixel sampling and the MC-dropout passes.
        ``None``: a seed is drawn the first time one is needed after :meth:`fit` starts and
        kept in ``seed_`` (so the stages after fit reuse it; a resumed fit takes the
        checkpoint's); pass an int for a reproducible run (the shipped recipes,
        ``bayesrisk demo`` and ``bayesrisk train`` do).
    verbose : int
        0 silent, 1 progress bars and one line per epoch.

    Attributes
    ----------
    model_, model_config_, bin_edges_ : the network, its GwcNetConfig and its (K + 1,) bin edges, px.
    history_ : list of dict, one per epoch.
    nuq_, nuq_search_, nuq_train_embeddings_, nuq_train_targets_, embedding_projection_ :
        the fitted model-uncertainty stage (None without one).
    calibration_ : dict or None, see :mod:`bayesrisk.stereo.calibration`.
    other_calibrations_ : list of dict or None
        Calibrations of other model-part sets, kept when :meth:`calibrate` fits a new one (e.g.
        one without and one with ``left_right``); :meth:`predict` uses the one fitted for the
        parts its parameters give.
    seed_ : int or None
        With ``random_state=None``: the seed drawn for this fit (None with an int ``random_state``).
    training_data_ : dict or None
        What the network was trained on: ``dataset`` and ``names`` (set by :meth:`fit`; the
        ``bayesrisk evaluate`` overlap check) and, for a recipe-trained model, its provenance
        (recipe, scenes, epochs, commits; :mod:`bayesrisk.stereo.model_file`).
        ``train_data_`` and ``training_info_`` are its two parts.

    Examples
    --------
    >>> from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo
    >>> data = SyntheticStereo(4, height=32, width=64, max_disp=16, seed=0)
    >>> pipe = StereoUncertaintyPipeline(epochs=1, max_disp=16, batch_size=2, crop_size=None,
    ...                                  nuq_pixels_per_image=40, random_state=0, verbose=0)
    >>> pipe = pipe.fit(data)
    >>> pair = data[0]
    >>> pred = pipe.predict(pair["left"], pair["right"])
    >>> pred.disparity.shape, pred.total_uncertainty.dtype
    ((32, 64), dtype('float64'))
    """

    def __init__(
        self,
        preset="small",
        *,
        max_disp=64,
        n_bins=None,
        bin_spacing="uniform",
        model_params=None,
        head="ordinal",
        data_uncertainty="variance",
        point_estimate="mean",
        mode_radius=4,
        model_uncertainty="nuq",
        mc_samples=8,
        left_right=False,
        left_right_window=LEFT_RIGHT_WINDOW,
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
        nuq_target="disparity",
        max_forward_pixels=None,
        inference_scale=1.0,
        max_auto_scale=1.0,
        inference_path="reference",
        device="cpu",
        random_state=None,
        verbose=1,
    ):
        self.preset = preset
        self.max_disp = max_disp
        self.n_bins = n_bins
        self.bin_spacing = bin_spacing
        self.model_params = model_params
        self.head = head
        self.data_uncertainty = data_uncertainty
        self.point_estimate = point_estimate
        self.mode_radius = mode_radius
        self.model_uncertainty = model_uncertainty
        self.mc_samples = mc_samples
        self.left_right = left_right
        self.left_right_window = left_right_window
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
        self.nuq_target = nuq_target
        self.max_forward_pixels = max_forward_pixels
        self.inference_scale = inference_scale
        self.max_auto_scale = max_auto_scale
        self.inference_path = inference_path
        self.device = device
        self.random_state = random_state
        self.verbose = verbose

    train_data_ = record_part(0, "``dataset`` and ``names`` of ``training_data_``.")
    training_info_ = record_part(1, "The provenance part of ``training_data_``.")

    # ------------------------------------------------------------------ configuration
    #: the type and range of every parameter, checked first by :meth:`check_params`; the
    #: destinations of :mod:`bayesrisk.stereo.config` then check how they combine
    _param_constraints = {
        "preset": [StrOptions(("small", "paper"))],
        "max_disp": [_POSITIVE_INT],
        "n_bins": [None, Interval("int", 2, None)],
        "bin_spacing": [StrOptions(SPACINGS)],
        "model_params": [None, dict],
        "head": [StrOptions(("ordinal", "regression"))],
        "data_uncertainty": [StrOptions(tuple(DATA_UNCERTAINTIES))],
        "point_estimate": [StrOptions(POINT_ESTIMATES)],
        "mode_radius": [Interval("int", 0, None)],
        "model_uncertainty": [StrOptions(("nuq", "mc_dropout")), None],
        "mc_samples": [_POSITIVE_INT],
        "left_right": ["boolean"],
        "left_right_window": [Constraint(lambda v: isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                         and v >= 1 and v % 2 == 1, "an odd integer >= 1 (px)")],
        "epochs": [_POSITIVE_INT],
        "batch_size": [_POSITIVE_INT],
        "crop_size": [None, Constraint(lambda v: _INT_SEQUENCE.is_satisfied_by(v) and len(v) == 2,
                                       "two positive multiples of 16 (H, W)")],
        "lr": [Interval("real", 0, None, closed="neither", finite=True)],
        "lr_decay_epochs": [None, _INT_SEQUENCE],
        "optimizer": [StrOptions(("adam", "adamw", "sgd"))],
        "weight_decay": [Interval("real", 0, None, finite=True)],
        "tsud_quantile": [Checked(check_tsud_quantile)],
        "tsud_start": [Interval("real", 0, 1)],
        "nuq": [None, Constraint(lambda v: hasattr(getattr(v, "estimator", v), "predict_uncertainty"),
                                 "an estimator with fit and predict_uncertainty (e.g. NUQKernelRegressor) "
                                 "or a GridSearchCV/RandomizedSearchCV over one")],
        "nuq_pixels_per_image": [_POSITIVE_INT],
        "nuq_max_pixels": [_POSITIVE_INT],
        "nuq_components": [None, _POSITIVE_INT],
        "nuq_query_stride": [_POSITIVE_INT],
        "nuq_target": [StrOptions(tuple(NUQ_TARGETS))],
        "max_forward_pixels": [None, _POSITIVE_INT],
        "inference_scale": [Interval("real", 0, MAX_SCALE, closed="right"), StrOptions(("auto",))],
        "max_auto_scale": [Interval("real", 1, MAX_SCALE)],
        "inference_path": [StrOptions(INFERENCE_PATHS)],
        "device": [Checked(check_device)],  # 'cuda' on a CPU-only torch: named here, not mid-run
        "random_state": [None, Interval("int", 0, 2**32 - 1)],
        "verbose": [Interval("int", 0, None), "boolean"],
    }

    def _seed(self) -> int:
        """``random_state``, or with None the seed drawn for the current fit (``seed_``)."""
        if self.random_state is not None:
            return int(self.random_state)
        if getattr(self, "seed_", None) is None:
            self.seed_ = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        return self.seed_

    def check_params(self) -> PipelineConfig:
        """Validate every parameter that needs no data, as :meth:`fit` does first, and return
        the network and training configurations they route to (:mod:`bayesrisk.stereo.config`)."""
        validate_params(self)
        config = route_params({**self.get_params(deep=False), "random_state": self._seed()})
        self._strategies(config.network)
        check_max_auto_scale(self.max_auto_scale)
        if (check_nuq_target(self.nuq_target) == "scaled_residual" and self.model_uncertainty == "nuq"
                and self.data_uncertainty != "variance"):
            raise ValueError("nuq_target='scaled_residual' needs data_uncertainty='variance' (residuals are "
                             f"scaled by the data variance), got data_uncertainty={self.data_uncertainty!r}")
        if self.model_uncertainty == "nuq":
            make_nuq(self.nuq)
        return config

    def _strategies(self, network_config=None):
        """The (data, model) uncertainty strategies of the current parameters and fitted stages."""
        config = self.model_config_ if network_config is None else network_config
        data = make_data_uncertainty(self.data_uncertainty, self.point_estimate, self.mode_radius)
        return data, make_model_uncertainty(
            self.model_uncertainty, nuq=getattr(self, "nuq_", None), projection=getattr(self, "embedding_projection_", None),
            query_stride=self.nuq_query_stride, nuq_target=self.nuq_target, network=getattr(self, "model_", None),
            dropout=config.dropout,
            mc_samples=self.mc_samples, seed=self._seed(), left_right=self.left_right,
            left_right_window=self.left_right_window)

    # ------------------------------------------------------------------ fitting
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
        # random_state=None: a new seed for this fit, or the checkpoint's when it is resumed
        self.seed_ = None
        if resume and self.random_state is None and checkpoint_path is not None and Path(checkpoint_path).exists():
            from ..persistence import load_checked
            from .training import CHECKPOINT_KIND

            self.seed_ = int(load_checked(checkpoint_path, kind=CHECKPOINT_KIND)["train_config"]["seed"])
        config = self.check_params()
        if len(dataset) == 0:
            raise ValueError("dataset is empty")
        first = dataset[0]
        for key in ("left", "right", "disparity", "valid"):
            if key not in first:
                raise ValueError(f"training samples need a {key!r} entry (stereo sample contract); got {sorted(first)}")
        check_training_samples(dataset, nuq_dataset, float(self.max_disp))
        torch.manual_seed(self._seed())
        model = GwcNet(config.network)
        if initial_state_dict is not None:
            model.load_state_dict(initial_state_dict)
        edges = config.network.bin_edges()  # default: make_bin_edges(max_disp, 0, max_disp), one-pixel bins
        train_set = dataset if self.crop_size is None else EpochSeededCrops(dataset, self.crop_size, self._seed())
        t0 = time.perf_counter()
        self.history_ = train_stereo_model(
            model, train_set, torch.as_tensor(edges, dtype=torch.float32), config.training, head=config.network.head,
            checkpoint_path=checkpoint_path, resume=resume, verbose=self.verbose,
            extra_state={"model_config": config.network.to_dict(), "dataset": dataset_fingerprint(dataset),
                         "crop_size": None if self.crop_size is None else [int(c) for c in self.crop_size]},
        )
        self.train_seconds_ = time.perf_counter() - t0
        self.training_data_ = training_record(dataset)
        self.model_ = model.to("cpu").eval()
        self.model_config_ = config.network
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
        self.embedding_projection_ = self.calibration_ = self.other_calibrations_ = None
        if self.model_uncertainty == "nuq":
            X, self.nuq_train_targets_ = self.extract_embeddings(nuq_dataset)
            self.nuq_train_embeddings_ = X if self.nuq_components is None else self._fit_projection(X)
            self._fit_nuq()
        return self

    def refit_nuq(self, nuq=None, *, embeddings=None):
        """Refit the model-uncertainty estimator on the stored training embeddings.

        The network is kept; only ``nuq_`` (and ``nuq`` / ``nuq_search_``) change, e.g. to try
        another kernel, bandwidth or neighbour backend without retraining. ``nuq``: a
        :class:`~bayesrisk.nuq.NUQKernelRegressor` or a search over one (cloned), None = the
        current ``nuq`` parameter. ``embeddings``: (n, E) raw network embeddings of the stored
        training cells (one row per ``nuq_train_targets_`` entry, e.g. those of a fit with
        ``nuq_components=None``) to refit on instead: they are PCA-projected by a newly fitted
        ``embedding_projection_`` when ``nuq_components`` is set, and replace
        ``nuq_train_embeddings_`` (how a compact NUQ is derived from a raw one). Returns self.
        """
        check_is_fitted(self, "model_")
        if self.nuq_train_embeddings_ is None:
            raise ValueError("refit_nuq needs a pipeline fitted with model_uncertainty='nuq' (no stored embeddings)")
        if nuq is not None:
            self.set_params(nuq=nuq)
        if embeddings is not None:
            X = np.asarray(embeddings, dtype=np.float32)
            n = len(self.nuq_train_targets_)
            if X.ndim != 2 or X.shape[0] != n:
                raise ValueError(f"embeddings must have shape (n, E) with n = {n} (one row per stored training "
                                 f"target), got shape {X.shape}")
            if not np.isfinite(X).all():
                raise ValueError("embeddings contain NaN or infinite values")
            self.embedding_projection_ = None
            self.nuq_train_embeddings_ = X if self.nuq_components is None else self._fit_projection(X)
        t0 = time.perf_counter()
        self._fit_nuq()
        self.nuq_seconds_ = time.perf_counter() - t0
        # their scales were fitted to the previous tau**2: calibrate again
        self.calibration_ = self.other_calibrations_ = None
        return self

    def _fit_projection(self, X):
        """Fit ``embedding_projection_`` (PCA of ``nuq_components``) on X (n, E); returns X projected."""
        self.embedding_projection_ = fit_projection(X, self.nuq_components, self._seed())
        return project(X, self.embedding_projection_)

    def _fit_nuq(self):
        """Fit ``nuq_`` (and ``nuq_search_`` for a search) on the stored training embeddings."""
        self.nuq_, self.nuq_search_ = fit_nuq(self.nuq, self.nuq_train_embeddings_, self.nuq_train_targets_)

    def extract_embeddings(self, dataset, *, pixels_per_image=None):
        """Embeddings (n, E) float32 and NUQ targets (n,) px of valid 1/4-grid cells of
        ``dataset``: ``pixels_per_image`` (default ``nuq_pixels_per_image``) per image, at most
        ``nuq_max_pixels``, seeded by ``random_state`` (:mod:`bayesrisk.stereo.embeddings`).
        The targets are the ground-truth disparities of the pair at its own size, or with
        ``nuq_target="residual"`` the network's residuals on the pair as :meth:`predict`
        resizes it (px of the resized pair)."""
        budget = self.nuq_pixels_per_image if pixels_per_image is None else pixels_per_image
        point = prepare = spread = None
        target = check_nuq_target(self.nuq_target)
        if target != "disparity":
            data_strategy = self._strategies()[0]
            edges = torch.as_tensor(self.bin_edges_, dtype=torch.float32)
            centers = 0.5 * (edges[1:] + edges[:-1])

            def point(logits):
                return data_strategy.point(logits, centers)

            def prepare(left, right):
                return self._network_input(left, right)[1:3]

            if target == "scaled_residual":
                def spread(logits):
                    return data_strategy(logits, centers)[1]
        return extract_embeddings(self._forward, dataset, pixels_per_image=budget, max_pixels=self.nuq_max_pixels,
                                  seed=self._seed(), verbose=self.verbose, point=point, prepare=prepare,
                                  spread=spread)

    # ------------------------------------------------------------------ inference
    def _forward(self, left: torch.Tensor, right: torch.Tensor):
        """Final-head logits (B, K, H, W), K = len(bin_edges_) - 1, and embeddings
        (B, E, ceil(H/4), ceil(W/4)) on CPU, for a (B, 3, H, W) pair of any size.

        :func:`~bayesrisk.stereo.inference.run_network`: padded at the bottom and on the right
        (replicated edge), so image pixel (y, x) lies in embedding cell (y // 4, x // 4), and
        run in horizontal strips beyond ``max_forward_pixels``.
        """
        out = run_network(self.model_, left, right, device=self.device, max_forward_pixels=self.max_forward_pixels,
                          fast=self._fast_inference())
        return out.logits[-1], out.embedding

    def _fast_inference(self) -> bool:
        """``inference_path`` checked: True for "fast"."""
        path = self.inference_path
        if not isinstance(path, str) or path not in INFERENCE_PATHS:
            raise ValueError(f"inference_path must be one of {INFERENCE_PATHS}, got {path!r}")
        return path == "fast"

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
        check_confidence_level(confidence_level, scalar=True)
        single, lt, rt, size, edges, centers, scale = self._network_input(left, right)
        if scale != 1.0 and return_pmf:
            raise ValueError("return_pmf=True needs inference_scale=1 (the PMF lives on the bins of the "
                             f"resized pair); this prediction used inference_scale={scale:.3g}")
        data_strategy, model_strategy = self._strategies()
        calibration = self._calibration(model_strategy.part_names) if calibrated else None
        maps = model_strategy.maps(self._forward, lt, rt, data_strategy, centers)
        mean, data, model, logits, parts = maps.mean, maps.data, maps.model, maps.logits, maps.model_parts
        # a calibrated pipeline returns the conformal interval below: the PMF's is not needed
        bounds = [] if calibration is not None else list(pmf_interval(logits, edges, confidence_level, dim=1))
        if scale != 1.0:
            mean, data, model, bounds = maps_to_input(mean, data, model, bounds, size,
                                                      data_is_variance=data_strategy.is_variance)
            parts = None if parts is None else tuple(variance_to_input(part, size) for part in parts)
        raw_model = None
        if calibration is not None:
            raw_model = model
            data, model, bounds = calibrated_maps(calibration, mean, data, model, confidence_level, model_parts=parts)
        return StereoPrediction.from_tensors(
            mean, data, model, *bounds, confidence_level=confidence_level, inference_scale=scale, single=single,
            pmf=torch.softmax(logits, dim=1) if return_pmf else None, raw_model=raw_model,
            tau2_cells=maps.tau2_cells, model_parts=parts)

    @torch.no_grad()
    def predict_disparity(self, left, right) -> np.ndarray:
        """The disparity map alone, px of the input images: float32 (H, W), or (B, H, W) for a
        (B, 3, H, W) batch tensor.

        The network and the ``point_estimate`` of its PMF only: no uncertainty maps, no NUQ
        search, no interval (the cost of a plain stereo network; docs/performance.md). The values
        are :meth:`predict`'s ``disparity`` (with ``model_uncertainty="mc_dropout"``: the
        deterministic network's, not the mean of the passes). Same inputs as :meth:`predict`.
        """
        check_is_fitted(self, "model_")
        single, lt, rt, size, _, centers, scale = self._network_input(left, right)
        logits, _ = self._forward(lt, rt)
        disparity = self._strategies()[0].point(logits, centers)
        if scale != 1.0:
            disparity = disparity_to_input(disparity, size)
        out = disparity.numpy().astype(np.float32, copy=False)
        return out[0] if single else out

    def _network_input(self, left, right):
        """The checked pair, resized for this prediction: ``(single, left, right, size, edges,
        centers, scale)`` with (B, 3, h, w) tensors, the input ``size`` (H, W), the bin edges and
        centres (px of the resized pair) and the resize factor."""
        single = not (torch.is_tensor(left) and left.ndim == 4)
        lt, rt = image_pair(left, right)
        size = tuple(lt.shape[-2:])
        edges = torch.as_tensor(self.bin_edges_, dtype=torch.float32)
        centers = 0.5 * (edges[1:] + edges[:-1])
        scale = self._resolve_scale(lt, rt, centers)
        if scale != 1.0:
            lt, rt = resize_images(lt, scale), resize_images(rt, scale)
        return single, lt, rt, size, edges, centers, scale

    def _resolve_scale(self, lt, rt, centers) -> float:
        """The resize factor of this prediction (``inference_scale``; "auto": see the class doc)."""
        return resolve_scale(self.inference_scale, self._forward, lt, rt, centers, self.max_disp, self.max_auto_scale)

    @torch.no_grad()
    def calibrate(self, dataset, *, pixels_per_image=20_000, test_level=0.05, score_exponent=0.5):
        """Calibrate the uncertainty on held-out scenes (never the evaluation scenes).

        On the valid pixels of ``dataset`` (``pixels_per_image`` drawn per image, seeded) the
        raw predictions give errors e, data variances U_d and tau**2. Risk scales a, b >= 0 with
        total = a U_d + b tau**2 are fitted by Gaussian maximum likelihood
        (:func:`bayesrisk.calibration.fit_risk_scales`; b = 0 means the model part carried no
        information there), and the normalised scores |e| / total**score_exponent are kept for the
        split-conformal interval ``mean -/+ q total**score_exponent`` of any level (0.5: q
        standard deviations; docs/calibration.md, :mod:`bayesrisk.stereo.calibration`).
        Needs ``data_uncertainty="variance"``. Sets ``calibration_`` (a calibration of other
        model parts moves to ``other_calibrations_``) and returns self.
        """
        check_is_fitted(self, "model_")
        if not make_data_uncertainty(self.data_uncertainty).is_variance:
            raise ValueError("calibrate needs data_uncertainty='variance' (a variance in px**2 to scale), "
                             f"got {self.data_uncertainty!r}")
        if len(dataset) == 0:
            raise ValueError("the calibration dataset is empty")
        if isinstance(pixels_per_image, bool) or not isinstance(pixels_per_image, (int, np.integer)) \
                or pixels_per_image < 1:
            raise ValueError(f"pixels_per_image must be an integer >= 1 (pixels drawn per calibration image), "
                             f"got {pixels_per_image!r}")
        check_score_exponent(score_exponent)
        e, Z, names = calibration_pixels(lambda left, right: self.predict(left, right, calibrated=False), dataset,
                                         pixels_per_image=pixels_per_image, seed=self._seed())
        parts = self._strategies()[1].part_names
        params = self.get_params(deep=False)
        kept = [c for c in (getattr(self, "other_calibrations_", None) or []) + [getattr(self, "calibration_", None)]
                if c is not None and calibration_parts(c, params) != parts]
        self.calibration_ = dict(fit_calibration(e, Z, names, test_level=test_level, score_exponent=score_exponent,
                                                 model_parts=parts),
                                 point_estimate=self.point_estimate, mode_radius=int(self.mode_radius),
                                 **({"left_right_window": int(self.left_right_window)} if LeftRightMaps.name in parts else {}))
        self.other_calibrations_ = kept or None
        return self

    def _calibration(self, part_names=None):
        """The calibration fitted for the model parts ``part_names`` (default: those of the
        current parameters), ``calibration_`` or one of ``other_calibrations_``; None without a
        calibration. A ValueError says why when none fits (another point estimate or other parts)."""
        params = self.get_params(deep=False)
        part_names = self._strategies()[1].part_names if part_names is None else tuple(part_names)
        candidates = [getattr(self, "calibration_", None)] + (getattr(self, "other_calibrations_", None) or [])
        chosen = next((c for c in candidates if c is not None and calibration_parts(c, params) == part_names),
                      candidates[0])
        if chosen is not None:
            check_calibration_fits(chosen, params, part_names)
        return chosen

    def evaluate(self, dataset, *, keep_predictions=False, calibrated=True) -> StereoEvaluation:
        """EPE, D1, AUSE (data/model/total), 95CI and mean uncertainties per image and overall
        (``calibrated``: see :meth:`predict`)."""
        check_is_fitted(self, "model_")
        from tqdm.auto import tqdm

        evaluation = StereoEvaluation()
        for i in tqdm(range(len(dataset)), desc="evaluate", disable=not self.verbose, leave=False):
            sample = dataset[i]
            gt, valid = ground_truth(dict(sample, name=sample.get("name", i)))
            t0 = time.perf_counter()
            pred = self.predict(sample["left"], sample["right"], calibrated=calibrated)
            seconds = time.perf_counter() - t0
            evaluation.add(
                evaluate_prediction(pred, gt, valid,
                                    name=sample.get("name", str(i)), seconds=seconds),
                pred if keep_predictions else None,
            )
        return evaluation

    # ------------------------------------------------------------------ persistence (model_file.py)
    def save(self, path, *, overwrite=False) -> Path:
        """Write configuration, weights, the fitted NUQ, the calibration and the training record
        to one checked file (atomic)."""
        check_is_fitted(self, "model_")
        return save_pipeline(self, path, overwrite=overwrite)

    @classmethod
    def load(cls, path, *, device=None) -> "StereoUncertaintyPipeline":
        """Load a pipeline written by :meth:`save`, of this or an earlier version
        (``torch.load(weights_only=True)`` only)."""
        return load_pipeline(cls, path, device=device)

    @classmethod
    def pretrained(cls, name=DEFAULT_PRETRAINED, *, device=None) -> "StereoUncertaintyPipeline":
        """The model shipped with the package (trained on real + synthetic scenes, NUQ fitted,
        uncertainty calibrated; recipe and data in docs/pretrained.md and in ``training_data_``)."""
        return cls.load(pretrained_path(name), device=device)

    @classmethod
    def from_checkpoint(cls, path, **params) -> "StereoUncertaintyPipeline":
        """A pipeline around the network of a training checkpoint (:func:`train_stereo_model`).

        ``params`` are pipeline parameters (the network configuration comes from the
        checkpoint). Call :meth:`fit_uncertainty` next to fit NUQ.
        """
        return pipeline_from_checkpoint(cls, path, **params)
