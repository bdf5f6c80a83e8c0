"""Ordinal distribution regression: a torch model behind the scikit-learn API.

:class:`OrdinalDistributionRegressor` learns, for each sample, a PMF over ``K`` bins of
the target range with the ordinal-regression (cumulative BCE) loss
(:func:`bayesrisk.losses.ordinal_regression_loss`). The prediction is the PMF's mean over
bin centres and its variance is the data (aleatoric) uncertainty ``U_d``
(docs/algorithms.md section 2); ``point_estimate`` reads the median or the main mode
instead, with that point's expected squared error as ``U_d``. Optional TSUD (training on
small-uncertainty data) drops, in the later epochs, the targets of each batch whose predicted
``U_d`` (the PMF variance) is above a quantile.

It stays one module (over 700 lines): almost all of it is the estimator class, whose ``fit``,
``partial_fit``, epoch loop and predictions share one fitted state (bins, network, optimizer,
random streams); :class:`OrdinalMLP`, the default network, is the only other part.
"""
from __future__ import annotations

import copy
import warnings

import numpy as np
import torch
from sklearn.base import BaseEstimator, RegressorMixin, TransformerMixin
from sklearn.utils import check_random_state
from sklearn.utils.validation import _check_feature_names_in, _check_sample_weight, check_is_fitted, validate_data
from torch import nn

from ._validation import (
    RANDOM_STATE,
    Checked,
    Constraint,
    Interval,
    StrOptions,
    check_confidence_level,
    check_device,
    check_tsud_quantile,
    validate_params,
)
from .bins import SPACINGS, bin_centers, bin_widths, make_bin_edges
from .decomposition import UncertaintyDecomposition
from .distribution import BinnedDistribution, POINT_ESTIMATES
from .pmf import pmf_moments
from .losses import ordinal_regression_loss, tsud_mask

__all__ = ["OrdinalDistributionRegressor", "OrdinalMLP"]

#: Fraction of the target range added on each side when the range is learned from y.
RANGE_PADDING = 0.05
_OPTIMIZERS = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW, "sgd": torch.optim.SGD}
_EMBEDDINGS = ("logits", "penultimate")
_PREDICT_CHUNK = 4096


class OrdinalMLP(nn.Module):
    """Multi-layer perceptron returning ``n_bins`` logits (the default module).

    Parameters
    ----------
    n_features_in : int
        Input width.
    n_bins : int
        Number of output logits ``K``.
    hidden_layer_sizes : tuple of int, default=(64, 64)
        Widths of the hidden ReLU layers (may be empty: a linear model).
    dropout : float in [0, 1), default=0.0
        Dropout probability after each hidden activation.

    Examples
    --------
    >>> import torch
    >>> net = OrdinalMLP(3, 8, hidden_layer_sizes=(16,))
    >>> net(torch.zeros(5, 3)).shape, net.embed(torch.zeros(5, 3)).shape
    (torch.Size([5, 8]), torch.Size([5, 16]))
    """

    def __init__(self, n_features_in, n_bins, hidden_layer_sizes=(64, 64), dropout=0.0):
        super().__init__()
        layers = []
        width = n_features_in
        for size in hidden_layer_sizes:
            layers.append(nn.Linear(width, size))
            layers.append(nn.ReLU())
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
            width = size
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, n_bins)

    def embed(self, x):
        """Penultimate activations, shape (n, last hidden width)."""
        return self.body(x)

    def forward(self, x):
        """Logits, shape (n, n_bins)."""
        return self.head(self.body(x))


_FINITE = Interval("real", finite=True)
_POSITIVE_INT = Interval("int", 1, None)


def _is_range(tr):
    """``(low, high)`` of finite numbers with ``low < high`` (the ``target_range`` rule)."""
    return (isinstance(tr, (tuple, list, np.ndarray)) and len(tr) == 2
            and all(_FINITE.is_satisfied_by(v) for v in tr) and tr[0] < tr[1])


def _is_layer_sizes(hls):
    return isinstance(hls, (tuple, list)) and all(_POSITIVE_INT.is_satisfied_by(h) for h in hls)


def _seed_from(random_state):
    """An int seed drawn from ``random_state`` (None, int or RandomState)."""
    return int(check_random_state(random_state).randint(0, 2**31 - 1))


def _epoch_seed(seed, epoch):
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


#: Largest |y| (and target_range bound) the float32 network and loss handle: squared spreads
#: (variances) must stay below float32's max of 3.4e38.
MAX_ABS_TARGET = 1e18


