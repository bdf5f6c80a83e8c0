"""MC dropout for :class:`~bayesrisk.ordinal.OrdinalDistributionRegressor`.

``T`` stochastic forward passes with the dropout layers sampling (every other layer in eval
mode); each pass gives a PMF, hence a mean ``mu_t`` and a variance ``v_t``. Data = mean of
``v_t``, model = variance of ``mu_t`` (:mod:`bayesrisk.baselines._ensemble`).
"""
from __future__ import annotations

import numpy as np
import torch
from sklearn.base import BaseEstimator, MetaEstimatorMixin, RegressorMixin, clone
from sklearn.utils.validation import check_is_fitted, validate_data
from torch import nn

from .._validation import RANDOM_STATE, Interval, validate_params
from ..distribution import BinnedDistribution
from ..ordinal import OrdinalDistributionRegressor
from ._ensemble import EnsembleUncertaintyMixin, member_seeds

__all__ = ["MCDropoutRegressor"]


class MCDropoutRegressor(EnsembleUncertaintyMixin, MetaEstimatorMixin, RegressorMixin, BaseEstimator):
    """MC-dropout data/model decomposition of an ordinal distribution regressor.

    Parameters
    ----------
    estimator : OrdinalDistributionRegressor or None, default=None
        Cloned and fitted; its module must contain ``torch.nn.Dropout`` layers (for the
        default MLP: ``dropout > 0``). ``None``: ``OrdinalDistributionRegressor(dropout=0.1)``.
    n_samples : int, default=20
        Stochastic passes ``T >= 2``.
    random_state : int, RandomState instance or None, default=None
        Seeds the dropout masks of the passes (the global torch RNG is left untouched): the
        pass seeds are drawn at ``fit`` (``pass_seeds_``), so a fitted model predicts the
        same masks on every call; ``None`` draws new ones at every fit.

    Attributes
    ----------
    estimator_ : fitted OrdinalDistributionRegressor
    pass_seeds_ : list of int, length ``n_samples``
        The torch seeds of the stochastic passes.
    n_features_in_ : int

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.ordinal import OrdinalDistributionRegressor
    >>> from bayesrisk.baselines import MCDropoutRegressor
    >>> X = np.linspace(-1, 1, 60)[:, None]; y = X[:, 0] ** 2
    >>> odr = OrdinalDistributionRegressor(n_bins=8, dropout=0.2, max_epochs=2, random_state=0)
    >>> mc = MCDropoutRegressor(odr, n_samples=4, random_state=0).fit(X, y)
    >>> bool((mc.predict_uncertainty(X[:3]).model >= 0).all())
    True
    """

    data_uncertainty = "members"
    _param_constraints = {
        "n_samples": [Interval("int", 2, None)],
        "estimator": [None, OrdinalDistributionRegressor],
        "random_state": RANDOM_STATE,
    }

    def __init__(self, estimator=None, *, n_samples=20, random_state=None):
        self.estimator = estimator
        self.n_samples = n_samples
        self.random_state = random_state

    def fit(self, X, y):
        """Fit the ordinal regressor (with its own dropout training).

        Returns
        -------
        self
        """
        validate_params(self)
        template = OrdinalDistributionRegressor(dropout=0.1) if self.estimator is None else self.estimator
        X, y = validate_data(self, X, y, y_numeric=True, reset=True, dtype=np.float64)
        self.estimator_ = clone(template).fit(X, y)
        if not any(isinstance(m, nn.modules.dropout._DropoutNd) for m in self.estimator_.module_.modules()):
            raise ValueError("the fitted module has no dropout layer: pass an estimator with dropout > 0")
        self.pass_seeds_ = member_seeds(self.random_state, int(self.n_samples))
        return self

    def _member_outputs(self, X):
        check_is_fitted(self, "estimator_")
        X = validate_data(self, X, reset=False, dtype=np.float64)
        est = self.estimator_
        module = est.module_
        drops = [m for m in module.modules() if isinstance(m, nn.modules.dropout._DropoutNd)]
        # the regressor's own feature standardisation (its fitted x_mean_/x_scale_)
        Xt = torch.from_numpy(((X - est.x_mean_) / est.x_scale_).astype(np.float32))
        seeds = self.pass_seeds_
        means, datas = [], []
        was_training = module.training
        try:
            module.eval()
            for d in drops:
                d.train()
            with torch.random.fork_rng(devices=[]), torch.no_grad():
                for s in seeds:
                    torch.manual_seed(s)
                    dist = BinnedDistribution.from_logits(module(Xt).numpy(), est.bin_edges_)
                    means.append(dist.mean())
                    datas.append(dist.var(within_bin=est.within_bin_variance))
        finally:
            module.train(was_training)
            module.eval()
        return np.stack(means), np.stack(datas)
