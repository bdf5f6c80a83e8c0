"""Domain-shift report: is this image (batch) unlike the data the model was trained on?

For every image (or batch of samples) we summarise its model-uncertainty map ``tau^2`` by a
few statistics (mean and upper percentiles) and compare each with the distribution of the
same statistic over *reference* images from the training domain (held-out images of the
training distribution are best; training images themselves score a little low because
NUQ has seen their pixels). The comparison is scale-free: a percentile rank among the
reference images, a z-score of the *logarithm* of the statistic (a constant factor in
``tau^2`` cancels), and the share of the image's values above the reference's pooled
upper quantile. A pair whose statistics lie above (nearly) all reference images is flagged
as out of the training domain; with ``alternative="two-sided"`` also one whose statistics lie
below (nearly) all of them (an image far *more* familiar or certain than any in-domain image,
e.g. a random-dot stereogram, is unlike them too).

Several quantities of the same images (say ``tau^2`` and the data uncertainty, which catch
different kinds of shift) combine in :class:`CombinedShiftReference`: each quantity's score
becomes a Gaussian tail probability against its reference, and a pair is as shifted as its
most extreme quantity (Bonferroni-corrected), so one quantity that sees nothing does not
dilute another that sees the shift.

``ShiftReference`` is torch-free; :mod:`bayesrisk.stereo.tools` builds one from a
fitted :class:`~bayesrisk.stereo.StereoUncertaintyPipeline`.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy.stats import norm
from sklearn.base import BaseEstimator
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_is_fitted

from .._validation import RANDOM_STATE, Checked, Constraint, Interval, StrOptions, validate_params

__all__ = ["batch_statistics", "ShiftReference", "ShiftReport", "CombinedShiftReference", "combine_shift_reports"]

_TINY = 1e-300
#: floor of the reference's log-statistic spread (1 %): keeps z finite for identical references
_MIN_LOG_STD = 0.01
#: floor of the spread of the reference images' own scores (standardized scores at most 10x the score)
_MIN_SCORE_STD = 0.1


def _as_batches(values, groups=None, masks=None, *, allow_inf=True) -> list:
    """A list of flat float64 arrays, one per image/batch (no NaN, no negative values; no
    infinite ones unless ``allow_inf``)."""
    if groups is not None:
        arr = np.asarray(values, dtype=np.float64).ravel()
        g = np.asarray(groups).ravel()
        if g.shape != arr.shape:
            raise ValueError(f"groups has {g.size} entries, values has {arr.size}")
        if masks is not None:
            raise ValueError("pass masks only with a list (or batch array) of maps, not with groups")
        labels = np.unique(g)
        batches = [arr[g == lab] for lab in labels]
    else:
        if isinstance(values, np.ndarray) or np.isscalar(values):
            arr = np.asarray(values, dtype=np.float64)
            if arr.ndim < 2:
                raise ValueError(
                    "values must be a list of per-image arrays, a (B, ...) batch of maps, or a "
                    f"1-D array with groups; got an array of shape {arr.shape} without groups"
                )
            values = list(arr)
        values = list(values)
        if masks is not None:
            masks = list(masks)
            if len(masks) != len(values):
                raise ValueError(f"{len(masks)} masks for {len(values)} images")
        batches = []
        for i, v in enumerate(values):
            a = np.asarray(v, dtype=np.float64)
            if masks is not None and masks[i] is not None:
                m = np.asarray(masks[i], dtype=bool)
                if m.shape != a.shape:
                    raise ValueError(f"mask {i} has shape {m.shape}, image {i} has shape {a.shape}")
                a = a[m]
            batches.append(a.ravel())
    if not batches:
        raise ValueError("no images/batches given")
    for i, b in enumerate(batches):
        if b.size == 0:
            raise ValueError(f"image/batch {i} has no values")
        if np.any(np.isnan(b)) or np.any(b < 0):
            raise ValueError(f"image/batch {i} has NaN or negative uncertainty values")
        if not allow_inf and np.isinf(b).any():
            raise ValueError(
                f"reference image/batch {i} has {int(np.isinf(b).sum())} infinite values (e.g. NUQ with "
                "prior_count=0 far from the data): a reference needs finite statistics; drop those "
                "values (masks=) or use prior_count > 0")
    return batches


#: a significance level (the flag's false-alarm rate on in-domain images)
_TEST_LEVEL = Interval("real", 0, 1, closed="neither")


def _check_percentiles(percentiles) -> tuple:
    """``percentiles`` as a tuple of floats in (0, 100), or a clear error."""
    if isinstance(percentiles, (str, bytes)) or not np.iterable(percentiles):
        raise ValueError(f"percentiles must be a sequence of numbers in (0, 100), got {percentiles!r}")
    try:
        pcts = tuple(float(p) for p in percentiles)
    except (TypeError, ValueError):
        raise ValueError(f"percentiles must be a sequence of numbers in (0, 100), got {percentiles!r}") from None
    if any(not 0 < p < 100 for p in pcts):
        raise ValueError(f"percentiles must lie in (0, 100), got {percentiles!r}")
    return pcts


def batch_statistics(values, *, groups=None, masks=None, percentiles=(90, 99)):
    """Mean and upper percentiles of the uncertainty of each image/batch.

    Parameters
    ----------
    values : list of array-like, array of shape (B, ...), or 1-D array with ``groups``
        Non-negative uncertainty (e.g. ``tau^2`` maps, px**2), one entry per image.
    groups : array-like of shape (n,), optional
        Batch label of every value of a 1-D ``values``.
    masks : list of bool arrays, optional
        Valid pixels of each image.
    percentiles : sequence of float in (0, 100), default=(90, 99)

    Returns
    -------
    stats : ndarray of shape (n_batches, 1 + len(percentiles))
        Columns: mean, then the percentiles, units of ``values``.
    names : list of str
        ``["mean", "p90", "p99"]`` by default.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.tools.shift import batch_statistics
    >>> stats, names = batch_statistics([np.arange(101.0)], percentiles=(90,))
    >>> names, stats.tolist()
    (['mean', 'p90'], [[50.0, 90.0]])
    """
    pcts = _check_percentiles(percentiles)
    batches = _as_batches(values, groups, masks)
    big = np.finfo(np.float64).max  # inf values: percentiles between them stay huge, never inf - inf = NaN
    stats = np.array([[b.mean(), *np.percentile(np.minimum(b, big), pcts)] if pcts else [b.mean()]
                      for b in batches])
    return stats, ["mean", *(f"p{p:g}" for p in pcts)]


@dataclass(frozen=True)
class ShiftReport:
    """Shift statistics of a set of images/batches against a :class:`ShiftReference`.

    Attributes
    ----------
    names : list of str
        Image names (or indices as strings).
    statistic_names : list of str
        E.g. ``["mean", "p90", "p99"]``.
    statistics : ndarray of shape (n, n_stats)
        The images' statistics, units of the uncertainty.
    percentile : ndarray of shape (n, n_stats)
        Share (%) of the reference images with a smaller statistic (ties half): 50 is
        typical, 100 means above every reference image.
    zscore : ndarray of shape (n, n_stats)
        ``(log stat - mean log ref) / std log ref``.
    exceed_fraction : ndarray of shape (n,)
        Share of the image's values above the reference's pooled ``pixel_quantile``
        (about ``1 - pixel_quantile`` in domain).
    score : ndarray of shape (n,)
        The shift score: mean z-score over the statistics (larger = more unlike the
        training data; ``alternative="two-sided"``: its absolute value); use it to rank or
        threshold images. A combined report (:func:`combine_shift_reports`): the largest
        standardized score over the quantities.
    flagged : ndarray of bool, shape (n,)
        Some statistic lies at or above the reference's ``flag_percentile`` (two-sided: or at
        or below ``100 - flag_percentile``; combined: the Bonferroni ``tail_probability`` is
        at most ``test_level``).
    score_std : float or None
        Std s of the reference images' own scores (None for a combined report, whose score
        is already standardized).
    tail_probability : ndarray of shape (n,) or None
        One-sided Gaussian tail ``P(Z > score / s)`` (two-sided: ``P(|Z| > score / s)``):
        about uniform on in-domain images, small when shifted (combined: the Bonferroni bound
        ``min(1, m * smallest tail)`` over the m quantities).
    statistic_quantities : list of str or None
        What each statistic column summarises, for a combined report (None: ``quantity``).
    inconclusive : ndarray of bool, shape (n,), or None
        Every statistic lies at or below the reference's ``100 - flag_percentile`` percentile:
        the image is *less* uncertain than (nearly) every reference image, which happens
        when the reference sits near the ceiling of the quantity (a prior-dominated
        ``tau^2``) or for a degenerate input (a constant image). The score cannot separate
        there: no verdict either way (``flagged`` is False, the summary says so). Never set
        with ``alternative="two-sided"``, which flags such an image.
    alternative : {"greater", "two-sided"}
        The reference's ``alternative``.
    """

    names: list
    statistic_names: list
    statistics: np.ndarray
    percentile: np.ndarray
    zscore: np.ndarray
    exceed_fraction: np.ndarray
    score: np.ndarray
    flagged: np.ndarray
    pixel_quantile: float
    n_reference: int
    quantity: str = "tau^2"
    score_std: float | None = None
    tail_probability: np.ndarray | None = None
    statistic_quantities: list | None = None
    inconclusive: np.ndarray | None = None
    alternative: str = "greater"

    def __len__(self) -> int:
        return len(self.names)

    def summary_line(self, i=0) -> str:
        """One human-readable line about image ``i``."""
        p = self.percentile[i]
        two_sided = self.alternative == "two-sided"
        j = int(np.argmax(np.abs(p - 50.0) if two_sided else p))
        verdict = ("UNLIKE the training data" if self.flagged[i] else
                   "NO VERDICT (below every reference image: the score cannot separate here)"
                   if self._inconclusive(i) else "within the training range")
        quantity = self.quantity if self.statistic_quantities is None else self.statistic_quantities[j]
        where = (f"below {100.0 - p[j]:.0f}%" if two_sided and p[j] < 50.0 else f"above {p[j]:.0f}%")
        return (f"shift {self.names[i]}: {self.statistic_names[j]} {quantity} {where} "
                f"of {self.n_reference} reference images "
                f"(score {self.score[i]:+.2f}), {100 * self.exceed_fraction[i]:.1f}% of its values above "
                f"the reference {100 * self.pixel_quantile:g}th percentile: {verdict}")

    def _inconclusive(self, i) -> bool:
        return self.inconclusive is not None and bool(self.inconclusive[i])

    def to_markdown(self) -> str:
        """Markdown table: one row per image ("shifted": yes, no, or "no verdict")."""
        quantities = self.statistic_quantities
        head = ["image", *(f"{s} %ile" if quantities is None else f"{q} {s} %ile"
                           for q, s in zip(quantities or self.statistic_names, self.statistic_names)),
                "> ref q (%)", "score", "shifted"]
        rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for i, name in enumerate(self.names):
            cells = [str(name), *(f"{p:.0f}" for p in self.percentile[i]),
                     f"{100 * self.exceed_fraction[i]:.1f}", f"{self.score[i]:+.2f}",
                     "yes" if self.flagged[i] else "no verdict" if self._inconclusive(i) else "no"]
            rows.append("| " + " | ".join(cells) + " |")
        return "\n".join(rows)


class ShiftReference(BaseEstimator):
    """Distribution of per-image uncertainty statistics over in-domain reference images.

    Parameters
    ----------
    percentiles : sequence of float, default=(90, 99)
        Upper percentiles of each image's uncertainty used besides its mean.
    pixel_quantile : float in (0, 1), default=0.99
        Quantile of the pooled reference values for ``exceed_fraction``.
    flag_percentile : float in (0, 100], default=99
        An image is flagged when a statistic's percentile rank reaches it.
    max_pooled : int >= 1, default=200_000
        Reference values kept (uniform subsample) for the pooled quantile.
    random_state : int, RandomState or None, default=None
        Subsampling of the pooled values (above ``max_pooled`` only); pass an int for a
        reproducible ``pixel_threshold_``.
    quantity : str, default="tau^2"
        Name of what the values measure, for the report's text only (any non-negative
        per-pixel quantity works: e.g. the distance to the nearest training embedding,
        :meth:`bayesrisk.nuq.NUQKernelRegressor.neighbor_distance`).
    alternative : {"greater", "two-sided"}, default="greater"
        "greater": an image is shifted when its statistics lie above the reference images'
        (more uncertain, farther from the training data). "two-sided": also when they lie
        below them: the score is the absolute mean z-score, the tail two-sided, and an image
        below (nearly) every reference image is flagged instead of getting no verdict.

    Attributes
    ----------
    statistics_ : ndarray of shape (n_reference, n_stats)
    statistic_names_ : list of str
    log_mean_, log_std_ : ndarray of shape (n_stats,)
        Mean and std of the log statistics (std floored at 0.01, i.e. 1 %).
    score_std_ : float
        Std of the reference images' own scores (floored at 0.1), the unit of the tail
        probability.
    pixel_threshold_ : float
        ``pixel_quantile`` of the pooled reference values.

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.tools.shift import ShiftReference
    >>> rng = np.random.default_rng(0)
    >>> reference = [rng.gamma(2.0, 1.0, 500) for _ in range(20)]       # in-domain tau^2 maps
    >>> ref = ShiftReference().fit(reference)
    >>> report = ref.score([rng.gamma(2.0, 1.0, 500), rng.gamma(2.0, 5.0, 500)], names=["a", "b"])
    >>> report.flagged.tolist()
    [False, True]
    """

    def __init__(self, percentiles=(90, 99), *, pixel_quantile=0.99, flag_percentile=99.0,
                 max_pooled=200_000, random_state=None, quantity="tau^2", alternative="greater"):
        self.percentiles = percentiles
        self.pixel_quantile = pixel_quantile
        self.flag_percentile = flag_percentile
        self.max_pooled = max_pooled
        self.random_state = random_state
        self.quantity = quantity
        self.alternative = alternative

    _param_constraints = {
        "percentiles": [Checked(_check_percentiles)],
        "pixel_quantile": [Interval("real", 0, 1, closed="neither")],
        "flag_percentile": [Interval("real", 0, 100, closed="right")],
        "max_pooled": [Interval("int", 1, None)],
        "random_state": RANDOM_STATE,
        "quantity": [Constraint(lambda v: isinstance(v, str) and bool(v.strip()),
                                "a non-empty string (a name for the report)")],
        "alternative": [StrOptions({"greater", "two-sided"})],
    }

    def fit(self, values, *, groups=None, masks=None):
        """Store the statistics of the reference images.

        Parameters
        ----------
        values : list of array-like, array of shape (B, ...), or 1-D array with ``groups``
            Uncertainty (``tau^2``) of in-domain images not used for training, ideally;
            at least 2 images (20+ for meaningful percentiles).
        groups, masks : see :func:`batch_statistics`.

        Returns
        -------
        self
        """
        validate_params(self)
        _as_batches(values, groups, masks, allow_inf=False)
        stats, names = batch_statistics(values, groups=groups, masks=masks, percentiles=self.percentiles)
        if len(stats) < 2:
            raise ValueError(f"a shift reference needs at least 2 reference images, got {len(stats)}")
        pooled = np.concatenate(_as_batches(values, groups, masks))
        if len(pooled) > int(self.max_pooled):
            rng = check_random_state(self.random_state)
            pooled = pooled[rng.choice(len(pooled), int(self.max_pooled), replace=False)]
        logs = np.log(np.maximum(stats, _TINY))
        self.statistics_ = stats
        self.statistic_names_ = names
        self.log_mean_ = logs.mean(axis=0)
        self.log_std_ = np.maximum(logs.std(axis=0, ddof=1), _MIN_LOG_STD)
        own = ((logs - self.log_mean_) / self.log_std_).mean(axis=1)
        self.score_std_ = max(float(own.std(ddof=1)), _MIN_SCORE_STD)
        self.pixel_threshold_ = float(np.quantile(pooled, float(self.pixel_quantile)))
        self.n_reference_ = len(stats)
        return self

    def score(self, values, *, groups=None, masks=None, names=None) -> ShiftReport:
        """Shift report of new images against the reference.

        Parameters
        ----------
        values, groups, masks : see :meth:`fit`.
        names : sequence of str, optional
            Image names for the report (default: their indices).

        Returns
        -------
        ShiftReport
        """
        check_is_fitted(self, "statistics_")
        validate_params(self)  # alternative may have been set after fit
        batches = _as_batches(values, groups, masks)
        stats, _ = batch_statistics(batches, percentiles=self.percentiles)
        ref = self.statistics_
        below = (ref[None, :, :] < stats[:, None, :]).sum(axis=1)
        ties = (ref[None, :, :] == stats[:, None, :]).sum(axis=1)
        percentile = 100.0 * (below + 0.5 * ties) / len(ref)
        z = (np.log(np.maximum(stats, _TINY)) - self.log_mean_) / self.log_std_
        score = z.mean(axis=1)
        high = percentile >= float(self.flag_percentile)
        low = percentile <= 100.0 - float(self.flag_percentile)
        if self.alternative == "two-sided":
            score = np.abs(score)
            flagged = (high | low).any(axis=1)
            inconclusive = np.zeros(len(stats), dtype=bool)
            tail = np.minimum(1.0, 2.0 * norm.sf(score / self.score_std_))
        else:
            flagged = high.any(axis=1)
            inconclusive = ~flagged & low.all(axis=1)
            tail = norm.sf(score / self.score_std_)
        exceed = np.array([float(np.mean(b > self.pixel_threshold_)) for b in batches])
        if names is None:
            names = [str(i) for i in range(len(batches))]
        if isinstance(names, (str, bytes)):
            raise ValueError(f"names must be a sequence of image names (a list of str), got the string {names!r}")
        names = [str(n) for n in names]
        if len(names) != len(batches):
            raise ValueError(f"{len(names)} names for {len(batches)} images")
        return ShiftReport(
            names=names, statistic_names=list(self.statistic_names_), statistics=stats,
            percentile=percentile, zscore=z, exceed_fraction=exceed, score=score,
            flagged=flagged, pixel_quantile=float(self.pixel_quantile), n_reference=int(self.n_reference_),
            quantity=str(self.quantity), score_std=self.score_std_, tail_probability=tail,
            inconclusive=inconclusive, alternative=str(self.alternative),
        )


def combine_shift_reports(reports, *, test_level=0.05) -> ShiftReport:
    """One report of the same images from the reports of several quantities: a pair is as
    shifted as its most extreme quantity.

    Each report's score is standardized by its reference's spread (``score / s``, whose
    Gaussian tail is the report's ``tail_probability``); the combined ``score`` is the largest
    standardized score, ``tail_probability`` the Bonferroni bound ``min(1, m * smallest
    tail)``, and a pair is ``flagged`` when that bound is at most ``test_level`` (not when any
    quantity flags it: the union of the per-quantity percentile flags raises the false
    alarms m-fold, 44 % of the in-domain pairs on the shipped model, docs/uncertainty_tools.md
    §4). The statistic columns are concatenated (``statistic_quantities`` says whose),
    ``exceed_fraction`` is the largest.

    Parameters
    ----------
    reports : sequence of ShiftReport
        Of the same images in the same order, each from :meth:`ShiftReference.score`.
    test_level : float in (0, 1), default=0.05
        Significance level of the flag: the share of in-domain pairs flagged, under the
        Gaussian model of the scores.

    Returns
    -------
    ShiftReport
        ``quantity`` reads ``"any of <q1>, <q2>, ..."``.
    """
    reports = list(reports)
    if not reports:
        raise ValueError("combine_shift_reports needs at least one report")
    validate_params(SimpleNamespace(test_level=test_level), {"test_level": [_TEST_LEVEL]})
    names = reports[0].names
    for r in reports[1:]:
        if r.names != names:
            raise ValueError(f"the reports score different images: {r.names[:3]}... vs {names[:3]}...")
    for r in reports:
        if r.score_std is None:
            raise ValueError(f"report of {r.quantity!r} is not a single-quantity report of ShiftReference.score")
    standardized = np.stack([r.score / r.score_std for r in reports])
    tail = np.minimum(1.0, len(reports) * np.min([r.tail_probability for r in reports], axis=0))
    inconclusive = (tail > float(test_level)) & np.all(
        [r.inconclusive if r.inconclusive is not None else np.zeros(len(names), bool) for r in reports], axis=0)
    return ShiftReport(
        names=list(names),
        statistic_names=[s for r in reports for s in r.statistic_names],
        statistics=np.hstack([r.statistics for r in reports]),
        percentile=np.hstack([r.percentile for r in reports]),
        zscore=np.hstack([r.zscore for r in reports]),
        exceed_fraction=np.max([r.exceed_fraction for r in reports], axis=0),
        score=standardized.max(axis=0),
        flagged=tail <= float(test_level),
        pixel_quantile=reports[0].pixel_quantile,
        n_reference=min(r.n_reference for r in reports),
        quantity="any of " + ", ".join(r.quantity for r in reports),
        tail_probability=tail,
        statistic_quantities=[r.quantity for r in reports for _ in r.statistic_names],
        inconclusive=inconclusive,
        alternative="greater" if all(r.alternative == "greater" for r in reports) else "two-sided",
    )


class CombinedShiftReference(BaseEstimator):
    """Shift references of several quantities of the same images, scored together
    (:func:`combine_shift_reports`: as shifted as the most extreme quantity).

    Parameters
    ----------
    quantities : sequence of str, default=("tau^2", "U_d")
        Names of the quantities (keys of the values passed to ``fit`` and ``score``).
    reference_params : dict or None
        Parameters of every :class:`ShiftReference` (not ``quantity``).
    test_level : float in (0, 1), default=0.05
        Significance level of the combined (Bonferroni) flag, as in :func:`combine_shift_reports`.

    Attributes
    ----------
    references_ : dict quantity -> fitted ShiftReference

    Examples
    --------
    >>> import numpy as np
    >>> from bayesrisk.tools.shift import CombinedShiftReference
    >>> rng = np.random.default_rng(0)
    >>> ref = CombinedShiftReference(quantities=("a", "b")).fit(
    ...     {"a": [rng.gamma(2.0, 1.0, 500) for _ in range(20)], "b": [rng.gamma(2.0, 1.0, 500) for _ in range(20)]})
    >>> new = {"a": [rng.gamma(2.0, 1.0, 500)] * 2, "b": [rng.gamma(2.0, 1.0, 500), rng.gamma(2.0, 5.0, 500)]}
    >>> report = ref.score(new)                            # only "b" sees the second image shifted
    >>> report.flagged.tolist()
    [False, True]
    """

    def __init__(self, quantities=("tau^2", "U_d"), *, reference_params=None, test_level=0.05):
        self.quantities = quantities
        self.reference_params = reference_params
        self.test_level = test_level

    _param_constraints = {
        "quantities": [Constraint(lambda v: not isinstance(v, (str, bytes)) and np.iterable(v),
                                  "a sequence of names")],
        "reference_params": [None, dict],
        "test_level": [_TEST_LEVEL],
    }

    @property
    def quantity(self) -> str:
        """The combined report's label, ``"any of <q1>, <q2>, ..."``."""
        return "any of " + ", ".join(str(q) for q in self.quantities)

    def _values(self, values):
        names = [str(q) for q in self.quantities]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"quantities must be distinct names, at least one, got {self.quantities!r}")
        missing = [q for q in names if q not in values]
        if missing:
            raise ValueError(f"values has no {missing} (it has {sorted(values)})")
        return {q: values[q] for q in names}

    def fit(self, values):
        """Fit one :class:`ShiftReference` per quantity.

        Parameters
        ----------
        values : mapping quantity -> per-image values (as :meth:`ShiftReference.fit`)
            Of the same reference images for every quantity.

        Returns
        -------
        self
        """
        validate_params(self)
        params = dict(self.reference_params or {})
        if "quantity" in params:
            raise ValueError("reference_params must not set 'quantity' (it comes from quantities)")
        self.references_ = {q: ShiftReference(**params, quantity=q).fit(v) for q, v in self._values(values).items()}
        return self

    def score(self, values, *, names=None) -> ShiftReport:
        """Combined shift report (:func:`combine_shift_reports`) of new images.

        Parameters
        ----------
        values : mapping quantity -> per-image values, of the same images for every quantity
        names : sequence of str, optional

        Returns
        -------
        ShiftReport
        """
        check_is_fitted(self, "references_")
        values = self._values(values)
        return combine_shift_reports([self.references_[q].score(v, names=names) for q, v in values.items()],
                                     test_level=self.test_level)
