"""Validation helpers shared by the library (one place for each rule).

Estimator parameters, declared (in the style of scikit-learn's ``_parameter_constraints``,
whose helpers are private there: this is a small table of our own):

- an estimator class lists ``_param_constraints = {"name": [constraint, ...]}`` and calls
  :func:`validate_params` at the start of ``fit``; a value passes when it satisfies one of
  its constraints, else :class:`InvalidParameterError` (a ``ValueError`` and a
  ``TypeError``) says ``"{name} must be {what the constraints allow}, got {value!r}"``;
- a constraint is ``None``, ``"boolean"``, ``"callable"``, a class (an instance of it),
  an :class:`Interval`, a :class:`StrOptions`, a :class:`Constraint` (a predicate and its
  description) or a :class:`Checked` (a checker that raises its own error, such as
  :func:`check_device`).

Arguments checked in several places:

- :func:`check_confidence_level`: the ``confidence_level`` argument of every
  ``predict_interval`` -- a float, a numpy float, or a list/array of levels
  (MAPIE-style). The library's output convention: for one level, ``lo, hi`` of shape
  ``(n_samples,)``; for a list or 1-D array of ``L`` levels, ``lo, hi`` of shape
  ``(n_samples, L)``, column ``l`` for level ``l`` (``np.stack([lo, hi], axis=1)`` is
  MAPIE's ``(n_samples, 2, L)`` array).
- :func:`check_tsud_quantile`: the TSUD keep-fraction in (0, 1] (or None: TSUD off).
- :func:`check_device`: a torch device string, checked without importing torch for
  ``"cpu"``.
- :func:`check_meta_input`: X (and y) of a meta-estimator (``BayesRiskRegressor``,
  ``CalibratedUncertaintyRegressor``): checked like ``validate_data``, but a DataFrame reaches
  the wrapped estimator untouched (columns by name, string categoricals), as in scikit-learn's
  own meta-estimators.

Arrays of the metrics (:mod:`bayesrisk.metrics`, :mod:`bayesrisk.tools.selection`):
:func:`as_numeric_array`, :func:`check_same_shape`, :func:`check_mask`,
:func:`select_valid`, :func:`check_no_nan` and :func:`prepare_arrays` (shapes, masks,
NaN/inf and empty selections), :func:`flat_valid_inputs` (the ``y_true, y_pred,
uncertainty`` triple) and :func:`check_fraction` (a coverage or fraction in (0, 1]).
"""
from __future__ import annotations

import numbers

import numpy as np

__all__ = [
    "InvalidParameterError", "Constraint", "Interval", "StrOptions", "Checked", "RANDOM_STATE", "validate_params",
    "check_confidence_level", "check_tsud_quantile", "check_device", "check_meta_input",
    "as_numeric_array", "check_same_shape", "check_mask", "select_valid", "check_no_nan",
    "prepare_arrays",
]


# --------------------------------------------------------------------------- parameters
class InvalidParameterError(ValueError, TypeError):
    """A parameter of the wrong type or value (both a ValueError and a TypeError)."""


