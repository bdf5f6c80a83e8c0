"""Risk scales and the split-conformal rank: the building blocks of every calibration (private
home; the public names are those of :mod:`bayesrisk.calibration`).

:func:`fit_risk_scales` fits non-negative scales of variance parts to squared errors by the
Gaussian likelihood (with a likelihood-ratio test that drops a part carrying no information);
:func:`conformal_rank` gives the rank of the split-conformal quantile. Both serve the tabular
:class:`~bayesrisk.calibration.CalibratedUncertaintyRegressor` and the stereo pipeline's
calibration (:mod:`bayesrisk.stereo.calibration`), which imports them from here without the
meta-estimators (docs/algorithms.md §3b).
"""
from __future__ import annotations

import warnings

import numpy as np
from scipy.optimize import minimize
from scipy.stats import chi2

__all__ = ["fit_risk_scales", "conformal_rank", "InfiniteIntervalWarning"]

#: relative floor on the variances (w.r.t. their calibration mean) so a zero variance never
#: turns a finite error into an infinite score or likelihood
_REL_FLOOR = 1e-12


class InfiniteIntervalWarning(UserWarning):
    """Too few calibration samples for the requested level: the interval is ``(-inf, inf)``."""


def conformal_rank(n, confidence_level):
    """Rank ``k = ceil((n + 1) c)`` of the split-conformal quantile among ``n`` scores.

    The ``k``-th smallest calibration score ``q`` gives ``P(s_new <= q) >= c`` for an
    exchangeable new score (Vovk et al. 2005; Lei et al. 2018). ``k > n`` means that no
    finite quantile has that guarantee (the interval is the whole line).

    Parameters
    ----------
    n : int
        Number of calibration scores.
    confidence_level : float in (0, 1)

    Returns
    -------
    int

    Examples
    --------
    >>> conformal_rank(99, 0.9), conformal_rank(10, 0.95)
    (90, 11)
    """
    # round first: (n + 1) * c = 90.00000000000001 must give 90, not 91
    return int(np.ceil(np.round((n + 1) * float(confidence_level), 9)))


def _gaussian_nll(c, Z, e2):
    """Per-sample Gaussian NLL of ``e ~ N(0, Z c)`` and its gradient in ``c``."""
    v = np.maximum(Z @ c, _REL_FLOOR)
    r = e2 / v
    value = 0.5 * (np.log(2 * np.pi) + np.mean(np.log(v) + r))
    grad = 0.5 * np.mean(Z * ((1.0 - r) / v)[:, None], axis=0)
    return value, grad


def _fit_subset(Z, e2, cols):
    """Maximum-likelihood ``c >= 0`` on the columns ``cols`` of ``Z``: L-BFGS-B from every
    single-column solution (closed form, ``mean(e2 / z_j)``) and from their average."""
    Zs = Z[:, cols]
    singles = [np.mean(e2 / np.maximum(Zs[:, j], _REL_FLOOR)) for j in range(len(cols))]
    starts = [np.eye(len(cols))[j] * singles[j] for j in range(len(cols))]
    if len(cols) > 1:
        starts.append(np.full(len(cols), np.mean(singles) / len(cols)))
    best = None
    for x0 in starts:
        if len(cols) == 1:
            c = x0
        else:
            opt = minimize(_gaussian_nll, x0, args=(Zs, e2), jac=True, method="L-BFGS-B",
                           bounds=[(0.0, None)] * len(cols))
            c = np.maximum(opt.x, 0.0)
        value = _gaussian_nll(c, Zs, e2)[0]
        if best is None or value < best[0]:
            best = (value, c)
    return best


