"""Dask: joblib's dask backend and the blockwise helper give the single-process numbers."""
import numpy as np
import pytest
from conftest import small_fitted_nuq

dask = pytest.importorskip("dask")
da = pytest.importorskip("dask.array")
pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


def test_blockwise_matches_in_memory():
    from bayesrisk.scale.dask import predict_uncertainty_blockwise

    nuq, Q = small_fitted_nuq()
    ref = nuq.predict_uncertainty(Q)
    res = predict_uncertainty_blockwise(nuq, da.from_array(Q, chunks=(128, 3)))
    assert res.mean.shape == (700,)
    mean, data, model = dask.compute(res.mean, res.data, res.model, scheduler="sync")
    np.testing.assert_array_equal(mean, ref.mean)
    np.testing.assert_array_equal(data, ref.data)
    np.testing.assert_array_equal(model, ref.model)
    bound = res.model_bound.compute(scheduler="sync")
    np.testing.assert_allclose(bound, ref.model_bound)
    with pytest.raises(ValueError, match="2-D"):
        predict_uncertainty_blockwise(nuq, da.zeros(5))
    with pytest.raises(TypeError, match="predict_uncertainty"):
        predict_uncertainty_blockwise(object(), da.zeros((5, 6)))


def test_joblib_threading_backend_over_chunks():
    import joblib

    nuq, Q = small_fitted_nuq("kd_tree")
    ref = nuq.predict_uncertainty(Q)
    nuq.set_params(n_jobs=2)
    with joblib.parallel_config(backend="threading"):
        res = nuq.predict_uncertainty(Q)
    np.testing.assert_array_equal(res.model, ref.model)


def test_registered_joblib_backend_receives_the_chunks(monkeypatch):
    """Any registered joblib backend (Ray's is a subclass of joblib's multiprocessing one)
    gets NUQ's chunks, the torch search included."""
    import joblib
    from joblib.parallel import ThreadingBackend

    import bayesrisk.nuq as nuq_mod

    class CustomBackend(ThreadingBackend):
        pass

    joblib.register_parallel_backend("bayesrisk-test", CustomBackend)
    calls = []
    real = nuq_mod._predict_chunk
    monkeypatch.setattr(nuq_mod, "_predict_chunk", lambda est, Xc: calls.append(len(Xc)) or real(est, Xc))
    nuq, Q = small_fitted_nuq()
    ref = nuq.predict_uncertainty(Q)
    assert calls == []  # default: the torch search threads inside each chunk
    with joblib.parallel_config(backend="bayesrisk-test", n_jobs=2):
        res = nuq.predict_uncertainty(Q)
    assert calls == [100] * 7
    np.testing.assert_array_equal(res.model, ref.model)


@pytest.mark.slow  # starting a 2-process LocalCluster takes ~5-15 s on a loaded machine
def test_local_cluster_joblib_and_blockwise():
    distributed = pytest.importorskip("distributed")
    import joblib

    from bayesrisk.nuq import _use_joblib_over_chunks
    from bayesrisk.scale.dask import predict_uncertainty_blockwise

    nuq, Q = small_fitted_nuq()
    ref = nuq.predict_uncertainty(Q)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        workers = set(client.scheduler_info()["workers"])
        assert len(workers) == 2
        with distributed.get_task_stream(client) as stream, joblib.parallel_config(backend="dask"):
            assert _use_joblib_over_chunks(nuq, 7)  # the torch search too goes to the workers
            res = nuq.predict_uncertainty(Q)
        for name in ("mean", "data", "model"):
            np.testing.assert_array_equal(getattr(res, name), getattr(ref, name))
        # where the chunks ran: the scheduler's task stream names the worker of every task; the
        # joblib batches that hold NUQ's chunk function ran there (not in this process)
        chunk_tasks = [t for t in stream.data if "_predict_chunk" in str(t["key"])]
        assert chunk_tasks, f"no NUQ chunk ran on the cluster; tasks: {[t['key'] for t in stream.data][:5]}"
        assert {t["worker"] for t in chunk_tasks} <= workers
        lazy = predict_uncertainty_blockwise(nuq, da.from_array(Q, chunks=(150, 6)))
        mean, _, model = client.compute([lazy.mean, lazy.data, lazy.model], sync=True)
        np.testing.assert_array_equal(mean, ref.mean)
        np.testing.assert_array_equal(model, ref.model)