class Constraint:
    """Values for which ``test(value)`` is true, described by ``description``."""

    def __init__(self, test, description):
        self.test = test
        self.description = description

    def is_satisfied_by(self, value) -> bool:
        """Whether ``value`` is allowed."""
        return bool(self.test(value))

    def __str__(self) -> str:
        return self.description


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _bound(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


class Interval(Constraint):
    """Integers (``kind="int"``) or real numbers (``kind="real"``; bools never) between
    ``left`` and ``right`` (``None``: unbounded); ``closed`` is "both", "left", "right" or
    "neither"; ``finite=True`` refuses infinities (NaN always fails a bound).

    >>> str(Interval("int", 2, None)), str(Interval("real", 0, 1, closed="right"))
    ('an integer >= 2', 'a number in (0, 1]')
    """

    def __init__(self, kind, left=None, right=None, *, closed="both", finite=False):
        if kind not in ("int", "real") or closed not in ("both", "left", "right", "neither"):
            raise ValueError(f"bad Interval({kind!r}, closed={closed!r})")
        self.kind, self.left, self.right, self.closed, self.finite = kind, left, right, closed, finite
        super().__init__(self._contains, self._describe())

    def _contains(self, value) -> bool:
        if not (_is_int(value) if self.kind == "int" else _is_real(value)):
            return False
        if self.finite and not np.isfinite(value):
            return False
        left_in = self.closed in ("both", "left")
        right_in = self.closed in ("both", "right")
        if self.left is not None and not (value >= self.left if left_in else value > self.left):
            return False
        if self.right is not None and not (value <= self.right if right_in else value < self.right):
            return False
        return True

    def _describe(self) -> str:
        what = "an integer" if self.kind == "int" else ("a finite number" if self.finite else "a number")
        lo, hi = self.left, self.right
        if lo is not None and hi is not None:
            a = "[" if self.closed in ("both", "left") else "("
            b = "]" if self.closed in ("both", "right") else ")"
            return f"{what} in {a}{_bound(lo)}, {_bound(hi)}{b}"
        if lo is not None:
            return f"{what} {'>=' if self.closed in ('both', 'left') else '>'} {_bound(lo)}"
        if hi is not None:
            return f"{what} {'<=' if self.closed in ('both', 'right') else '<'} {_bound(hi)}"
        return what


class StrOptions(Constraint):
    """One of the strings ``options``.

    >>> str(StrOptions(("uniform", "log")))
    "one of ('uniform', 'log')"
    """

    def __init__(self, options):
        self.options = tuple(options)
        super().__init__(lambda v: isinstance(v, str) and v in self.options, f"one of {self.options}")


class Checked(Constraint):
    """Values accepted by ``check(value)``, a checker that raises its own error."""

    def __init__(self, check):
        self.check = check
        super().__init__(lambda v: check(v) or True, getattr(check, "__name__", "checked"))


_NAMED = {
    "boolean": Constraint(lambda v: isinstance(v, (bool, np.bool_)), "a bool"),
    "callable": Constraint(callable, "a callable"),
}


#: the constraint of every ``random_state`` parameter (scikit-learn's): None, a seed in
#: [0, 2**32 - 1] or a ``numpy.random.RandomState``
RANDOM_STATE = [None, Interval("int", 0, 2**32 - 1), np.random.RandomState]


def _as_constraint(c) -> Constraint:
    if isinstance(c, Constraint):
        return c
    if c is None:
        return Constraint(lambda v: v is None, "None")
    if isinstance(c, str):
        return _NAMED[c]
    if isinstance(c, type):
        return Constraint(lambda v: isinstance(v, c), f"an instance of {c.__name__}")
    raise TypeError(f"unknown parameter constraint {c!r}")


def _short_repr(value) -> str:
    text = repr(value)
    return f"a {type(value).__name__} instance" if "\n" in text or len(text) > 120 else text


def _join(words) -> str:
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def validate_params(estimator, constraints=None) -> None:
    """Check ``estimator``'s parameters against its ``_param_constraints`` table.

    Parameters
    ----------
    estimator : object
        Its attributes of the table's names are checked, in the table's order.
    constraints : dict or None
        ``{name: [constraint, ...]}``; ``None`` means ``estimator._param_constraints``.

    Raises
    ------
    InvalidParameterError
        ``"{name} must be {allowed}, got {value!r}"`` for the first parameter that fits
        none of its constraints (a :class:`Checked` constraint raises its own error).
    """
    table = estimator._param_constraints if constraints is None else constraints
    for name, allowed in table.items():
        value = getattr(estimator, name)
        parts = [_as_constraint(c) for c in allowed]
        if not any(c.is_satisfied_by(value) for c in parts):
            raise InvalidParameterError(
                f"{name} must be {_join([str(c) for c in parts])}, got {_short_repr(value)}")


def check_confidence_level(confidence_level, *, scalar=False):
    """Validate one confidence level or a list of them.

    Parameters
    ----------
    confidence_level : float, numpy float, or array-like of floats
        Each level must lie in the open interval (0, 1).
    scalar : bool, default=False
        Accept one level only (a list or array raises a TypeError).

    Returns
    -------
    float or ndarray of shape (n_levels,)
        A Python float for a scalar (0-d) input, a float64 1-D array for a list or
        1-D array (empty lists are refused).

    Raises
    ------
    TypeError
        For booleans, strings and other non-numbers (and lists with ``scalar=True``).
    ValueError
        For levels outside (0, 1), NaN, empty or multi-dimensional inputs.

    Examples
    --------
    >>> check_confidence_level(0.9)
    0.9
    >>> check_confidence_level([0.5, 0.9]).tolist()
    [0.5, 0.9]
    """
    if isinstance(confidence_level, (bool, np.bool_, str, bytes)):
        raise TypeError(
            f"confidence_level must be a real number or a list of them, got {confidence_level!r}"
        )
    if isinstance(confidence_level, numbers.Real):
        levels = np.asarray(float(confidence_level))
    else:
        try:
            levels = np.asarray(confidence_level)
        except (TypeError, ValueError):
            levels = np.asarray(None)
        if levels.dtype == bool or not np.issubdtype(levels.dtype, np.number) \
                or np.issubdtype(levels.dtype, np.complexfloating):
            raise TypeError(
                "confidence_level must be a real number or a list of them, got "
                f"{confidence_level!r}"
            )
        levels = levels.astype(np.float64)
    if levels.ndim > 1:
        raise ValueError(
            f"confidence_level must be a number or a 1-D list of numbers, got shape {levels.shape}"
        )
    if levels.ndim == 1 and levels.size == 0:
        raise ValueError("confidence_level is an empty list; give at least one level")
    if not np.all((levels > 0.0) & (levels < 1.0)):
        raise ValueError(f"confidence_level must be in (0, 1), got {confidence_level!r}")
    if levels.ndim == 0:
        return float(levels)
    if scalar:
        raise TypeError(f"confidence_level must be one real number here, got {confidence_level!r}")
    return levels


def check_tsud_quantile(quantile, name="tsud_quantile", *, allow_none=True):
    """Validate the TSUD keep-fraction ``q`` in (0, 1] (``None``: TSUD off).

    Parameters
    ----------
    quantile : float or None
        Fraction of each batch's (or image's) valid targets kept, lowest uncertainty first.
    name : str, default="tsud_quantile"
        Parameter name for the message.
    allow_none : bool, default=True
        Whether ``None`` is accepted (and returned).

    Returns
    -------
    float or None

    Raises
    ------
    InvalidParameterError
        For non-numbers, bools and values outside (0, 1].

    Examples
    --------
    >>> check_tsud_quantile(0.95), check_tsud_quantile(None)
    (0.95, None)
    """
    if quantile is None and allow_none:
        return None
    if not (_is_real(quantile) and 0.0 < float(quantile) <= 1.0):
        raise InvalidParameterError(
            f"{name} must be in (0, 1]{' or None' if allow_none else ''}, got {quantile!r}")
    return float(quantile)


def check_device(device):
    """Validate a torch device name; CUDA devices must be available.

    Parameters
    ----------
    device : str or torch.device

    Returns
    -------
    device : the input, unchanged

    Raises
    ------
    ValueError
        Naming the bad device.
    """
    if isinstance(device, str) and device == "cpu":
        return device
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as err:
        raise ValueError(
            f"device must be a valid torch device such as 'cpu', 'cuda' or 'cuda:1', got {device!r} "
            f"({err})"
        ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} was requested but CUDA is not available")
    return device


def _numeric_target(y):
    """``y`` as a float64 array; a clear error for strings and other non-numbers."""
    arr = np.asarray(y)
    if arr.dtype.kind not in "biuf":
        try:
            arr = arr.astype(np.float64)
        except (TypeError, ValueError):
            first = arr.flat[0] if arr.size else None
            raise ValueError(
                f"y must hold numbers (regression targets), got dtype {arr.dtype} with values such "
                f"as {first!r}; encode the targets as numbers first") from None
    return arr.astype(np.float64, copy=False)


def _is_dataframe(X) -> bool:
    return hasattr(X, "columns") and hasattr(X, "iloc")


def check_meta_input(estimator, X, y="no_validation", *, reset):
    """X (and y) of a meta-estimator, checked like scikit-learn's ``validate_data``.

    A DataFrame is returned untouched, so the wrapped estimator (a ``Pipeline`` with a
    ``ColumnTransformer`` selecting columns by name, string categoricals) gets it as the user
    passed it; only ``n_features_in_`` / ``feature_names_in_`` are set (``reset=True``) or
    compared (``reset=False``), and y is checked. Any other X is validated and converted
    (finite numbers, 2-D).

    Parameters
    ----------
    estimator : the meta-estimator (its fitted feature attributes are set or checked)
    X : array-like or DataFrame of shape (n_samples, n_features)
    y : array-like of shape (n_samples,), or "no_validation" (predict: X only)
    reset : bool
        True at fit, False at predict.

    Returns
    -------
    X, or (X, y) when ``y`` is given (y a float64 1-D array)
    """
    from sklearn.utils.validation import check_array, check_consistent_length, column_or_1d, validate_data

    no_y = isinstance(y, str) and y == "no_validation"
    if not no_y and y is not None:
        y = _numeric_target(y)
    if not _is_dataframe(X):
        if no_y:
            return validate_data(estimator, X, reset=reset)
        return validate_data(estimator, X, y, y_numeric=True, reset=reset)
    if no_y:
        validate_data(estimator, X, reset=reset, skip_check_array=True)
        return X
    validate_data(estimator, X, y, reset=reset, skip_check_array=True)  # y=None: sklearn's message
    y = column_or_1d(check_array(y, ensure_2d=False, dtype=np.float64, input_name="y"), warn=True)
    check_consistent_length(X, y)
    return X, y


# --------------------------------------------------------------------------- metric arrays
def as_numeric_array(name: str, x) -> np.ndarray:
    """``np.asarray(x)``, checked to be a real numeric (or bool) array named ``name``."""
    arr = np.asarray(x)
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.number) or arr.dtype == bool
    ):
        raise TypeError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.complexfloating):
        raise TypeError(f"{name} must be real-valued, got dtype {arr.dtype}")
    return arr


