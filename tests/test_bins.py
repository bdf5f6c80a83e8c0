import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bayesrisk.bins import bin_centers, bin_widths, check_bin_edges, make_bin_edges


def test_uniform_edges_centres_widths():
    edges = make_bin_edges(4, 0.0, 2.0)
    np.testing.assert_array_equal(edges, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(bin_centers(edges), [0.25, 0.75, 1.25, 1.75])
    np.testing.assert_array_equal(bin_widths(edges), [0.5] * 4)
    assert edges.dtype == np.float64


def test_log_edges_are_geometric():
    edges = make_bin_edges(3, 1.0, 8.0, spacing="log")
    np.testing.assert_allclose(edges, [1.0, 2.0, 4.0, 8.0])
    ratios = edges[1:] / edges[:-1]
    np.testing.assert_allclose(ratios, 2.0)


def test_log_default_offset_for_nonpositive_low():
    # offset = 1 - low: bins on [1, 4] shifted back by 1
    edges = make_bin_edges(2, 0.0, 3.0, spacing="log")
    np.testing.assert_allclose(edges, [0.0, 1.0, 3.0])
    edges = make_bin_edges(2, -1.0, 2.0, spacing="log")
    np.testing.assert_allclose(edges + 2.0, [1.0, 2.0, 4.0])


def test_log_explicit_offset_like_disparity_gamma():
    gamma = 1.0
    edges = make_bin_edges(8, 0.0, 191.0, spacing="log", offset=gamma)
    np.testing.assert_allclose(np.diff(np.log(edges + gamma)), np.log(192.0) / 8)
    assert edges[0] == 0.0 and edges[-1] == 191.0
    widths = bin_widths(edges)
    assert np.all(np.diff(widths) > 0)  # narrow near low, wide near high


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_bins=0, low=0, high=1), "n_bins must be >= 1"),
        (dict(n_bins=2, low=1, high=1), "low < high"),
        (dict(n_bins=2, low=2, high=1), "low < high"),
        (dict(n_bins=2, low=np.nan, high=1), "low must be finite"),
        (dict(n_bins=2, low=0, high=np.inf), "high must be finite"),
        (dict(n_bins=2, low=0, high=1, spacing="linear"), "spacing must be one of"),
        (dict(n_bins=2, low=-1, high=1, spacing="log", offset=0.5), "low \\+ offset > 0"),
        (dict(n_bins=10, low=1e17, high=1e17 + 16), "strictly increasing"),
    ],
)
def test_make_bin_edges_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_bin_edges(**kwargs)


def test_make_bin_edges_type_errors():
    with pytest.raises(TypeError, match="n_bins must be an integer"):
        make_bin_edges(2.5, 0, 1)
    with pytest.raises(TypeError, match="low must be a real number"):
        make_bin_edges(2, "0", 1)


def test_check_bin_edges_errors():
    with pytest.raises(ValueError, match="1-D"):
        check_bin_edges([[0, 1]])
    with pytest.raises(ValueError, match="strictly increasing"):
        bin_centers([0, 1, 1])
    with pytest.raises(ValueError, match="finite"):
        bin_widths([0, np.nan])


@settings(max_examples=60, deadline=None)
@given(
    n_bins=st.integers(1, 300),
    low=st.floats(-1e3, 1e3),
    width=st.floats(1e-2, 1e3),
    spacing=st.sampled_from(["uniform", "log"]),
)
def test_edges_properties(n_bins, low, width, spacing):
    high = low + width
    edges = make_bin_edges(n_bins, low, high, spacing=spacing)
    assert edges.shape == (n_bins + 1,)
    assert edges[0] == low and edges[-1] == high
    assert np.all(np.diff(edges) > 0)
    c = bin_centers(edges)
    assert np.all((c > edges[:-1]) & (c < edges[1:]))
    np.testing.assert_allclose(bin_widths(edges).sum(), high - low, rtol=1e-9)
