"""The declared parameter constraints, the shared checkers and the one Gaussian interval."""
import numpy as np
import pytest
from scipy.stats import norm

from bayesrisk._validation import (
    Checked,
    Constraint,
    Interval,
    InvalidParameterError,
    StrOptions,
    check_confidence_level,
    check_tsud_quantile,
    validate_params,
)
from bayesrisk.decomposition import UncertaintyDecomposition, gaussian_interval


class _Est:
    _param_constraints = {
        "n": [Interval("int", 2, None)],
        "frac": [None, Interval("real", 0, 1, closed="right")],
        "mode": [StrOptions(("a", "b")), "callable"],
        "flag": ["boolean"],
        "obj": [None, dict],
        "pair": [Constraint(lambda v: isinstance(v, tuple) and len(v) == 2, "a pair")],
        "tsud_quantile": [Checked(check_tsud_quantile)],
    }

    def __init__(self, **params):
        defaults = dict(n=2, frac=None, mode="a", flag=False, obj=None, pair=(1, 2), tsud_quantile=None)
        self.__dict__.update({**defaults, **params})


def test_valid_parameters_pass():
    validate_params(_Est())
    validate_params(_Est(n=np.int64(5), frac=1.0, mode=len, flag=np.True_, obj={}, tsud_quantile=0.5))


@pytest.mark.parametrize("params, message", [
    ({"n": 1}, "n must be an integer >= 2, got 1"),
    ({"n": 2.0}, "n must be an integer >= 2, got 2.0"),
    ({"n": True}, "n must be an integer >= 2, got True"),
    ({"frac": 0.0}, "frac must be None or a number in (0, 1], got 0.0"),
    ({"frac": np.nan}, "frac must be None or a number in (0, 1], got nan"),
    ({"mode": "c"}, "mode must be one of ('a', 'b') or a callable, got 'c'"),
    ({"flag": 1}, "flag must be a bool, got 1"),
    ({"obj": []}, "obj must be None or an instance of dict, got []"),
    ({"pair": (1,)}, "pair must be a pair, got (1,)"),
    ({"tsud_quantile": 2.0}, "tsud_quantile must be in (0, 1] or None, got 2.0"),
])
def test_invalid_parameters_are_named(params, message):
    with pytest.raises(InvalidParameterError) as info:
        validate_params(_Est(**params))
    assert str(info.value) == message
    assert isinstance(info.value, ValueError) and isinstance(info.value, TypeError)


def test_interval_descriptions():
    assert str(Interval("real", 0, None, closed="neither", finite=True)) == "a finite number > 0"
    assert str(Interval("real", 0, 0.5, closed="neither")) == "a number in (0, 0.5)"
    assert str(Interval("int")) == "an integer"
    assert not Interval("real", finite=True).is_satisfied_by(np.inf)
    assert Interval("real", 0, None).is_satisfied_by(np.inf)


def test_long_values_are_shortened():
    class Big:
        def __repr__(self):
            return "Big(\n...)"

    with pytest.raises(InvalidParameterError, match="got a Big instance$"):
        validate_params(_Est(n=Big()))


def test_shared_checkers():
    assert check_tsud_quantile(1) == 1.0 and check_tsud_quantile(None) is None
    with pytest.raises(InvalidParameterError, match=r"quantile must be in \(0, 1\], got None"):
        check_tsud_quantile(None, "quantile", allow_none=False)
    with pytest.raises(TypeError, match="tsud_quantile must be in"):
        check_tsud_quantile("0.5")
    assert check_confidence_level(np.float32(0.5), scalar=True) == 0.5
    with pytest.raises(TypeError, match="one real number"):
        check_confidence_level([0.5], scalar=True)


def test_gaussian_interval_is_the_decomposition_interval():
    mean, std = np.array([0.0, 1.0]), np.array([1.0, 2.0])
    lo, hi = gaussian_interval(mean, std, 0.9)
    z = norm.ppf(0.95)
    np.testing.assert_array_equal(hi, mean + z * std)
    res = UncertaintyDecomposition(mean=mean, data=std ** 2)
    for level in (0.9, [0.5, 0.9]):
        for a, b in zip(res.interval(level), gaussian_interval(mean, std, level)):
            np.testing.assert_array_equal(a, b)
    lo2, hi2 = gaussian_interval(mean, std, [0.5, 0.9])
    assert lo2.shape == (2, 2)
    np.testing.assert_array_equal(lo2[:, 1], lo)


