"""Pixel budgets for NUQ training sets (bayesrisk.scale.sampling)."""
import numpy as np
import pytest

from bayesrisk.scale import sample_pixels


def test_random_is_seeded_valid_and_sized():
    rng = np.random.default_rng(0)
    valid = rng.random((40, 60)) > 0.3
    a = sample_pixels(valid, 100, seed=[0, 3])
    b = sample_pixels(valid, 100, seed=[0, 3])
    c = sample_pixels(valid, 100, seed=[0, 4])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert len(a) == 100 and valid.ravel()[a].all() and np.all(np.diff(a) > 0)
    assert len(sample_pixels(valid, 10**6)) == valid.sum()


def test_stratified_balances_rare_values():
    rng = np.random.default_rng(1)
    valid = np.ones((50, 50), bool)
    disp = np.where(rng.random((50, 50)) < 0.05, 40.0, 5.0) + rng.random((50, 50))
    disp[0, 0] = np.nan  # never drawn
    idx = sample_pixels(valid, 200, strategy="stratified", values=disp, n_strata=4, seed=0)
    assert len(idx) == 200 and np.isfinite(disp.ravel()[idx]).all()
    rare_share = np.mean(disp.ravel()[idx] > 30)
    assert rare_share > 0.15  # ~5 % of the pixels, a quarter of the strata
    random_share = np.mean(disp.ravel()[sample_pixels(valid, 200, seed=0)] > 30)
    assert rare_share > 2 * random_share


def test_stratified_redistributes_small_strata():
    values = np.r_[np.zeros(3), np.arange(1.0, 101.0)]
    valid = np.ones_like(values, bool)
    for bins in ("uniform", "quantile", [0.5, 10.0, 50.0]):
        idx = sample_pixels(valid, 50, strategy="stratified", values=values, n_strata=10,
                            bins=bins, seed=0)
        assert len(idx) == 50 == len(np.unique(idx))
    idx = sample_pixels(valid, 8, strategy="stratified", values=values, bins=[0.5], seed=0)
    assert np.sum(values[idx] == 0) == 3  # the small stratum is taken whole


@pytest.mark.parametrize("kw,match", [
    ({"budget": 0}, "budget"), ({"strategy": "grid"}, "strategy"),
    ({"strategy": "stratified"}, "values"),
    ({"strategy": "stratified", "values": np.arange(10.0), "bins": "log"}, "bins"),
    ({"strategy": "stratified", "values": np.arange(10.0), "bins": [3, 1]}, "increasing"),
])
def test_bad_arguments(kw, match):
    args = {"valid": np.ones(10, bool), "budget": 3}
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        sample_pixels(**args)
