"""Process-pool joblib backends (joblib's multiprocessing, Ray) give the single-process numbers.

Both derive from joblib's ``MultiprocessingBackend``, which cannot return results as a
generator; NUQ then collects the chunks as a list (docs/scaling.md section 4).
"""
import os

import joblib
import numpy as np
import pytest
from conftest import small_fitted_nuq

from bayesrisk.nuq import _use_joblib_over_chunks

pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


def _assert_same(res, ref):
    for name in ("mean", "data", "model"):
        np.testing.assert_array_equal(getattr(res, name), getattr(ref, name))


def test_joblib_multiprocessing_backend():
    """No generator support in this backend: the chunks come back as a list (~1-3 s)."""
    nuq, Q = small_fitted_nuq("kd_tree")  # no torch threads inside forked workers
    ref = nuq.predict_uncertainty(Q)
    with joblib.parallel_config(backend="multiprocessing", n_jobs=2):
        assert _use_joblib_over_chunks(nuq, 7)
        res = nuq.predict_uncertainty(Q)
    _assert_same(res, ref)


@pytest.mark.slow  # starting a local Ray instance takes ~5-10 s
def test_ray_joblib_backend_matches_one_process(monkeypatch):
    ray = pytest.importorskip("ray")
    from ray.util.joblib import register_ray

    import bayesrisk.nuq as nuq_mod

    nuq, Q = small_fitted_nuq()  # the torch search
    ref = nuq.predict_uncertainty(Q)
    driver, real = os.getpid(), nuq_mod._predict_chunk

    def in_a_worker(est, Xc):  # a closure: shipped by value to Ray's workers
        if os.getpid() == driver:
            raise AssertionError("a NUQ chunk ran in the driver process, not in a Ray worker")
        return real(est, Xc)

    monkeypatch.setattr(nuq_mod, "_predict_chunk", in_a_worker)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        register_ray()
        with joblib.parallel_config(backend="ray", n_jobs=2):
            assert type(joblib.parallel.get_active_backend()[0]).__name__ == "RayBackend"
            assert _use_joblib_over_chunks(nuq, 7)
            res = nuq.predict_uncertainty(Q)
    finally:
        ray.shutdown()
    _assert_same(res, ref)