def fit_risk_scales(parts, sq_err, test_level=0.05):
    """Non-negative scales ``c_j`` such that ``sum_j c_j parts[:, j]`` fits ``E[e^2 | x]``.

    The scales maximise the Gaussian likelihood of the errors, ``e_i ~ N(0, v_i)`` with
    ``v_i = sum_j c_j u_ij`` (bound-constrained L-BFGS-B from several starts; with one
    part the optimum ``mean(e^2 / u)`` is closed form). The parts are divided by their
    calibration means and the squared errors by theirs first, so the absolute scale of a
    part (``tau^2 = 1e-35`` or ``1e3``) does not matter.

    Why the likelihood and not least squares on ``e^2``: ``e^2`` is a one-sample estimate of
    a variance with a standard deviation of ``sqrt(2)`` times its mean, so least squares is
    dominated by the largest errors; the Gaussian likelihood weighs each error relative to
    its predicted variance (it is the proper scoring rule of the predicted variance).

    A part is dropped (its scale set to exactly 0) when the likelihood-ratio test of keeping
    it is not significant at ``test_level``: backward elimination, each round removing the
    part whose removal costs least, while ``2 n (NLL_without - NLL_with)`` stays below the
    boundary critical value ``chi2_1.ppf(1 - 2 test_level)`` (2.71 at 5 %; the null of a
    scale on its bound 0 is ``0.5 chi2_0 + 0.5 chi2_1``). At least one part stays.

    Parameters
    ----------
    parts : ndarray of shape (n_samples, n_parts)
        Variances (target units squared), e.g. columns ``U_d``, ``tau^2`` and ones.
    sq_err : ndarray of shape (n_samples,)
        Squared errors on data the model was not fitted on (units squared).
    test_level : float in (0, 0.5) or None, default=0.05
        Level of the test that keeps a part; ``None`` keeps the likelihood optimum.

    Returns
    -------
    scales : ndarray of shape (n_parts,), >= 0
        ``parts @ scales`` is the calibrated variance (units squared).
    info : dict
        ``nll`` (per-sample NLL of the chosen fit, nats), ``nll_all`` (all parts),
        ``nll_without`` (per part: the NLL of the full fit refitted without it; NaN for a
        single part), ``kept`` (list of bool).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> u = rng.uniform(0.5, 2.0, size=(2000, 2))
    >>> e2 = (rng.normal(size=2000) ** 2) * (3.0 * u[:, 0])   # only the first part matters
    >>> scales, info = fit_risk_scales(u, e2)
    >>> bool(abs(scales[0] - 3.0) < 0.4), float(scales[1]), info["kept"]
    (True, 0.0, [True, False])
    """
    parts = np.asarray(parts, dtype=np.float64)
    sq_err = np.asarray(sq_err, dtype=np.float64)
    n, m = parts.shape
    means = parts.mean(axis=0)
    scales = np.zeros(m)
    info = {"nll": np.nan, "nll_all": np.nan, "nll_without": [np.nan] * m, "kept": [False] * m}
    active = [j for j in range(m) if means[j] > 0]
    if not active:
        raise ValueError(
            "the base estimator's variances are zero on every calibration sample: there is "
            "no uncertainty to calibrate"
        )
    e_unit = float(np.mean(sq_err))
    if not e_unit > 0:
        # a perfect fit on the calibration data: nothing to scale (all scores are 0)
        info.update(nll=-np.inf, nll_all=-np.inf, kept=[j in active for j in range(m)])
        return scales, info
    Z = parts[:, active] / means[active]
    e2 = sq_err / e_unit
    kept = list(range(len(active)))
    nll, c = _fit_subset(Z, e2, kept)
    info["nll_all"] = nll
    if len(kept) > 1:
        for pos in kept:
            info["nll_without"][active[pos]] = _fit_subset(Z, e2, [k for k in kept if k != pos])[0]
    if test_level is not None:
        crit = chi2.ppf(1 - 2 * float(test_level), df=1)
        while len(kept) > 1:
            trials = [(_fit_subset(Z, e2, [k for k in kept if k != pos]), pos) for pos in kept]
            (nll_drop, c_drop), pos = min(trials, key=lambda t: t[0][0])
            if 2 * n * (nll_drop - nll) >= crit:
                break
            kept.remove(pos)
            nll, c = nll_drop, c_drop
    for value, pos in zip(c, kept):
        scales[active[pos]] = value * e_unit / means[active[pos]]
    # the NLL in the units of the errors (the fit used e^2 / e_unit)
    shift = 0.5 * np.log(e_unit)
    info["nll"] = float(nll + shift)
    info["nll_all"] = float(info["nll_all"] + shift)
    info["nll_without"] = [v + shift for v in info["nll_without"]]
    info["kept"] = [bool(scales[j] > 0) for j in range(m)]
    return scales, info


def _warn_infinite(n, level, interval="(-inf, inf)"):
    warnings.warn(
        f"{n} calibration samples are too few for confidence_level={level}: the conformal "
        f"quantile needs ceil((n + 1) * level) <= n, i.e. n >= {int(np.ceil(level / (1 - level)))}"
        f"; the interval is {interval}",
        InfiniteIntervalWarning,
        stacklevel=3,
    )
