"""Bootstrap ensembles and deep ensembles with the Bayes-risk decomposition.

- wild bootstrap: fit a base model, residuals ``r = y - y_hat``; member ``m`` is fitted on
  pseudo-targets ``y_hat + v_m * r`` with ``v_m`` i.i.d. Rademacher (or N(0, 1)) per sample;
- multiplier bootstrap: member ``m`` is fitted with per-sample loss weights ``w ~ Exp(1)``
  (mean 1, variance 1); estimators whose ``fit`` has no ``sample_weight`` get a weighted
  resample instead (``n`` indices drawn with probabilities ``w / sum(w)``; the Bayesian
  bootstrap);
- pairs bootstrap: member ``m`` is fitted on ``n`` pairs drawn with replacement;
- deep ensemble: ``M`` fits of the same estimator with different seeds on the same data.

Data = mean of the members' data variances, model = variance of their means
(:mod:`bayesrisk.baselines._ensemble`).
"""
from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, MetaEstimatorMixin, RegressorMixin, clone
from sklearn.utils.validation import check_is_fitted, has_fit_parameter, validate_data

from .._validation import RANDOM_STATE, Constraint, Interval, StrOptions, validate_params
from ._ensemble import EnsembleUncertaintyMixin, _accepts, member_moments, member_seeds, set_seed

__all__ = ["BootstrapRegressor", "DeepEnsembleRegressor"]

_KINDS = ("wild", "multiplier", "pairs")
_WILD = ("rademacher", "normal")
_DATA = ("auto", "members", "residual")  # or None


def _default_estimator():
    from ..ordinal import OrdinalDistributionRegressor

    return OrdinalDistributionRegressor(n_bins=32, max_epochs=50)


class _MemberEnsemble(EnsembleUncertaintyMixin, MetaEstimatorMixin, RegressorMixin, BaseEstimator):
    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        tags.target_tags.single_output = True
        return tags

    _param_constraints = {
        "estimator": [None, Constraint(lambda v: hasattr(v, "fit") and hasattr(v, "predict"),
                                       "an estimator with fit and predict")],
        "n_estimators": [Interval("int", 2, None)],
        "data_uncertainty": [StrOptions(_DATA), None],
        "random_state": RANDOM_STATE,
    }

    def _member_outputs(self, X):
        check_is_fitted(self, "estimators_")
        X = validate_data(self, X, reset=False)
        outs = [member_moments(est, X) for est in self.estimators_]
        means = np.stack([m for m, _ in outs])
        datas = None if any(d is None for _, d in outs) else np.stack([d for _, d in outs])
        return means, datas


