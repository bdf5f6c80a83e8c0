"""Threads over independent parts of a torch computation, one torch intra-op thread each."""
from __future__ import annotations

from joblib import Parallel, delayed

__all__ = ["run_one_thread_workers"]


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