def test_array_size_mixin_counts_the_arrays():
    from bayesrisk.scale.backends import ArraySizeMixin

    class Holder(ArraySizeMixin):
        _sized_arrays = ("_x", "_missing")

    h = Holder()
    empty = h.__sizeof__()
    h._x = np.zeros(1000)
    assert h.__sizeof__() == empty + 8000


# ----------------------------------------------------------------------------- every estimator
def _library_estimators():
    """Every public BaseEstimator subclass defined in the bayesrisk package (imported module by module)."""
    import importlib
    import inspect
    import pkgutil

    from sklearn.base import BaseEstimator

    import bayesrisk

    found = set()
    for info in pkgutil.walk_packages(bayesrisk.__path__, "bayesrisk."):
        if info.name.rsplit(".", 1)[-1] == "__main__":
            continue
        module = importlib.import_module(info.name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if (issubclass(obj, BaseEstimator) and obj.__module__ == module.__name__
                    and not obj.__name__.startswith("_")):
                found.add(obj)
    return found


def _estimator_classes():
    from bayesrisk.baselines import BootstrapRegressor, DeepEnsembleRegressor, MCDropoutRegressor
    from bayesrisk.calibration import CalibratedUncertaintyRegressor
    from bayesrisk.experimental import ShiftHoldoutCalibratedRegressor
    from bayesrisk.meta import BayesRiskRegressor
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.ordinal import OrdinalDistributionRegressor
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
    from bayesrisk.tools.shift import CombinedShiftReference, ShiftReference

    return [BayesRiskRegressor, CalibratedUncertaintyRegressor, NUQKernelRegressor, OrdinalDistributionRegressor,
            BootstrapRegressor, DeepEnsembleRegressor, MCDropoutRegressor, ShiftReference, CombinedShiftReference,
            StereoUncertaintyPipeline, ShiftHoldoutCalibratedRegressor]


ESTIMATORS = _estimator_classes()


def _init_params(cls):
    import inspect

    return [p for name, p in inspect.signature(cls.__init__).parameters.items() if name != "self"]


def test_the_estimator_list_is_complete():
    assert _library_estimators() == set(ESTIMATORS)


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_every_parameter_is_declared_and_keyword_only_after_the_first(cls):
    params = _init_params(cls)
    assert set(cls._param_constraints) == {p.name for p in params}
    assert params[0].kind == params[0].POSITIONAL_OR_KEYWORD
    assert all(p.kind == p.KEYWORD_ONLY for p in params[1:]), [p.name for p in params[1:] if p.kind != p.KEYWORD_ONLY]
    default = [p.name for p in params if p.name == "random_state" and p.default is not None]
    assert not default, f"{cls.__name__}: random_state must default to None"


class _Bogus:
    """A value no parameter accepts."""

    def __repr__(self):
        return "<bogus>"


def _params_cases():
    return [(cls, p.name) for cls in ESTIMATORS for p in _init_params(cls)]


@pytest.mark.parametrize("cls, name", _params_cases(), ids=lambda v: v if isinstance(v, str) else v.__name__)
def test_an_invalid_parameter_is_named_before_the_data_is_looked_at(cls, name):
    """As scikit-learn's check_param_validation: fit on invalid data (None) with one invalid parameter
    raises a ValueError/TypeError naming the parameter, not the data."""
    import inspect
    import re

    est = cls(**{name: _Bogus()})
    n_data = sum(1 for p in list(inspect.signature(est.fit).parameters.values())
                 if p.default is p.empty and p.kind == p.POSITIONAL_OR_KEYWORD)
    with pytest.raises((ValueError, TypeError)) as err:
        est.fit(*[None] * n_data)
    assert re.search(rf"\b{re.escape(name)}\b", str(err.value)), str(err.value)
    if not isinstance(err.value, InvalidParameterError):  # a Checked constraint's own error
        assert name in ("device", "percentiles", "tsud_quantile"), repr(err.value)