def check_same_shape(name: str, arr: np.ndarray, ref_name: str, shape: tuple) -> None:
    """Refuse ``arr`` unless it has the reference array's ``shape``."""
    if arr.shape != shape:
        raise ValueError(
            f"shape mismatch: {name} has shape {arr.shape} but {ref_name} has shape {shape}"
        )


def check_mask(mask, shape: tuple, ref_name: str = "y_true") -> np.ndarray | None:
    """A boolean mask of ``shape`` from ``mask`` (bool or 0/1 integers); ``None`` = all valid."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.integer):
            raise TypeError(f"mask must be a boolean array, got dtype {m.dtype}")
        if m.size and (m.min() < 0 or m.max() > 1):
            raise ValueError("mask must be boolean (or integers 0/1)")
        m = m.astype(bool)
    check_same_shape("mask", m, ref_name, shape)
    return m


def select_valid(arr: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """Flattened valid entries of ``arr`` (all of them for ``mask=None``)."""
    return arr.reshape(-1) if mask is None else arr[mask]


def check_no_nan(name: str, values: np.ndarray, allow_inf: bool = False) -> None:
    """Refuse NaN (and, unless ``allow_inf``, infinite) entries of float ``values``."""
    if not np.issubdtype(values.dtype, np.floating):
        return
    bad = np.isnan(values) if allow_inf else ~np.isfinite(values)
    if bad.any():
        what = "NaN" if allow_inf else "NaN or infinite values"
        raise ValueError(
            f"{name} contains {what} at {int(bad.sum())} of {values.size} valid positions; "
            "exclude them with `mask`"
        )


def prepare_arrays(arrays: dict, mask, allow_inf: tuple = ()):
    """Flat valid arrays and the mask, from ``arrays`` (name -> array-like, first = reference).

    All arrays must share the reference's shape; the mask is applied, NaN/inf (inf allowed
    for the names in ``allow_inf``) and empty selections are refused.

    Returns
    -------
    flat : list of 1-D ndarrays, in the order of ``arrays``
    mask : ndarray of bool or None
    """
    names = list(arrays)
    ref_name = names[0]
    arrs = [as_numeric_array(n, arrays[n]) for n in names]
    shape = arrs[0].shape
    for n, a in zip(names[1:], arrs[1:]):
        check_same_shape(n, a, ref_name, shape)
    m = check_mask(mask, shape, ref_name)
    flat = [select_valid(a, m) for a in arrs]
    if flat[0].size == 0:
        raise ValueError(
            f"no valid entries: {ref_name} is empty" if m is None or m.size == 0
            else "no valid entries: mask selects nothing"
        )
    for n, a in zip(names, flat):
        check_no_nan(n, a, allow_inf=n in allow_inf)
    return flat, m


def flat_valid_inputs(y_true, y_pred, uncertainty, mask):
    """Validated flat float64 ``(y_true, y_pred, uncertainty)`` of the valid entries.

    ``uncertainty`` may be ``+inf`` (e.g. NUQ without prior far from the data); NaN is an
    error inside the mask."""
    flat, _ = prepare_arrays({"y_true": y_true, "y_pred": y_pred, "uncertainty": uncertainty}, mask,
                          allow_inf=("uncertainty",))
    return [np.asarray(a, dtype=np.float64) for a in flat]


def check_fraction(name, value, *, closed_low=False):
    """``value`` as a float in (0, 1] (``closed_low``: [0, 1]), or an error that names it."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number in (0, 1], got {value!r}") from None
    ok = (0.0 <= v <= 1.0) if closed_low else (0.0 < v <= 1.0)
    if not ok:
        interval = "[0, 1]" if closed_low else "(0, 1]"
        raise ValueError(f"{name} must lie in {interval}, got {value!r}")
    return v
