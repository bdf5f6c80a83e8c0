"""Bin edges, centres and widths for ordinal distribution regression.

A target range ``[low, high]`` is split into ``K`` bins with edges
``t_0 < t_1 < ... < t_K`` (docs/algorithms.md section 2). Bin ``k`` (1-based) is the
half-open interval ``(t_{k-1}, t_k]``; its support value is the **centre**
``c_k = (t_{k-1} + t_k) / 2`` (never the left edge: the authors' released code mixes
the two, which shifts predictions by half a bin).

Spacings
--------
``"uniform"`` ("Uni" in the paper)
    ``t_k = low + k (high - low) / K``.
``"log"`` ("IR", index range, in the paper)
    ``t_k = exp(log(low + o) + k log((high + o) / (low + o)) / K) - o`` with an offset
    ``o`` so that ``low + o > 0``; bins are narrow near ``low`` and wide near ``high``.
    For disparities, ``o`` plays the role of the paper's ``gamma``.

All functions return float64 numpy arrays.

Examples
--------
>>> from bayesrisk.bins import make_bin_edges, bin_centers, bin_widths
>>> edges = make_bin_edges(4, 0.0, 2.0)
>>> edges
array([0. , 0.5, 1. , 1.5, 2. ])
>>> bin_centers(edges)
array([0.25, 0.75, 1.25, 1.75])
>>> bin_widths(edges)
array([0.5, 0.5, 0.5, 0.5])
"""
from __future__ import annotations

import numbers

import numpy as np

__all__ = ["make_bin_edges", "bin_centers", "bin_widths", "check_bin_edges", "SPACINGS"]

#: Allowed values of the ``spacing`` argument.
SPACINGS = ("uniform", "log")


def _check_scalar(value, name):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def make_bin_edges(n_bins, low, high, spacing="uniform", offset=None):
    """Edges of ``n_bins`` bins covering ``[low, high]``.

    Parameters
    ----------
    n_bins : int
        Number of bins ``K >= 1``.
    low, high : float
        Target range, target units; ``low < high``, both finite.
    spacing : {"uniform", "log"}, default="uniform"
        Uniform bins, or bins uniform in ``log(y + offset)``.
    offset : float or None, default=None
        Only for ``spacing="log"``: bins are built on ``[low + offset, high + offset]``
        and shifted back by ``offset``. ``None`` means ``0`` when ``low > 0`` and
        ``1 - low`` otherwise (so the shifted range starts at 1). ``low + offset`` must
        be ``> 0``.

    Returns
    -------
    edges : ndarray of shape (n_bins + 1,), float64
        Strictly increasing; ``edges[0] == low`` and ``edges[-1] == high`` exactly.

    Raises
    ------
    ValueError
        If ``n_bins < 1``, ``low >= high``, a bound is not finite, ``spacing`` is
        unknown, ``low + offset <= 0`` for log spacing, or the range is too narrow for
        float64 to resolve ``n_bins`` distinct edges.

    Examples
    --------
    >>> make_bin_edges(3, 1.0, 8.0, spacing="log")
    array([1., 2., 4., 8.])
    >>> make_bin_edges(2, 0.0, 3.0, spacing="log")   # offset = 1 - low = 1
    array([0., 1., 3.])
    """
    if isinstance(n_bins, bool) or not isinstance(n_bins, numbers.Integral):
        raise TypeError(f"n_bins must be an integer, got {n_bins!r} ({type(n_bins).__name__})")
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    n_bins = int(n_bins)
    low = _check_scalar(low, "low")
    high = _check_scalar(high, "high")
    if not low < high:
        raise ValueError(f"the target range must satisfy low < high, got low={low!r}, high={high!r}")
    if spacing not in SPACINGS:
        raise ValueError(f"spacing must be one of {SPACINGS}, got {spacing!r}")

    if spacing == "uniform":
        edges = low + (high - low) * (np.arange(n_bins + 1, dtype=np.float64) / n_bins)
    else:
        if offset is None:
            offset = 0.0 if low > 0 else 1.0 - low
        offset = _check_scalar(offset, "offset")
        a, b = low + offset, high + offset
        if not a > 0:
            raise ValueError(
                "log spacing needs low + offset > 0, got "
                f"low={low!r} + offset={offset!r} = {a!r}; pass offset=None or a larger offset"
            )
        log_edges = np.linspace(np.log(a), np.log(b), n_bins + 1)
        edges = np.exp(log_edges) - offset
    edges[0], edges[-1] = low, high
    if not np.all(np.diff(edges) > 0):
        raise ValueError(
            f"cannot make {n_bins} strictly increasing bin edges on [{low!r}, {high!r}] "
            f"with spacing={spacing!r} in float64 (range too narrow or offset too large)"
        )
    return edges


def check_bin_edges(edges, name="edges"):
    """Validate bin edges: a finite, strictly increasing 1-D array of length >= 2.

    Parameters
    ----------
    edges : array-like of shape (K + 1,)
        Bin edges, target units.
    name : str, default="edges"
        Argument name used in error messages.

    Returns
    -------
    edges : ndarray of shape (K + 1,), float64
    """
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.shape[0] < 2:
        raise ValueError(f"{name} must be a 1-D array with at least 2 entries, got shape {edges.shape}")
    if not np.all(np.isfinite(edges)):
        raise ValueError(f"{name} must be finite")
    if not np.all(np.diff(edges) > 0):
        raise ValueError(f"{name} must be strictly increasing")
    return edges


def bin_centers(edges):
    """Bin centres ``c_k = (t_{k-1} + t_k) / 2``.

    Parameters
    ----------
    edges : array-like of shape (K + 1,)
        Strictly increasing bin edges, target units.

    Returns
    -------
    centers : ndarray of shape (K,), float64, target units.
    """
    edges = check_bin_edges(edges)
    return 0.5 * (edges[:-1] + edges[1:])


def bin_widths(edges):
    """Bin widths ``w_k = t_k - t_{k-1}``.

    Parameters
    ----------
    edges : array-like of shape (K + 1,)
        Strictly increasing bin edges, target units.

    Returns
    -------
    widths : ndarray of shape (K,), float64, target units (all > 0).
    """
    edges = check_bin_edges(edges)
    return np.diff(edges)
