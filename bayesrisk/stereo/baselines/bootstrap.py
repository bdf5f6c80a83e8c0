"""Bootstrap and deep ensembles of stereo pipelines.

:class:`StereoBootstrapEnsemble` fine-tunes members from a base network on wild-bootstrap
pseudo-targets (:class:`WildBootstrapTargets`) or with multiplier-bootstrap loss weights
(:class:`MultiplierWeights`), or trains independent members; its decomposition is the core
:func:`bayesrisk.baselines.combine_members`: data = mean of the members' data maps, model =
variance of their means.
"""
from __future__ import annotations

import time

import numpy as np
import torch
from sklearn.base import clone
from torch.utils.data import Dataset

from ...baselines import combine_members, member_seeds
from ...pmf import pmf_interval
from ..evaluation import StereoEvaluation, evaluate_predictor
from ..prediction import StereoPrediction

__all__ = ["WildBootstrapTargets", "MultiplierWeights", "StereoBootstrapEnsemble"]


class WildBootstrapTargets(Dataset):
    """Replace the ground truth by wild-bootstrap pseudo-targets ``y_hat + v * r``.

    ``y_hat`` is the base pipeline's disparity (computed once per item, cached), ``r = y -
    y_hat`` on valid pixels and ``v`` i.i.d. per pixel, Rademacher or N(0, 1), seeded by
    ``(seed, index)``. The ``valid`` mask is kept; pseudo-targets are clipped to
    ``[0.01, max_disp - 0.01]`` px so that they stay inside the bins.
    """

    def __init__(self, dataset, base, seed=0, distribution="rademacher"):
        if distribution not in ("rademacher", "normal"):
            raise ValueError(f"distribution must be 'rademacher' or 'normal', got {distribution!r}")
        self.dataset, self.base, self.seed, self.distribution = dataset, base, int(seed), distribution
        self._cache = {}

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        sample = dict(self.dataset[index])
        if index not in self._cache:
            pred = self.base.predict(sample["left"], sample["right"])
            self._cache[index] = torch.from_numpy(np.asarray(pred.disparity, dtype=np.float32))
        y_hat = self._cache[index]
        y, valid = sample["disparity"].float(), sample["valid"]
        rng = np.random.default_rng([self.seed, int(index)])
        shape = tuple(y.shape)
        v = rng.choice(np.array([-1.0, 1.0], np.float32), size=shape) if self.distribution == "rademacher" \
            else rng.standard_normal(shape).astype(np.float32)
        pseudo = y_hat + torch.from_numpy(v) * (y - y_hat)
        hi = float(self.base.max_disp) - 0.01
        sample["disparity"] = torch.where(valid, pseudo.clamp(0.01, hi), y)
        return sample


class MultiplierWeights(Dataset):
    """Add a multiplier-bootstrap loss ``weight`` map, i.i.d. Exp(1) (mean 1, variance 1).

    ``per="pixel"`` draws one weight per pixel, ``per="image"`` one per item, seeded by
    ``(seed, index)`` so that a member sees the same weights in every epoch.
    """

    def __init__(self, dataset, seed=0, per="pixel"):
        if per not in ("pixel", "image"):
            raise ValueError(f"per must be 'pixel' or 'image', got {per!r}")
        self.dataset, self.seed, self.per = dataset, int(seed), per

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        sample = dict(self.dataset[index])
        rng = np.random.default_rng([self.seed, int(index)])
        shape = tuple(sample["left"].shape[-2:])
        if self.per == "pixel":
            weight = rng.exponential(1.0, size=shape).astype(np.float32)
        else:
            weight = np.full(shape, rng.exponential(1.0), dtype=np.float32)
        sample["weight"] = torch.from_numpy(weight)
        return sample


