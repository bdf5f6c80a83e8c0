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
  sending it with every chunk;
- :func:`run_one_thread_workers`: threads over independent parts of a torch computation, one
  torch intra-op thread each (the torch neighbour searches and the tiled PMF moments).

See docs/scaling.md.
"""
from __future__ import annotations

from joblib import Parallel, delayed

__all__ = ["custom_backend_active", "map_chunks", "ArraySizeMixin", "run_one_thread_workers"]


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


def run_one_thread_workers(work, starts, n_workers):
    """Run ``work(part)`` on ``starts`` split round-robin over ``n_workers`` joblib threads
    (inline for one), each with one torch intra-op thread.

    ``torch.set_num_threads(1)`` is called in the calling thread (restored afterwards) and
    in each worker: OpenMP's thread count is a per-thread setting, and a worker that does
    not set it runs every GEMM on a team of all cores whose idle members spin, several
    times the CPU time of the bare GEMMs (docs/performance.md). The workers must
    write disjoint parts of shared outputs: ``require="sharedmem"`` keeps them threads
    even inside ``parallel_config(backend="loky" | ...)``.
    """
    import torch

    n_workers = min(n_workers, len(starts))
    old = torch.get_num_threads()
    torch.set_num_threads(1)

    def one_thread(part):
        torch.set_num_threads(1)
        work(part)

    try:
        if n_workers <= 1:
            work(starts)
        else:
            Parallel(n_jobs=n_workers, require="sharedmem")(
                delayed(one_thread)(starts[w::n_workers]) for w in range(n_workers))
    finally:
        torch.set_num_threads(old)