def _check_float32_targets(y, target_range):
    """Refuse targets that float32 cannot train on (they would overflow silently)."""
    values = np.abs(np.asarray(y, dtype=np.float64))
    if target_range is not None:
        values = np.concatenate([values, np.abs(np.asarray(target_range, dtype=np.float64))])
    top = float(values.max()) if values.size else 0.0
    if top > MAX_ABS_TARGET:
        raise ValueError(
            f"y (or target_range) reaches magnitude {top:.3g}; OrdinalDistributionRegressor trains in float32 and "
            f"needs |y| <= {MAX_ABS_TARGET:.0e} so that variances stay finite. Divide y by a constant "
            "(e.g. a power of 10) and multiply the predicted means, intervals and bin edges back "
            "(variances by its square)"
        )


class OrdinalDistributionRegressor(RegressorMixin, TransformerMixin, BaseEstimator):
    """Ordinal distribution regressor: a PMF over target bins, its mean and variance.

    A torch network (an MLP by default, or any module) maps standardised features to
    ``n_bins`` logits; ``p = softmax(logits)`` is a PMF over the bins of the target
    range. It is trained with the ordinal regression loss (cumulative BCE over the
    thresholds). The prediction is ``sum_k p_k c_k`` over bin centres and the data
    uncertainty is the PMF variance ``sum_k p_k (c_k - y_hat)**2`` (target units
    squared), see docs/algorithms.md section 2. ``point_estimate`` reads the median or
    the main mode of the PMF instead (fewer large errors on multimodal targets), with that
    point's expected squared error as the data uncertainty.

    Parameters
    ----------
    n_bins : int, default=32
        Number of bins ``K >= 2``.
    target_range : (float, float) or None, default=None
        ``(low, high)`` covered by the bins, target units. ``None`` learns it in
        ``fit`` as ``[min(y), max(y)]`` padded by 5 % of its length on each side (in
        ``log(y + offset)`` for log spacing). When given, targets outside it raise a
        ValueError.
    spacing : {"uniform", "log"}, default="uniform"
        Bin spacing (see :func:`bayesrisk.bins.make_bin_edges`).
    bin_offset : float or None, default=None
        Offset for log spacing (the paper's ``gamma``); ``None`` = 0 if the lower end is
        positive, else ``1 - low``.
    module : type or callable or None, default=None
        ``None``: :class:`OrdinalMLP` built from ``hidden_layer_sizes`` and ``dropout``.
        Otherwise a ``torch.nn.Module`` class (or factory) called as
        ``module(n_features_in, n_bins, **module_kwargs)`` in ``fit``; it must return
        a module mapping ``(n, n_features_in)`` float32 to ``(n, n_bins)`` logits. Pass
        the class, not an instance (instances would be shared between clones).
    module_kwargs : dict or None, default=None
        Extra keyword arguments for ``module``.
    hidden_layer_sizes : tuple of int, default=(64, 64)
        Hidden widths of the default MLP (ignored when ``module`` is given).
    dropout : float in [0, 1), default=0.0
        Dropout of the default MLP (ignored when ``module`` is given).
    optimizer : {"adam", "adamw", "sgd"} or torch.optim.Optimizer subclass, default="adam"
        Called as ``optimizer(params, lr=lr, weight_decay=weight_decay)``.
    lr : float, default=1e-3
        Learning rate.
    weight_decay : float, default=0.0
        L2 penalty passed to the optimizer.
    batch_size : int, default=64
        Mini-batch size (clipped to the number of training samples).
    max_epochs : int, default=100
        Number of passes over the training data in ``fit``.
    early_stopping : bool, default=False
        Hold out ``validation_fraction`` of the training data, stop when its OR loss has
        not improved by ``tol`` for ``n_iter_no_change`` epochs and restore the best
        weights. ``False`` trains for exactly ``max_epochs`` epochs.
    validation_fraction : float in (0, 1), default=0.1
        Held-out fraction for early stopping.
    n_iter_no_change : int, default=10
        Patience of early stopping, epochs.
    tol : float, default=1e-4
        Minimum improvement of the validation loss counted as progress.
    tsud_quantile : float in (0, 1] or None, default=None
        TSUD: once active, each batch trains only on the targets whose detached
        predicted variance is ``<=`` this quantile of the batch (0.95 in the paper).
        ``None`` disables TSUD.
    tsud_start : float in [0, 1], default=0.5
        TSUD is active from epoch index ``tsud_start * max_epochs`` on (0-based; the
        paper uses the second half).
    within_bin_variance : bool, default=False
        Add the within-bin variance ``sum_k p_k w_k**2 / 12`` to the data uncertainty
        (``predict(return_std=True)``, ``predict_uncertainty`` and TSUD). Off by default
        as in the paper.
    point_estimate : {"mean", "median", "mode"}, default="mean"
        The point read from the PMF by ``predict``, ``predict_uncertainty`` and ``score``
        (:meth:`BinnedDistribution.point`). "mean": ``sum_k p_k c_k``, the Bayes estimate
        under the squared error (the paper's); "median": the median of the piecewise-uniform
        density (absolute error); "mode": the mean of the bins within ``mode_radius`` bins
        of the most probable one, renormalised (a tolerance loss ``1{|y - y_hat| > t}``).
        On a bimodal PMF the mean lies between the modes; the other two stay on one. The
        data uncertainty is then the point's expected squared error under the PMF,
        ``sum_k p_k (c_k - y_hat)**2 = var + (mean - y_hat)**2`` (docs/algorithms.md
        section 2, "Other point estimates"). Inference only: training, TSUD (on the PMF
        variance) and ``predict_interval`` (the PMF's central interval) do not depend on it,
        so it may be changed with ``set_params`` after ``fit``.
    mode_radius : int >= 0, default=4
        Half-width, in bins, of the window of ``point_estimate="mode"`` (0: the centre of
        the most probable bin); ignored otherwise.
    embedding : {"logits", "penultimate"}, default="logits"
        What ``transform`` returns: the ``K`` logits, or the input of the last layer
        (``module.embed(x)`` if the module has it, else the input of its last leaf
        submodule).
    device : str, default="cpu"
        Torch device for training and prediction. The fitted module is kept on CPU.
    random_state : int, RandomState instance or None, default=None
        Seeds weight initialisation, shuffling, dropout and the validation split. With an
        int, CPU results are bitwise reproducible; the global torch RNG is left as it was.
    verbose : int, default=0
        ``> 0`` shows a tqdm progress bar over epochs.

    Attributes
    ----------
    bin_edges_ : ndarray of shape (n_bins + 1,)
        Bin edges, target units (float64).
    bin_centers_, bin_widths_ : ndarray of shape (n_bins,)
    target_range_ : tuple of float
        ``(low, high)`` used.
    module_ : torch.nn.Module
        The trained network (float32, on CPU).
    optimizer_ : torch.optim.Optimizer
    x_mean_, x_scale_ : ndarray of shape (n_features_in_,)
        Feature standardisation.
    n_features_in_ : int
    feature_names_in_ : ndarray of str
        Only when X has string column names.
    n_iter_ : int
        Epochs run.
    t_ : int
        Optimizer steps taken.
    loss_curve_ : list of float
        Mean training OR loss per epoch (over the targets trained on).
    validation_loss_curve_ : list of float or None
        Validation OR loss per epoch with early stopping, else None.
    best_loss_ : float
        Best validation loss (early stopping) or lowest training loss.
    tsud_dropped_ : list of int
        Number of training targets dropped by TSUD in each epoch (0 before it starts).

    Notes
    -----
    Features are standardised inside; targets are not (only the bins see their scale).
    ``partial_fit`` runs one epoch; the bins are fixed at its first call (use
    ``target_range`` for streaming data) and TSUD follows ``n_iter_`` against
    ``tsud_start * max_epochs``.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.ordinal import OrdinalDistributionRegressor
    >>> rng = np.random.RandomState(0)
    >>> X = rng.uniform(-2, 2, size=(200, 1))
    >>> y = X[:, 0] + 0.1 * rng.randn(200)
    >>> reg = OrdinalDistributionRegressor(n_bins=16, max_epochs=5, random_state=0)
    >>> reg = reg.fit(X, y)
    >>> mean, std = reg.predict(X[:3], return_std=True)
    >>> mean.shape, std.shape, reg.transform(X[:3]).shape
    ((3,), (3,), (3, 16))
    >>> lo, hi = reg.predict_interval(X[:3], confidence_level=0.9)
    >>> bool(np.all(lo <= hi))
    True
    """

    def __init__(
        self,
        n_bins=32,
        *,
        target_range=None,
        spacing="uniform",
        bin_offset=None,
        module=None,
        module_kwargs=None,
        hidden_layer_sizes=(64, 64),
        dropout=0.0,
        optimizer="adam",
        lr=1e-3,
        weight_decay=0.0,
        batch_size=64,
        max_epochs=100,
        early_stopping=False,
        validation_fraction=0.1,
        n_iter_no_change=10,
        tol=1e-4,
        tsud_quantile=None,
        tsud_start=0.5,
        within_bin_variance=False,
        point_estimate="mean",
        mode_radius=4,
        embedding="logits",
        device="cpu",
        random_state=None,
        verbose=0,
    ):
        self.n_bins = n_bins
        self.target_range = target_range
        self.spacing = spacing
        self.bin_offset = bin_offset
        self.module = module
        self.module_kwargs = module_kwargs
        self.hidden_layer_sizes = hidden_layer_sizes
        self.dropout = dropout
        self.optimizer = optimizer
        self.lr = lr
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.early_stopping = early_stopping
        self.validation_fraction = validation_fraction
        self.n_iter_no_change = n_iter_no_change
        self.tol = tol
        self.tsud_quantile = tsud_quantile
        self.tsud_start = tsud_start
        self.within_bin_variance = within_bin_variance
        self.point_estimate = point_estimate
        self.mode_radius = mode_radius
        self.embedding = embedding
        self.device = device
        self.random_state = random_state
        self.verbose = verbose

    _param_constraints = {
        "n_bins": [Interval("int", 2, None)],
        "spacing": [StrOptions(SPACINGS)],
        "bin_offset": [None, _FINITE],
        "target_range": [None, Constraint(_is_range, "a pair (low, high) of finite numbers with low < high")],
        "hidden_layer_sizes": [Constraint(_is_layer_sizes, "a tuple of positive integers")],
        "dropout": [Interval("real", 0, 1, closed="left")],
        "module": [None, Constraint(lambda m: callable(m) and not isinstance(m, nn.Module),
                                    "a torch.nn.Module class or factory (not an instance), called as "
                                    "module(n_features_in, n_bins, **module_kwargs) in fit")],
        "module_kwargs": [None, dict],
        "optimizer": [StrOptions(_OPTIMIZERS), Constraint(callable, "a torch.optim.Optimizer class")],
        "lr": [Interval("real", 0, None, closed="neither", finite=True)],
        "weight_decay": [Interval("real", 0, None, closed="left", finite=True)],
        "batch_size": [_POSITIVE_INT],
        "max_epochs": [_POSITIVE_INT],
        "early_stopping": ["boolean"],
        "validation_fraction": [Interval("real", 0, 1, closed="neither")],
        "n_iter_no_change": [_POSITIVE_INT],
        "tol": [Interval("real", 0, None, closed="left")],
        "tsud_quantile": [Checked(check_tsud_quantile)],
        "tsud_start": [Interval("real", 0, 1)],
        "within_bin_variance": ["boolean"],
        "point_estimate": [StrOptions(POINT_ESTIMATES)],
        "mode_radius": [Interval("int", 0, None)],
        "embedding": [StrOptions(_EMBEDDINGS)],
        "device": [Checked(check_device)],
        "random_state": RANDOM_STATE,
        "verbose": [Interval("int"), "boolean"],
    }

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        # transform always returns float32 (the network's precision)
        tags.transformer_tags.preserves_dtype = ["float32"]
        return tags

    # ------------------------------------------------------------------ setup
    def _learn_range(self, y):
        low, high = float(np.min(y)), float(np.max(y))
        if self.spacing == "log":
            offset = self.bin_offset
            if offset is None:
                offset = 0.0 if low > 0 else 1.0 - low
            if not low + offset > 0:
                raise ValueError(
                    f"log spacing needs min(y) + bin_offset > 0, got min(y)={low!r} and "
                    f"bin_offset={self.bin_offset!r}"
                )
            a, b = np.log(low + offset), np.log(high + offset)
            pad = RANGE_PADDING * (b - a) if b > a else RANGE_PADDING
            low, high = float(np.exp(a - pad) - offset), float(np.exp(b + pad) - offset)
            if not low + offset > 0:  # exp underflow in extreme cases
                low = float(np.nextafter(-offset, np.inf))
            return (low, high), offset
        pad = RANGE_PADDING * (high - low) if high > low else RANGE_PADDING * max(abs(low), 1.0)
        return (low - pad, high + pad), self.bin_offset

    def _check_y_in_range(self, y, warn_only=False):
        low, high = self.target_range_
        outside = (y < low) | (y > high)
        n_out = int(np.count_nonzero(outside))
        if n_out:
            msg = (
                f"y has {n_out} value(s) outside the target range [{low:g}, {high:g}] "
                f"(y min {float(np.min(y)):g}, max {float(np.max(y)):g})"
            )
            if warn_only:
                warnings.warn(
                    msg + "; the bins were learned at the first partial_fit call and such "
                    "targets are treated as if clipped. Pass target_range for streaming data.",
                    UserWarning,
                    stacklevel=3,
                )
            else:
                raise ValueError(msg + "; widen target_range or pass target_range=None to learn it from y")

    def _build_module(self, n_features):
        if self.module is None:
            return OrdinalMLP(n_features, self.n_bins, tuple(self.hidden_layer_sizes), float(self.dropout))
        module = self.module(n_features, self.n_bins, **(self.module_kwargs or {}))
        if not isinstance(module, nn.Module):
            raise TypeError(
                f"module(n_features_in, n_bins, **module_kwargs) must return a torch.nn.Module, "
                f"got {type(module).__name__}"
            )
        return module

    def _make_optimizer(self):
        opt = _OPTIMIZERS[self.optimizer] if isinstance(self.optimizer, str) else self.optimizer
        return opt(self.module_.parameters(), lr=float(self.lr), weight_decay=float(self.weight_decay))

    def _fork_rng(self):
        device = torch.device(self.device)
        devices = [device.index or 0] if device.type == "cuda" else []
        return torch.random.fork_rng(devices=devices)

    def _initialize(self, X, y, learned_range_check="raise"):
        _check_float32_targets(y, self.target_range)
        self._device = torch.device(self.device)
        self._seed = _seed_from(self.random_state)
        self.x_mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.x_scale_ = np.where(scale > 0, scale, 1.0)
        if self.target_range is None:
            self.target_range_, offset = self._learn_range(y)
        else:
            self.target_range_, offset = (float(self.target_range[0]), float(self.target_range[1])), self.bin_offset
        try:
            self.bin_edges_ = make_bin_edges(self.n_bins, *self.target_range_, spacing=self.spacing, offset=offset)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"cannot make bins for target_range={self.target_range_} with spacing={self.spacing!r} "
                f"and bin_offset={self.bin_offset!r}: {err}"
            ) from None
        if self.target_range is not None:
            self._check_y_in_range(y)
        self.bin_centers_ = bin_centers(self.bin_edges_)
        self.bin_widths_ = bin_widths(self.bin_edges_)
        with self._fork_rng():
            torch.manual_seed(self._seed)
            module = self._build_module(X.shape[1])
        self.module_ = module.to(device=self._device, dtype=torch.float32)
        self.optimizer_ = self._make_optimizer()
        with torch.no_grad():
            was_training = self.module_.training
            self.module_.eval()
            out = self.module_(self._to_tensor(X[:1]))
            self.module_.train(was_training)
        if tuple(out.shape) != (1, self.n_bins):
            raise ValueError(
                f"module must map (n, {X.shape[1]}) inputs to (n, n_bins={self.n_bins}) logits, "
                f"got output shape {tuple(out.shape)} for n=1"
            )
        self.n_iter_ = 0
        self.t_ = 0
        self.loss_curve_ = []
        self.validation_loss_curve_ = None
        self.best_loss_ = np.inf
        self.tsud_dropped_ = []

    def _to_tensor(self, X, device=None, dtype=np.float32):
        with np.errstate(over="ignore", invalid="ignore"):
            Xs = (X - self.x_mean_) / self.x_scale_
        # the network was trained in float32: inputs beyond its range are refused whatever dtype runs it
        bad = ~(np.abs(Xs) <= np.finfo(np.float32).max)
        if bad.any():
            raise ValueError(
                f"X has values too far from the training data for the float32-trained network: after "
                f"standardisation {int(bad.any(axis=1).sum())} row(s) exceed the float32 range "
                f"(X magnitude up to {float(np.max(np.abs(X))):.3g}); check the features' units"
            )
        Xs = Xs.astype(dtype)
        return torch.from_numpy(np.ascontiguousarray(Xs)).to(self._device if device is None else device)

    def _move(self, device):
        self.module_.to(device)
        for state in self.optimizer_.state.values():
            for key, value in state.items():
                if torch.is_tensor(value) and key != "step":
                    state[key] = value.to(device)

    # ------------------------------------------------------------------ training
    def _tensors_for_loss(self):
        edges = torch.as_tensor(self.bin_edges_, dtype=torch.float32, device=self._device)
        centers = torch.as_tensor(self.bin_centers_, dtype=torch.float32, device=self._device)
        widths = (
            torch.as_tensor(self.bin_widths_, dtype=torch.float32, device=self._device)
            if self.within_bin_variance
            else None
        )
        return edges, centers, widths

    def _run_epoch(self, Xt, yt, wt=None):
        """One pass over (Xt, yt) tensors, optionally weighted by ``wt`` (mean 1); appends
        to loss_curve_ and tsud_dropped_."""
        epoch = self.n_iter_
        seed = _epoch_seed(self._seed, epoch)
        n = Xt.shape[0]
        batch_size = min(int(self.batch_size), n)
        generator = torch.Generator().manual_seed(seed)
        perm = torch.randperm(n, generator=generator).to(self._device)
        tsud_on = self.tsud_quantile is not None and epoch >= self.tsud_start * self.max_epochs
        edges, centers, widths = self._tensors_for_loss()
        total, count, dropped = 0.0, 0, 0
        self.module_.train()
        with self._fork_rng():
            torch.manual_seed(seed)
            for start in range(0, n, batch_size):
                idx = perm[start:start + batch_size]
                logits = self.module_(Xt[idx])
                mask = None
                if tsud_on:
                    with torch.no_grad():
                        _, var = pmf_moments(logits.detach(), centers, widths=widths)
                    mask = tsud_mask(var, None, float(self.tsud_quantile))
                    dropped += int((~mask).sum())
                loss = self._batch_loss(logits, yt[idx], edges, mask,
                                        None if wt is None else wt[idx])
                self.optimizer_.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer_.step()
                self.t_ += 1
                kept = idx.numel() if mask is None else int(mask.sum())
                total += float(loss.detach()) * kept
                count += kept
        epoch_loss = total / max(count, 1)
        if not np.isfinite(epoch_loss):
            raise RuntimeError(
                f"training diverged at epoch {epoch} (loss {epoch_loss}); lower lr={self.lr!r}"
            )
        self.loss_curve_.append(epoch_loss)
        self.tsud_dropped_.append(dropped)
        self.n_iter_ += 1
        return epoch_loss

    @staticmethod
    def _batch_loss(logits, y, edges, mask, w):
        """OR loss of a batch: the mean over its kept targets, of ``w_i * loss_i`` when
        sample weights are given (weights of mean 1 leave the loss's scale unchanged)."""
        if w is None:
            return ordinal_regression_loss(logits, y, edges, mask=mask)
        per = ordinal_regression_loss(logits, y, edges, mask=mask, reduction="none")
        kept = per.numel() if mask is None else int(mask.sum())
        return (per * w).sum() / max(kept, 1)

    def _eval_loss(self, Xv, yv, wv=None):
        """Validation OR loss (weighted mean with ``wv``)."""
        edges, _, _ = self._tensors_for_loss()
        self.module_.eval()
        with torch.no_grad():
            total = 0.0
            for start in range(0, Xv.shape[0], _PREDICT_CHUNK):
                sl = slice(start, start + _PREDICT_CHUNK)
                logits = self.module_(Xv[sl])
                per = ordinal_regression_loss(logits, yv[sl], edges, reduction="none")
                total += float(per.sum() if wv is None else (per * wv[sl]).sum())
        return total / (Xv.shape[0] if wv is None else float(wv.sum()))

    def _weights_tensor(self, sample_weight, X):
        """Sample weights rescaled to mean 1, as a float32 tensor (None stays None)."""
        if sample_weight is None:
            return None
        sw = _check_sample_weight(sample_weight, X, dtype=np.float64, ensure_non_negative=True)
        if not (np.all(np.isfinite(sw)) and sw.sum() > 0):
            raise ValueError("sample_weight must be finite with a positive sum")
        if np.all(sw == sw[0]):
            return None  # equal weights: exactly the unweighted loss
        return torch.from_numpy((sw / sw.mean()).astype(np.float32)).to(self._device)

    def _validate_fit_data(self, X, y, reset):
        return validate_data(self, X, y, reset=reset, y_numeric=True, dtype=np.float64)

    def fit(self, X, y, sample_weight=None):
        """Train from scratch for ``max_epochs`` epochs (or until early stopping).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Features (standardised internally). Must be finite.
        y : array-like of shape (n_samples,)
            Targets, target units. Must be finite (and inside ``target_range`` if set).
        sample_weight : array-like of shape (n_samples,) or None, default=None
            Non-negative weights of the OR loss: each batch minimises the mean of
            ``w_i * loss_i`` over its targets, with the weights rescaled to mean 1 over
            the training set (so all-equal weights change nothing); the early-stopping
            validation loss is the weighted mean. The bins learned from ``y`` still span
            every target. ``None``: unweighted.

        Returns
        -------
        self
        """
        validate_params(self)
        X, y = self._validate_fit_data(X, y, reset=True)
        n = X.shape[0]
        if self.early_stopping:
            n_val = max(1, int(round(self.validation_fraction * n)))
            if n - n_val < 1:
                raise ValueError(
                    f"early_stopping needs at least 2 samples (got n_samples={n} with "
                    f"validation_fraction={self.validation_fraction!r})"
                )
        self._initialize(X, y)
        try:
            Xt, yt = self._to_tensor(X), torch.from_numpy(y.astype(np.float32)).to(self._device)
            wt = self._weights_tensor(sample_weight, X)
            wv = None
            if self.early_stopping:
                perm = np.random.RandomState(self._seed).permutation(n)
                val, tr = torch.as_tensor(perm[:n_val]), torch.as_tensor(perm[n_val:])
                Xv, yv = Xt[val], yt[val]
                Xt, yt = Xt[tr], yt[tr]
                if wt is not None:
                    wv, wt = wt[val], wt[tr]
                self.validation_loss_curve_ = []
            best_state, no_improvement = None, 0
            epochs = range(int(self.max_epochs))
            if self.verbose:
                from tqdm.auto import tqdm

                epochs = tqdm(epochs, desc=type(self).__name__, unit="epoch")
            for _ in epochs:
                train_loss = self._run_epoch(Xt, yt, wt)
                monitored = train_loss
                if self.early_stopping:
                    monitored = self._eval_loss(Xv, yv, wv)
                    self.validation_loss_curve_.append(monitored)
                # patience counts epochs without an improvement of at least tol;
                # the restored weights are those of the lowest validation loss
                no_improvement = no_improvement + 1 if monitored > self.best_loss_ - self.tol else 0
                if monitored < self.best_loss_:
                    self.best_loss_ = monitored
                    if self.early_stopping:
                        best_state = copy.deepcopy(self.module_.state_dict())
                if self.verbose:
                    epochs.set_postfix(loss=f"{train_loss:.4f}", best=f"{self.best_loss_:.4f}")
                if self.early_stopping and no_improvement >= self.n_iter_no_change:
                    break
            if best_state is not None:
                self.module_.load_state_dict(best_state)
        finally:
            self._move(torch.device("cpu"))
        return self

    def partial_fit(self, X, y, sample_weight=None):
        """Run one epoch over ``(X, y)``, initialising the model at the first call.

        The bins are fixed at the first call. Early stopping does not apply.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        y : array-like of shape (n_samples,)
        sample_weight : array-like of shape (n_samples,) or None, default=None
            As in :meth:`fit` (rescaled to mean 1 within this call).

        Returns
        -------
        self
        """
        first = not hasattr(self, "module_")
        if first:
            validate_params(self)
        X, y = self._validate_fit_data(X, y, reset=first)
        if first:
            self._initialize(X, y)
        else:
            self._device = torch.device(self.device)
            self._check_y_in_range(y, warn_only=self.target_range is None)
        try:
            self._move(self._device)
            Xt = self._to_tensor(X)
            yt = torch.from_numpy(y.astype(np.float32)).to(self._device)
            loss = self._run_epoch(Xt, yt, self._weights_tensor(sample_weight, X))
            self.best_loss_ = min(self.best_loss_, loss)
        finally:
            self._move(torch.device("cpu"))
        return self

    # ------------------------------------------------------------------ inference
    def _outputs(self, X, what="logits"):
        """Logits or embeddings, float64, computed by a float64 copy of the network.

        Evaluating in float64 makes every row's output independent of the batch it is
        computed in (float32 matrix products round differently for different batch
        shapes, ~1e-7): ``predict(X)[i] == predict(X[i:i+1])`` up to float64 rounding.
        """
        check_is_fitted(self, "module_")
        X = validate_data(self, X, reset=False, dtype=np.float64)
        device = torch.device(self.device)
        module = copy.deepcopy(self.module_).to(device=device, dtype=torch.float64)
        module.eval()
        Xt = self._to_tensor(X, device, dtype=np.float64)
        chunks = []
        with torch.no_grad():
            for start in range(0, max(Xt.shape[0], 1), _PREDICT_CHUNK):
                xb = Xt[start:start + _PREDICT_CHUNK]
                out = module(xb) if what == "logits" else _penultimate(module, xb)
                chunks.append(out.cpu().numpy())
        return np.concatenate(chunks, axis=0)

    def predict_distribution(self, X):
        """Predicted PMF over the bins.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        BinnedDistribution
            Batch shape (n_samples,), edges ``bin_edges_``.
        """
        return BinnedDistribution.from_logits(self._outputs(X), self.bin_edges_)

    def _point_and_risk(self, dist, risk=True):
        """The ``point_estimate`` of ``dist`` and its data uncertainty (the PMF variance for
        "mean", else the point's expected squared error); ``risk=False``: None for it."""
        # checked here too: point_estimate may be set after fit (it is inference only)
        validate_params(self, {k: self._param_constraints[k] for k in ("point_estimate", "mode_radius")})
        wb = self.within_bin_variance
        if self.point_estimate == "mean":
            return dist.mean(), dist.var(within_bin=wb) if risk else None
        point = dist.point(self.point_estimate, radius=int(self.mode_radius))
        return point, dist.risk(point, within_bin=wb) if risk else None

    def predict(self, X, return_std=False):
        """Predicted point (the mean ``sum_k p_k c_k`` by default) and its data-uncertainty std.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        return_std : bool, default=False
            Also return the standard deviation of the total predictive variance, as
            every estimator of the library; this estimator has no model part, so it is
            ``sqrt(U_d)`` (target units), with ``U_d`` the PMF variance for the mean and the
            point's expected squared error otherwise (``point_estimate``). For data + model
            use :class:`~bayesrisk.meta.BayesRiskRegressor`.

        Returns
        -------
        point : ndarray of shape (n_samples,), target units
            The ``point_estimate`` of the predicted PMF.
        std : ndarray of shape (n_samples,), only if ``return_std``
        """
        point, risk = self._point_and_risk(self.predict_distribution(X), risk=return_std)
        if return_std:
            return point, np.sqrt(risk)
        return point

    def predict_interval(self, X, confidence_level=0.95, interpolate=False):
        """Central interval of the predicted PMF (whatever ``point_estimate`` is).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        confidence_level : float or array-like of floats in (0, 1), default=0.95
            One level, or several (MAPIE-style).
        interpolate : bool, default=False
            ``False``: bin-edge interval (the paper's 95CI, conservative); ``True``:
            quantiles of the piecewise-uniform density (see
            :meth:`BinnedDistribution.interval`).

        Returns
        -------
        lo, hi : ndarray of shape (n_samples,) for one level, (n_samples, n_levels) for a
            list or array of levels; target units.
        """
        levels = check_confidence_level(confidence_level)
        return self.predict_distribution(X).interval(levels, interpolate=interpolate)

    def predict_uncertainty(self, X):
        """Prediction with its data uncertainty; no model uncertainty (use NUQ/meta).

        Returns
        -------
        UncertaintyDecomposition
            ``mean`` (n_samples,): the ``point_estimate`` (as ``predict``); ``data``: its
            expected squared error under the PMF, the PMF variance for the mean (target
            units squared); ``model=None``.
        """
        point, risk = self._point_and_risk(self.predict_distribution(X))
        return UncertaintyDecomposition(mean=point, data=risk)

    def transform(self, X):
        """Embeddings: the logits, or the penultimate activations (``embedding``).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        ndarray of shape (n_samples, n_bins) or (n_samples, embedding width), float32
        """
        if self.embedding not in _EMBEDDINGS:
            raise ValueError(f"embedding must be one of {_EMBEDDINGS}, got {self.embedding!r}")
        return self._outputs(X, what=self.embedding).astype(np.float32)

    def get_feature_names_out(self, input_features=None):
        """Names of the ``transform`` outputs: ``ordinaldistributionregressor0``, ...

        Parameters
        ----------
        input_features : array-like of str or None
            Checked as scikit-learn's transformers do: its length against
            ``n_features_in_`` and, when fitted on named columns, the names against
            ``feature_names_in_``; not used otherwise.

        Returns
        -------
        ndarray of str
        """
        check_is_fitted(self, "module_")
        if input_features is not None or hasattr(self, "feature_names_in_"):
            _check_feature_names_in(self, input_features)
        if self.embedding == "logits":
            width = self.n_bins
        else:
            self.module_.eval()
            with torch.no_grad():
                width = _penultimate(self.module_, torch.zeros(1, self.n_features_in_)).shape[1]
        prefix = type(self).__name__.lower()
        return np.asarray([f"{prefix}{i}" for i in range(width)], dtype=object)


def _penultimate(module, x):
    """Input of the last layer: ``module.embed(x)`` or the last leaf submodule's input."""
    if hasattr(module, "embed"):
        return module.embed(x)
    leaves = [m for m in module.modules() if next(m.children(), None) is None and m is not module]
    if not leaves:
        raise ValueError("embedding='penultimate' needs a module with submodules or an embed method")
    captured = {}

    def hook(_, inputs):
        captured["x"] = inputs[0]

    handle = leaves[-1].register_forward_pre_hook(hook)
    try:
        module(x)
    finally:
        handle.remove()
    return captured["x"]
