"""Dask helpers: NUQ prediction over a row-chunked ``dask.array``.

Two ways to run NUQ on a Dask cluster, with the same numbers as one process:

1. joblib (no code of ours): NUQ sends its ``batch_size`` chunks through joblib when a
   process or cluster backend is active::

       from dask.distributed import Client
       import joblib
       client = Client("tcp://scheduler:8786")        # or LocalCluster()
       with joblib.parallel_config(backend="dask"):
           res = nuq.predict_uncertainty(X)           # X: in-memory numpy array

   The fitted estimator is scattered once to the workers (it reports its size through
   ``__sizeof__``, :class:`bayesrisk.scale.backends.ArraySizeMixin`), each chunk is a task.

2. :func:`predict_uncertainty_blockwise` for queries that are themselves a dask array
   (larger than memory, read from zarr/HDF5/npy stacks): one task per row block, outputs
   stay lazy dask arrays that can be written straight to storage.

Needs ``pip install 'bayesrisk[scale]'`` (dask[array], distributed).
"""
from __future__ import annotations

import uuid

import numpy as np

from ..decomposition import UncertaintyDecomposition

__all__ = ["predict_uncertainty_blockwise"]


def _import_dask():
    try:
        import dask
        import dask.array as da
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "bayesrisk.scale.dask needs dask: pip install 'bayesrisk[scale]' "
            "(or pip install 'dask[array]' distributed)"
        ) from exc
    return dask, da


def _block(Xb, est):
    """(n_b, 3) float64 block: mean, data variance, model variance."""
    res = est.predict_uncertainty(np.asarray(Xb))
    out = np.empty((len(Xb), 3), dtype=np.float64)
    out[:, 0] = res.mean
    out[:, 1] = np.nan if res.data is None else res.data
    out[:, 2] = np.nan if res.model is None else res.model
    return out


def predict_uncertainty_blockwise(nuq, X, *, row_chunks=None):
    """Lazy ``predict_uncertainty`` of a fitted estimator over the row blocks of ``X``.

    Parameters
    ----------
    nuq : fitted estimator with ``predict_uncertainty`` (NUQKernelRegressor,
        BayesRiskRegressor, ...), or a ``dask.delayed`` wrapping one
        The estimator enters the graph once (as a delayed object), so each worker
        receives it once, not once per block.
    X : dask.array.Array or array-like of shape (n_queries, n_features)
        Queries; chunks along columns are merged (each block needs whole rows).
    row_chunks : int or None
        Rechunk rows to this many queries per block first (``None``: keep).

    Returns
    -------
    UncertaintyDecomposition
        ``mean``, ``data``, ``model`` as lazy dask arrays of shape (n_queries,)
        (``.model_bound``, ``.total`` stay lazy too); ``dask.compute(res.mean,
        res.data, res.model)`` evaluates them in one pass over the blocks.

    Examples
    --------
    Queries from storage (``da.from_zarr("queries.zarr")``) work the same way, and
    ``da.to_zarr(res.model, "model_var.zarr")`` writes a result block by block.

    >>> import numpy as np
    >>> import dask.array as da
    >>> from bayesrisk.nuq import NUQKernelRegressor
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(300, 2)); y = X[:, 0] + 0.1 * rng.normal(size=300)
    >>> nuq = NUQKernelRegressor(n_neighbors=20).fit(X, y)
    >>> Xq = da.from_array(rng.normal(size=(1000, 2)), chunks=(500, 2))
    >>> res = predict_uncertainty_blockwise(nuq, Xq, row_chunks=250)
    >>> res.model.chunks
    ((250, 250, 250, 250),)
    >>> bool(np.allclose(res.model.compute(), nuq.predict_uncertainty(np.asarray(Xq)).model))
    True
    """
    dask, da = _import_dask()
    from dask.delayed import Delayed

    X = da.asarray(X)
    if X.ndim != 2:
        raise ValueError(f"X must be 2-D (n_queries, n_features), got shape {X.shape}")
    X = X.rechunk({0: row_chunks if row_chunks is not None else X.chunks[0], 1: -1})
    if isinstance(nuq, Delayed):
        est = nuq
    else:
        if not hasattr(nuq, "predict_uncertainty"):
            raise TypeError("nuq must have a predict_uncertainty method (e.g. a fitted NUQKernelRegressor)")
        # an explicit key skips hashing the training set; traverse=False keeps it one object
        est = dask.delayed(nuq, name=f"bayesrisk-nuq-{uuid.uuid4().hex}", traverse=False)
    out = da.map_blocks(_block, X, est, dtype=np.float64, chunks=(X.chunks[0], (3,)),
                        meta=np.empty((0, 3), dtype=np.float64))
    return UncertaintyDecomposition(mean=out[:, 0], data=out[:, 1], model=out[:, 2])
