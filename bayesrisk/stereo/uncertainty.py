"""Uncertainty strategies of the stereo pipeline: small objects behind two interfaces.

In the manner of MAPIE's conformity-score classes, each way of computing an uncertainty map
is one class, and the pipeline picks one of each from its parameters
(:func:`make_data_uncertainty`, :func:`make_model_uncertainty`):

- :class:`DataUncertainty` (``data_uncertainty``): the network's PMF -> (mean, data map).
  :class:`PMFVariance` (px**2, the default; the only one that makes ``total`` a variance),
  :class:`PMFEntropy` (nats), :class:`PMFConfidence` (1 - max probability).
- :class:`ModelUncertainty` (``model_uncertainty``): a pair -> :class:`UncertaintyMaps`.
  :class:`NoModelUncertainty` (None), :class:`NUQMaps` ("nuq": NUQ on the 1/4-grid embeddings,
  optionally PCA-projected and queried on a strided grid: its tau**2, or with residual targets
  the excess risk), :class:`MCDropoutMaps`
  ("mc_dropout": seeded stochastic passes, combined by :func:`combine_passes`), and
  :class:`LeftRightMaps` (``left_right=True``): another strategy's maps with the network's
  left-right disagreement (:mod:`bayesrisk.stereo.left_right`) as a further model part.

The NUQ stage's fit side lives here too: :func:`make_nuq` / :func:`fit_nuq` (the estimator or a
search over one) and :func:`fit_projection` / :func:`project` (the PCA of ``nuq_components``).
Shapes: logits (B, K, H, W) over K bins with centres ``centers`` (K,) px; maps (B, H, W).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, ClassVar, NamedTuple, Optional

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.base import clone

from ..distribution import POINT_ESTIMATES
from ..pmf import pmf_confidence, pmf_entropy, pmf_point_estimate
from ..nuq import NUQKernelRegressor
from .embeddings import SCALED_RESIDUAL_FLOOR, cell_spread
from .left_right import LEFT_RIGHT_WINDOW, check_window, left_right_disagreement, right_view_disparity

__all__ = ["UncertaintyMaps", "DataUncertainty", "PMFVariance", "PMFEntropy", "PMFConfidence",
           "DATA_UNCERTAINTIES", "make_data_uncertainty", "ModelUncertainty", "NoModelUncertainty", "NUQ_TARGETS",
           "check_nuq_target", "SCALED_RESIDUAL_FLOOR", "NUQMaps", "cell_spread",
           "MCDropoutMaps", "LeftRightMaps", "make_model_uncertainty", "combine_passes", "make_nuq", "fit_nuq", "fit_projection",
           "project"]

#: forward(left, right) -> (logits (B, K, H, W), embeddings (B, E, ceil(H/4), ceil(W/4))), CPU tensors.
Forward = Callable[[torch.Tensor, torch.Tensor], tuple]


class UncertaintyMaps(NamedTuple):
    """The maps of one prediction on the network's input grid."""

    mean: torch.Tensor  #: (B, H, W) disparity, px
    data: torch.Tensor  #: (B, H, W) data map, in the unit of the data strategy
    model: Optional[torch.Tensor]  #: (B, H, W) model variance, px**2 (None: no model part)
    logits: torch.Tensor  #: (B, K, H, W) log-PMF whose central interval is the uncalibrated one
    #: (B, n_cells) float64 NUQ tau**2 on its query cells before upsampling, px**2 (None: no NUQ)
    tau2_cells: Optional[np.ndarray] = None
    #: the (B, H, W) px**2 estimates ``model`` is the mean of, when there are several (names:
    #: ``ModelUncertainty.part_names``); None: ``model`` is the only one
    model_parts: Optional[tuple] = None