class StereoBootstrapEnsemble:
    """Bootstrap (or independent) ensemble of stereo pipelines.

    Parameters
    ----------
    base : StereoUncertaintyPipeline
        Configuration of the base network and the members (cloned). Its
        ``data_uncertainty`` chooses the members' data maps; members never fit NUQ.
    n_members : int, default=4
    kind : {"wild", "multiplier", "ensemble"}, default="wild"
        "wild"/"multiplier": train the base, then fine-tune ``n_members`` copies from its
        weights for ``finetune_epochs`` on wild pseudo-targets or with Exp(1) loss weights.
        "ensemble": ``n_members`` independent trainings with different seeds (no base).
    finetune_epochs : int, default=1
    finetune_lr : float or None, default=None
        Learning rate of the fine-tuning (None: the base's ``lr``).
    weight_per : {"pixel", "image"}, default="pixel"
        Multiplier weights per pixel or per image.
    wild_distribution : {"rademacher", "normal"}, default="rademacher"
    random_state : int, default=0

    Attributes
    ----------
    base_ : fitted base pipeline (the first member for "ensemble")
    members_ : list of fitted pipelines
    fit_seconds_ : float, wall time of :meth:`fit` (base included)
    """

    def __init__(self, base, n_members=4, kind="wild", finetune_epochs=1, finetune_lr=None, weight_per="pixel",
                 wild_distribution="rademacher", random_state=0):
        self.base, self.n_members, self.kind = base, n_members, kind
        self.finetune_lr = finetune_lr
        self.finetune_epochs, self.weight_per = finetune_epochs, weight_per
        self.wild_distribution, self.random_state = wild_distribution, random_state

    def fit(self, dataset, *, base=None):
        """Train the base (unless a fitted ``base`` pipeline is given) and the members."""
        if self.kind not in ("wild", "multiplier", "ensemble"):
            raise ValueError(f"kind must be 'wild', 'multiplier' or 'ensemble', got {self.kind!r}")
        if int(self.n_members) < 2:
            raise ValueError(f"n_members must be >= 2, got {self.n_members}")
        t0 = time.perf_counter()
        seeds = member_seeds(self.random_state, int(self.n_members) + 1)
        template = clone(self.base).set_params(model_uncertainty=None)
        self.members_ = []
        if self.kind == "ensemble":
            for s in seeds[: int(self.n_members)]:
                self.members_.append(clone(template).set_params(random_state=s).fit(dataset))
            self.base_ = self.members_[0]
        else:
            self.base_ = base if base is not None else clone(template).set_params(random_state=seeds[-1]).fit(dataset)
            state = {k: v.detach().clone() for k, v in self.base_.model_.state_dict().items()}
            for s in seeds[: int(self.n_members)]:
                wrapped = (WildBootstrapTargets(dataset, self.base_, s, self.wild_distribution) if self.kind == "wild"
                           else MultiplierWeights(dataset, s, self.weight_per))
                member = clone(template).set_params(random_state=s, epochs=int(self.finetune_epochs),
                                                    lr_decay_epochs=())
                if self.finetune_lr is not None:
                    member.set_params(lr=float(self.finetune_lr))
                self.members_.append(member.fit(wrapped, initial_state_dict=state))
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def set_data_uncertainty(self, kind):
        """Switch the members' data map ("variance", "entropy", "confidence") without refitting."""
        for m in self.members_:
            m.set_params(data_uncertainty=kind)
        return self

    @torch.no_grad()
    def predict(self, left, right, *, confidence_level=0.95) -> StereoPrediction:
        """Mean of the members' means (px), mean of their data maps, variance of their means
        (px**2) (:func:`~bayesrisk.baselines.combine_members`, in float64, returned as float32);
        the interval is the central interval of the members' mixture PMF."""
        preds = [m.predict(left, right, return_pmf=True) for m in self.members_]
        res = combine_members([p.disparity for p in preds], [p.data_uncertainty for p in preds])
        mix = np.mean([p.pmf for p in preds], axis=0)
        k_axis = 0 if mix.ndim == 3 else 1
        edges = torch.as_tensor(self.members_[0].bin_edges_, dtype=torch.float32)
        lo, hi = pmf_interval(torch.log(torch.from_numpy(mix).clamp_min(1e-30)), edges, confidence_level, dim=k_axis)
        f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
        return StereoPrediction(disparity=f32(res.mean), data_uncertainty=f32(res.data),
                                model_uncertainty=f32(res.model), lower=f32(lo.numpy()), upper=f32(hi.numpy()),
                                confidence_level=float(confidence_level))

    def evaluate(self, dataset) -> StereoEvaluation:
        """Per-image metrics (:func:`~bayesrisk.stereo.evaluation.evaluate_maps`)."""
        return evaluate_predictor(self.predict, dataset)
