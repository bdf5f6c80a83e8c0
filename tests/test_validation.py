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