# ------------------------------------------------------------------------------ data maps
class DataUncertainty(ABC):
    """PMF -> (disparity, data-uncertainty map). Call: ``disparity, data = strategy(logits, centers)``.

    ``point_estimate`` picks the disparity read from the PMF (:func:`~bayesrisk.pmf.pmf_point_estimate`:
    "mean", "median" or "mode" with ``mode_radius`` bins); the variance the maps see is the
    expected squared error of that disparity under the PMF (the PMF variance for "mean").
    """

    name: ClassVar[str]
    #: True for a variance in px**2: it scales with the square of an inference resize and can
    #: be calibrated (``calibrate``).
    is_variance: ClassVar[bool] = False

    def __init__(self, point_estimate="mean", mode_radius=4):
        if point_estimate not in POINT_ESTIMATES:
            raise ValueError(f"point_estimate must be one of {POINT_ESTIMATES}, got {point_estimate!r}")
        if isinstance(mode_radius, bool) or not isinstance(mode_radius, (int, np.integer)) or mode_radius < 0:
            raise ValueError(f"mode_radius must be an int >= 0 (bins), got {mode_radius!r}")
        self.point_estimate, self.mode_radius = point_estimate, int(mode_radius)

    def __call__(self, logits: torch.Tensor, centers: torch.Tensor):
        point, risk = pmf_point_estimate(logits, centers, dim=1, estimate=self.point_estimate, radius=self.mode_radius)
        return point, self.data_map(logits, risk)

    def point(self, logits: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
        """The (B, H, W) disparity alone (px): the same values as ``self(logits, centers)[0]``."""
        return pmf_point_estimate(logits, centers, dim=1, estimate=self.point_estimate, radius=self.mode_radius,
                                  return_risk=False)

    @abstractmethod
    def data_map(self, logits: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """(B, H, W) map from the logits and the expected squared error of the point (px**2)."""


class PMFVariance(DataUncertainty):
    """Variance of the PMF over the bin centres, px**2 (the paper's U_d); for a point other
    than the mean, the PMF's expected squared error of that point."""

    name, is_variance = "variance", True

    def data_map(self, logits, var):
        return var


class PMFEntropy(DataUncertainty):
    """Entropy of the PMF, nats."""

    name = "entropy"

    def data_map(self, logits, var):
        return pmf_entropy(logits, dim=1)


class PMFConfidence(DataUncertainty):
    """One minus the largest bin probability (no unit)."""

    name = "confidence"

    def data_map(self, logits, var):
        return 1.0 - pmf_confidence(logits, dim=1)


DATA_UNCERTAINTIES = {cls.name: cls for cls in (PMFVariance, PMFEntropy, PMFConfidence)}


def make_data_uncertainty(name, point_estimate="mean", mode_radius=4) -> DataUncertainty:
    """The data strategy called ``name`` ("variance", "entropy" or "confidence") reading the
    disparity ``point_estimate`` ("mean", "median" or "mode" with ``mode_radius`` bins)."""
    if name not in DATA_UNCERTAINTIES:
        raise ValueError(f"data_uncertainty must be 'variance', 'entropy' or 'confidence', got {name!r}")
    return DATA_UNCERTAINTIES[name](point_estimate, mode_radius)


# ------------------------------------------------------------------------------ model maps
class ModelUncertainty(ABC):
    """A pair -> :class:`UncertaintyMaps`; the strategy runs the network through ``forward``."""

    name: ClassVar[Optional[str]]

    @property
    def part_names(self) -> tuple:
        """Names of the model parts this strategy's maps hold (() without a model part); a
        calibration is fitted for these parts (``calibration_["model_parts"]``)."""
        return () if self.name is None else (self.name,)

    @abstractmethod
    def maps(self, forward: Forward, left, right, data: DataUncertainty, centers) -> UncertaintyMaps:
        """Maps of the (B, 3, H, W) pair ``left``, ``right`` (network input size)."""


class NoModelUncertainty(ModelUncertainty):
    """Disparity and data uncertainty only (``model_uncertainty=None``)."""

    name = None

    def maps(self, forward, left, right, data, centers):
        logits, _ = forward(left, right)
        return UncertaintyMaps(*data(logits, centers), None, logits)


#: what NUQ is fitted on (the pipeline's ``nuq_target``) -> what the model map reports
NUQ_TARGETS = {"disparity": "tau**2 of the disparity's kernel regression (the paper's NUQ)",
               "residual": "excess risk: the squared kernel mean of the network's residuals (its local bias)",
               "scaled_residual": "excess risk: the squared kernel mean of the residuals in units of the PMF's "
                                  "spread, times the cell's U_d"}


def check_nuq_target(target) -> str:
    """``nuq_target`` checked: one of :data:`NUQ_TARGETS` ("disparity", "residual", "scaled_residual")."""
    if not isinstance(target, str) or target not in NUQ_TARGETS:
        raise ValueError(f"nuq_target must be one of {tuple(NUQ_TARGETS)}, got {target!r}")
    return target


class NUQMaps(ModelUncertainty):
    """NUQ's model part (px**2) of the 1/4-grid embeddings, upsampled bilinearly.

    ``estimator``: the fitted NUQ (None until the model-uncertainty stage is fitted);
    ``projection``: ``{"mean": (E,), "components": (n, E)}`` float32 or None (raw embeddings);
    ``query_stride``: query every ``stride``-th cell in each direction, then upsample;
    ``target``: what the estimator was fitted on (:data:`NUQ_TARGETS`). "disparity": the map
    is NUQ's tau**2. "residual" (targets ``point - ground truth``): the map is the plug-in
    estimate ``b_hat**2`` of the network's excess risk ``E[(g_hat - g*)**2]``, with ``b_hat``
    the kernel mean of the residuals (the network's local bias ``g_hat - g*``).
    "scaled_residual" (targets ``(point - ground truth) / sqrt(U_d + floor)`` per cell, U_d the
    cell's mean data variance): ``b_hat`` in units of the PMF's spread, the map
    ``(U_d + floor) b_hat**2`` (docs/algorithms.md, "The excess-risk model part").
    """

    name = "nuq"

    def __init__(self, estimator=None, projection=None, query_stride=1, target="disparity"):
        if isinstance(query_stride, bool) or not isinstance(query_stride, (int, np.integer)) or query_stride < 1:
            raise ValueError(f"nuq_query_stride must be a positive integer, got {query_stride!r}")
        self.estimator, self.projection, self.query_stride = estimator, projection, int(query_stride)
        self.target = check_nuq_target(target)

    def maps(self, forward, left, right, data, centers):
        if self.estimator is None:
            raise ValueError("the model-uncertainty stage is not fitted: call fit_uncertainty(dataset) first "
                             "(or set model_uncertainty=None for disparity and data uncertainty only)")
        logits, emb = forward(left, right)
        mean, data_map = data(logits, centers)
        spread = None
        if self.target == "scaled_residual":
            if not data.is_variance:
                raise ValueError("nuq_target='scaled_residual' needs data_uncertainty='variance'")
            spread = data_map
        model, cells = self.tau2(emb, tuple(left.shape[-2:]), return_cells=True, data=spread)
        return UncertaintyMaps(mean, data_map, model, logits, cells)

    def tau2(self, emb: torch.Tensor, size, return_cells=False, data=None):
        """(B, H, W) float64 model map (px**2) of embeddings (B, E, h, w) on the 1/4 grid,
        cropped to ``size``: NUQ on every ``query_stride``-th cell, upsampled bilinearly; with
        ``target="disparity"`` it is tau**2 (hence the name), otherwise the excess risk.
        With ``return_cells``, also the (B, n_cells) tau**2 on those cells (row-major, before
        upsampling: the per-cell values the shift tools read). ``data``: the (B, H, W) data
        variance (px**2) on the network grid, needed by ``target="scaled_residual"``."""
        stride = self.query_stride
        _, _, gh, gw = emb.shape
        emb = emb[:, :, ::stride, ::stride]
        b, e, qh, qw = emb.shape
        flat = project(emb.permute(0, 2, 3, 1).reshape(-1, e).numpy(), self.projection)
        result = self.estimator.predict_uncertainty(flat)
        cells = np.asarray(result.model, dtype=np.float64).reshape(b, qh * qw)
        values = cells
        if self.target != "disparity":  # the squared local bias of the network
            values = np.square(np.asarray(result.mean, dtype=np.float64)).reshape(b, qh * qw)
        model = torch.from_numpy(values).reshape(b, 1, qh, qw)
        if stride > 1:
            model = F.interpolate(model, size=(gh, gw), mode="bilinear", align_corners=False)
        if self.target == "scaled_residual":
            if data is None:
                raise ValueError("nuq_target='scaled_residual' needs the data variance map")
            model = model * cell_spread(data, (gh, gw))[:, None]
        model = F.interpolate(model, size=(gh * 4, gw * 4), mode="bilinear", align_corners=False)
        model = model[:, 0, : size[0], : size[1]].clamp_min(0)
        return (model, cells) if return_cells else model


class MCDropoutMaps(ModelUncertainty):
    """MC dropout: ``n_samples`` stochastic passes of ``network``, pass ``t`` seeded by
    ``seed * 7919 + t`` (the global torch RNG state is restored afterwards).

    ``dropout`` is the network's dropout rate (``GwcNetConfig.dropout``), which must be > 0.
    """

    name = "mc_dropout"

    def __init__(self, network=None, *, dropout, n_samples=8, seed=0):
        if not dropout > 0:
            raise ValueError("model_uncertainty='mc_dropout' needs dropout: pass model_params={'dropout': 0.2}")
        if int(n_samples) < 2:
            raise ValueError(f"mc_samples must be >= 2, got {n_samples}")
        self.network, self.n_samples, self.seed = network, int(n_samples), int(seed)

    def maps(self, forward, left, right, data, centers):
        means, datas, prob_sum = [], [], None
        gen_state = torch.get_rng_state()
        self.network.set_mc_dropout(True)
        try:
            for t in range(self.n_samples):
                torch.manual_seed(self.seed * 7_919 + t)
                logits, _ = forward(left, right)
                m, d = data(logits, centers)
                means.append(m)
                datas.append(d)
                prob_sum = torch.softmax(logits, 1) if prob_sum is None else prob_sum + torch.softmax(logits, 1)
        finally:
            self.network.set_mc_dropout(False)
            torch.set_rng_state(gen_state)
        return combine_passes(means, datas, prob_sum)


class LeftRightMaps(ModelUncertainty):
    """The maps of ``inner`` plus the network's left-right disagreement as a model part.

    A second pass of the network on the mirrored pair gives the right view's disparity (its
    ``point_estimate``); :func:`~bayesrisk.stereo.left_right.left_right_disagreement` turns the
    two views' disagreement into an estimate of the excess risk (px**2, averaged over a
    ``window`` box). With an inner model part (NUQ's map) the maps hold both
    (``model_parts``: inner's, then the left-right one) and ``model`` is their mean; a
    calibration scales each (``calibrate``). Twice the network's time.
    """

    name = "left_right"

    def __init__(self, inner: ModelUncertainty, window=LEFT_RIGHT_WINDOW):
        if isinstance(inner, (LeftRightMaps, MCDropoutMaps)):
            raise ValueError("left_right=True combines with model_uncertainty='nuq' or None, not "
                             f"{inner.name!r}")
        self.inner, self.window = inner, check_window(window)

    @property
    def part_names(self):
        return self.inner.part_names + (self.name,)

    def maps(self, forward, left, right, data, centers):
        out = self.inner.maps(forward, left, right, data, centers)
        right_view = right_view_disparity(lambda lt, rt: data.point(forward(lt, rt)[0], centers), left, right)
        disagreement = left_right_disagreement(out.mean, right_view, self.window)
        parts = (disagreement,) if out.model is None else (out.model.double(), disagreement)
        return out._replace(model=sum(parts) / len(parts), model_parts=parts)


def combine_passes(means, datas, prob_sum) -> UncertaintyMaps:
    """Members (passes) -> mean of their means, mean of their data maps, population variance
    of their means (px**2) and the log of their mixture PMF (``prob_sum`` / count)."""
    means = torch.stack(means)
    mixture_log = torch.log((prob_sum / len(datas)).clamp_min(1e-30))
    return UncertaintyMaps(means.mean(0), torch.stack(datas).mean(0), means.var(0, unbiased=False), mixture_log)


def make_model_uncertainty(name, *, nuq=None, projection=None, query_stride=1, nuq_target="disparity", network=None,
                           dropout=0.0, mc_samples=8, seed=0, left_right=False,
                           left_right_window=LEFT_RIGHT_WINDOW) -> ModelUncertainty:
    """The model strategy called ``name`` ("nuq", "mc_dropout" or None) with its settings:
    NUQ's fitted estimator, projection, query stride and target; MC dropout's network, dropout
    rate, number of passes and seed; ``left_right``: wrapped in :class:`LeftRightMaps`."""
    if not isinstance(left_right, (bool, np.bool_)):
        raise ValueError(f"left_right must be True or False, got {left_right!r}")
    if left_right and name == "mc_dropout":
        raise ValueError("left_right=True combines with model_uncertainty='nuq' or None, not 'mc_dropout'")
    if name == "nuq":
        strategy = NUQMaps(nuq, projection, query_stride, nuq_target)
    elif name == "mc_dropout":
        strategy = MCDropoutMaps(network, dropout=dropout, n_samples=mc_samples, seed=seed)
    elif name is None:
        strategy = NoModelUncertainty()
    else:
        raise ValueError(f"model_uncertainty must be 'nuq', 'mc_dropout' or None, got {name!r}")
    return LeftRightMaps(strategy, left_right_window) if left_right else strategy


# ------------------------------------------------------------------------------ the NUQ stage's fit
def make_nuq(nuq):
    """A fresh clone of the ``nuq`` parameter (None: ``NUQKernelRegressor()``), checked."""
    if nuq is None:
        return NUQKernelRegressor()
    inner = getattr(nuq, "estimator", nuq)  # a GridSearchCV over a NUQ estimator
    if not hasattr(inner, "predict_uncertainty"):
        raise TypeError("nuq must be an estimator with fit and predict_uncertainty (e.g. NUQKernelRegressor), "
                        "or a GridSearchCV/RandomizedSearchCV over one")
    return clone(nuq)


def fit_nuq(nuq, X, y):
    """Fit :func:`make_nuq` (``nuq``) on embeddings X (n, E) and targets y (n,) px.

    Returns (estimator, search): a hyper-parameter search gives its refitted
    ``best_estimator_`` and itself; a plain estimator gives (estimator, None).
    """
    fitted = make_nuq(nuq).fit(X, y)
    best = getattr(fitted, "best_estimator_", fitted)
    return best, (fitted if fitted is not best else None)


def fit_projection(X, n_components, seed) -> dict:
    """PCA of ``n_components`` on X (n, E): ``{"mean": (E,), "components": (n_components, E)}`` float32."""
    from sklearn.decomposition import PCA

    n = n_components
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= X.shape[1]:
        raise ValueError(f"nuq_components must be None or an integer in [1, {X.shape[1]}] (the "
                         f"embedding dimension), got {n!r}")
    pca = PCA(n_components=int(n), random_state=int(seed)).fit(X)
    return {"mean": pca.mean_.astype(np.float32), "components": pca.components_.astype(np.float32)}


def project(X, projection):
    """Embeddings (n, E) -> NUQ features: PCA-projected and float16-rounded (float32 array)
    with a ``projection``; unchanged when ``projection`` is None."""
    if projection is None:
        return X
    # torch, not numpy: numpy's BLAS threads spin after the call and slow the NUQ search
    X = np.asarray(X, np.float32)
    Xt = torch.from_numpy(X) if X.flags.writeable else torch.tensor(X)
    Z = (Xt - torch.from_numpy(projection["mean"])) @ torch.from_numpy(projection["components"]).T
    return Z.numpy().astype(np.float16).astype(np.float32)