class BootstrapRegressor(_MemberEnsemble):
    """Wild, multiplier or pairs bootstrap ensemble of any regressor.

    Parameters
    ----------
    estimator : estimator or None, default=None
        The regressor to bootstrap (cloned). ``None``: an ``OrdinalDistributionRegressor``
        with 32 bins and 50 epochs. If it has a ``random_state`` parameter, every member
        gets its own seed.
    n_estimators : int, default=10
        Number of members ``M >= 2``.
    kind : {"wild", "multiplier", "pairs"}, default="wild"
        Resampling scheme (module docstring).
    wild_distribution : {"rademacher", "normal"}, default="rademacher"
        Law of the wild multipliers ``v`` (mean 0, variance 1).
    data_uncertainty : {"auto", "members", "residual", None}, default="auto"
        Data variance: the members' mean data variance ("members"; an error if they give
        none), the constant mean squared residual of the base fit ("residual"), "auto"
        (members if available, else residual) or None.
    random_state : int, RandomState or None, default=None
        Seeds the resampling and the members.

    Attributes
    ----------
    estimators_ : list of fitted estimators, length ``n_estimators``
    base_estimator_ : fitted estimator on the original data (wild bootstrap and the residual
        variance), or None for multiplier/pairs with member data variances.
    residual_variance_ : float
        Mean squared residual of the base fit on the training data, units squared (NaN when
        no base fit was needed).
    multiplier_method_ : {"sample_weight", "resample"} or None
        How the multiplier weights were applied.
    n_features_in_ : int

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.linear_model import Ridge
    >>> from bayesrisk.baselines import BootstrapRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(100, 2)); y = X[:, 0] + 0.1 * rng.normal(size=100)
    >>> bs = BootstrapRegressor(Ridge(), n_estimators=5, kind="wild", random_state=0).fit(X, y)
    >>> res = bs.predict_uncertainty(X[:3])
    >>> res.mean.shape, bool(np.allclose(res.total, res.data + res.model))
    ((3,), True)
    """

    _param_constraints = {
        **_MemberEnsemble._param_constraints,
        "kind": [StrOptions(_KINDS)],
        "wild_distribution": [StrOptions(_WILD)],
    }

    def __init__(self, estimator=None, *, n_estimators=10, kind="wild", wild_distribution="rademacher",
                 data_uncertainty="auto", random_state=None):
        self.estimator = estimator
        self.n_estimators = n_estimators
        self.kind = kind
        self.wild_distribution = wild_distribution
        self.data_uncertainty = data_uncertainty
        self.random_state = random_state

    def fit(self, X, y):
        """Fit the base model (if needed) and the ``n_estimators`` bootstrap members.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        y : array-like of shape (n_samples,)

        Returns
        -------
        self
        """
        validate_params(self)
        X, y = validate_data(self, X, y, y_numeric=True, reset=True, dtype=np.float64)
        template = _default_estimator() if self.estimator is None else self.estimator
        seeds = member_seeds(self.random_state, int(self.n_estimators) + 1)
        rng = np.random.default_rng(seeds[-1])
        n = len(y)
        self.base_estimator_ = None
        self.residual_variance_ = float("nan")
        gives_data = hasattr(template, "predict_uncertainty") or _accepts(template.predict, "return_std")
        need_base = (self.kind == "wild" or self.data_uncertainty == "residual"
                     or (self.data_uncertainty == "auto" and not gives_data))
        if need_base:
            self.base_estimator_ = set_seed(clone(template), seeds[-1]).fit(X, y)
            resid = y - np.asarray(self.base_estimator_.predict(X), dtype=np.float64).ravel()
            self.residual_variance_ = float(np.mean(resid**2))
        self.multiplier_method_ = None
        if self.kind == "multiplier":
            self.multiplier_method_ = "sample_weight" if has_fit_parameter(template, "sample_weight") else "resample"
        self.estimators_ = []
        for m in range(int(self.n_estimators)):
            est = set_seed(clone(template), seeds[m])
            if self.kind == "wild":
                if self.wild_distribution == "rademacher":
                    v = rng.choice(np.array([-1.0, 1.0]), size=n)
                else:
                    v = rng.standard_normal(n)
                est.fit(X, y - resid + v * resid)
            elif self.kind == "multiplier":
                w = rng.exponential(1.0, size=n)
                if self.multiplier_method_ == "sample_weight":
                    est.fit(X, y, sample_weight=w)
                else:
                    idx = rng.choice(n, size=n, replace=True, p=w / w.sum())
                    est.fit(X[idx], y[idx])
            else:
                idx = rng.integers(0, n, size=n)
                est.fit(X[idx], y[idx])
            self.estimators_.append(est)
        return self


class DeepEnsembleRegressor(_MemberEnsemble):
    """``M`` independent fits of one estimator with different seeds (deep ensemble).

    Parameters
    ----------
    estimator : estimator or None, default=None
        Must have a ``random_state`` parameter (otherwise the members would be identical).
        ``None``: an ``OrdinalDistributionRegressor`` with 32 bins and 50 epochs.
    n_estimators : int, default=5
    data_uncertainty : {"auto", "members", "residual", None}, default="auto"
        As in :class:`BootstrapRegressor`; "residual" uses the ensemble mean's mean squared
        training residual.
    random_state : int, RandomState or None, default=None

    Attributes
    ----------
    estimators_ : list of fitted estimators
    residual_variance_ : float, units squared
    n_features_in_ : int

    Examples
    --------
    >>> import numpy as np
    >>> from sklearn.neural_network import MLPRegressor
    >>> from bayesrisk.baselines import DeepEnsembleRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(80, 2)); y = X[:, 0]
    >>> ens = DeepEnsembleRegressor(MLPRegressor(hidden_layer_sizes=(8,), max_iter=50),
    ...                             n_estimators=3, random_state=0)
    >>> ens.fit(X, y).predict_uncertainty(X[:2]).model.shape
    (2,)
    """

    def __init__(self, estimator=None, *, n_estimators=5, data_uncertainty="auto", random_state=None):
        self.estimator = estimator
        self.n_estimators = n_estimators
        self.data_uncertainty = data_uncertainty
        self.random_state = random_state

    def fit(self, X, y):
        """Fit the ``n_estimators`` members on ``(X, y)`` with their own seeds.

        Returns
        -------
        self
        """
        validate_params(self)
        X, y = validate_data(self, X, y, y_numeric=True, reset=True, dtype=np.float64)
        template = _default_estimator() if self.estimator is None else self.estimator
        if "random_state" not in template.get_params(deep=False):
            raise ValueError(f"{type(template).__name__} has no random_state parameter: its members would be identical")
        seeds = member_seeds(self.random_state, int(self.n_estimators))
        self.estimators_ = [set_seed(clone(template), s).fit(X, y) for s in seeds]
        means = np.stack([np.asarray(e.predict(X), dtype=np.float64).ravel() for e in self.estimators_])
        self.residual_variance_ = float(np.mean((y - means.mean(axis=0)) ** 2))
        return self
