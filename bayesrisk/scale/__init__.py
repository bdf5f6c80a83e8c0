"""Running bayesrisk at scale: training-set sampling, Dask helpers, DDP training.

- :mod:`bayesrisk.scale.sampling`: seeded per-image pixel budgets ("random", or
  "stratified" by disparity or error) for building NUQ training sets.
- :mod:`bayesrisk.scale.backends`: NUQ's hook to the joblib backends (which one is active,
  mapping its chunks, the ``__sizeof__`` that lets Dask scatter a fitted estimator once).
- :mod:`bayesrisk.scale.dask`: :func:`predict_uncertainty_blockwise` over a row-chunked
  ``dask.array`` (needs the ``scale`` extra).
- :mod:`bayesrisk.scale.distributed`: DistributedDataParallel training of the stereo model
  under ``torchrun`` (:func:`train_distributed`, :class:`DistributedEpochBatches`).

Parallel NUQ prediction on Dask or Ray needs no user code from here (NUQ calls
:mod:`bayesrisk.scale.backends` itself): its chunks go through joblib, so
``with joblib.parallel_config(backend="dask"): nuq.predict_uncertainty(X)`` works, and so does ``backend="ray"`` after ``ray.util.joblib.register_ray()`` (give ``n_jobs=-1``:
Ray's backend runs ``n_jobs=None`` in the calling process). See docs/scaling.md.
"""
from .sampling import sample_pixels

__all__ = ["sample_pixels"]
