"""Validation helpers shared by the estimators (one place for each rule).

- :func:`check_confidence_level`: the ``confidence_level`` argument of every
  ``predict_interval`` -- a float, a numpy float, or a list/array of levels
  (MAPIE-style). The library's output convention: for one level, ``lo, hi`` of shape
  ``(n_samples,)``; for a list or 1-D array of ``L`` levels, ``lo, hi`` of shape
  ``(n_samples, L)``, column ``l`` for level ``l`` (``np.stack([lo, hi], axis=1)`` is
  MAPIE's ``(n_samples, 2, L)`` array).
- :func:`check_device`: a torch device string, checked without importing torch for
  ``"cpu"``.
"""
from __future__ import annotations

import numbers

import numpy as np

__all__ = ["check_confidence_level", "check_device"]


def check_confidence_level(confidence_level):
    """Validate one confidence level or a list of them.

    Parameters
    ----------
    confidence_level : float, numpy float, or array-like of floats
        Each level must lie in the open interval (0, 1).

    Returns
    -------
    float or ndarray of shape (n_levels,)
        A Python float for a scalar (0-d) input, a float64 1-D array for a list or
        1-D array (empty lists are refused).

    Raises
    ------
    TypeError
        For booleans, strings and other non-numbers.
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
    return float(levels) if levels.ndim == 0 else levels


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
            f"device must be a torch device such as 'cpu', 'cuda' or 'cuda:1', got {device!r} "
            f"({err})"
        ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} was requested but CUDA is not available")
    return device
