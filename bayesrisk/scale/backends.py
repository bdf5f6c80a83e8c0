"""joblib backends for chunked prediction: what NUQ needs to know of Dask, Ray and the others.

:class:`~bayesrisk.nuq.NUQKernelRegressor` predicts in ``batch_size`` chunks. This module is
its hook to the joblib backends (the core ``nuq.py`` names none of them):

- :func:`custom_backend_active`: whether ``joblib.parallel_config(backend=...)`` chose a
  process or cluster backend ("dask", "ray", "multiprocessing" or any registered one); the
  chunks then go to that backend's workers whatever the neighbour search;
- :func:`map_chunks`: the chunks through the active backend, consumed as they come (a
  generator) where the backend can return one;
- :class:`ArraySizeMixin`: a ``__sizeof__`` counting the fitted arrays, so that Dask's joblib
  backend sees the fitted estimator as large and scatters it to the workers once instead of
  sending it with every chunk.

See docs/scaling.md.
"""
from __future__ import annotations

from joblib import Parallel, delayed

__all__ = ["custom_backend_active", "map_chunks", "ArraySizeMixin"]


def custom_backend_active() -> bool:
    """Whether the active joblib backend is other than joblib's own loky, threading and
    sequential ones (Dask's, Ray's, multiprocessing or a registered one).

    Returns
    -------
    bool
    """
    from joblib.parallel import (
        LokyBackend,
        SequentialBackend,
        ThreadingBackend,
        get_active_backend,
    )

    backend = get_active_backend()[0]
    # exact types: subclasses (Ray's backend derives from joblib's multiprocessing one,
    # user backends from any of them) count as chosen on purpose
    return type(backend) not in (LokyBackend, ThreadingBackend, SequentialBackend)


def map_chunks(func, est, chunks, n_jobs=None):
    """``func(est, chunk)`` for each chunk, through the active joblib backend, in order.

    Parameters
    ----------
    func : callable
        A module-level function (picklable for process and cluster backends).
    est : object
        Its first argument (the fitted estimator, sent once per worker by Dask when it
        reports its size, see :class:`ArraySizeMixin`).
    chunks : iterable
        Its second arguments.
    n_jobs : int or None
        joblib's ``n_jobs`` (threads are preferred when the backend is not chosen).

    Returns
    -------
    iterable of results
        A generator, so memory stays bounded, except on backends that cannot return one
        (joblib's multiprocessing and Ray's, a multiprocessing subclass): there a list, the
        results held all at once.
    """
    try:
        parallel = Parallel(n_jobs=n_jobs, prefer="threads", return_as="generator")
    except ValueError:  # multiprocessing and Ray's backend cannot return a generator
        parallel = Parallel(n_jobs=n_jobs, prefer="threads", return_as="list")
    return parallel(delayed(func)(est, chunk) for chunk in chunks)


class ArraySizeMixin:
    """``__sizeof__`` = the object plus the bytes of its arrays named in ``_sized_arrays``.

    Dask's joblib backend scatters the arguments that ``sys.getsizeof`` reports as large to
    its workers once; without this a fitted estimator would look small and travel with every
    task.
    """

    _sized_arrays = ()

    def __sizeof__(self):
        size = object.__sizeof__(self)
        for name in self._sized_arrays:
            arr = self.__dict__.get(name)
            if arr is not None:
                size += arr.nbytes
        return size
