"""faiss backends, NUQ's algorithm options at scale, memory-bounded chunked prediction."""
import pickle
import sys
import tracemalloc

import numpy as np
import pytest
from sklearn.base import clone

from bayesrisk.neighbors import FaissNeighbors, TorchBruteForce, make_neighbors
from bayesrisk.nuq import NUQKernelRegressor

faiss = pytest.importorskip("faiss")
pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6000, 16)) + 30.0  # off the origin: centring matters in float32
    Q = X[:200] + 0.3 * rng.normal(size=(200, 16))
    return X, Q


def _recall(idx, ref):
    return np.mean([len(set(a) & set(b)) / len(b) for a, b in zip(idx, ref)])


def test_faiss_flat_is_exact(data):
    X, Q = data
    sq0, i0 = TorchBruteForce().fit(X).kneighbors(Q, 10)
    sq, idx = FaissNeighbors("flat").fit(X).kneighbors(Q, 10)
    np.testing.assert_array_equal(idx, i0)
    np.testing.assert_allclose(sq, sq0, rtol=1e-12)


@pytest.mark.parametrize("backend,min_recall", [
    (FaissNeighbors("ivf", nlist=32, nprobe=8), 0.8),
    (FaissNeighbors("hnsw", M=16, ef_search=64), 0.9),
])
def test_approximate_backends(data, backend, min_recall):
    X, Q = data
    _, i0 = TorchBruteForce().fit(X).kneighbors(Q, 10)
    sq, idx = backend.fit(X).kneighbors(Q, 10)
    assert sq.shape == idx.shape == (200, 10) and idx.dtype == np.int64
    assert _recall(idx, i0) >= min_recall
    # distances are exact squared distances to the returned points, rows sorted
    np.testing.assert_allclose(sq, ((X[idx] - Q[:, None]) ** 2).sum(-1), rtol=1e-12)
    assert np.all(np.diff(sq, axis=1) >= 0)
    again = pickle.loads(pickle.dumps(backend)).kneighbors(Q, 10)[1]
    np.testing.assert_array_equal(again, idx)


def test_ivf_short_rows_fall_back_to_exhaustive():
    X = np.random.default_rng(1).normal(size=(400, 4))
    b = FaissNeighbors("ivf", nlist=40, nprobe=1).fit(X)  # lists of ~10 points, k = 30
    sq, idx = b.kneighbors(X[:20], 30)
    assert (idx >= 0).all() and np.isfinite(sq).all()
    assert len(np.unique(idx[0])) == 30


def test_nuq_with_faiss_algorithms(data):
    X, Q = data
    y = np.sin(X[:, 0])
    kw = {"bandwidth": 1.0, "n_neighbors": 15}
    ref = NUQKernelRegressor(**kw).fit(X, y).predict_uncertainty(Q)
    flat = NUQKernelRegressor(algorithm="faiss-flat", **kw).fit(X, y).predict_uncertainty(Q)
    np.testing.assert_allclose(flat.mean, ref.mean, rtol=1e-12)
    np.testing.assert_allclose(flat.model, ref.model, rtol=1e-10)
    for alg in ("faiss-ivf", "faiss-hnsw", FaissNeighbors("hnsw", M=8)):
        est = NUQKernelRegressor(algorithm=alg, **kw).fit(X, y)
        res = est.predict_uncertainty(Q)
        # approximate neighbour sets: a missed neighbour only lowers the kernel mass
        assert np.all(np.isfinite(res.model)) and np.median(res.model / ref.model) < 1.2
        assert np.mean(np.abs(res.mean - ref.mean) < 0.1) > 0.9
        r2 = pickle.loads(pickle.dumps(est)).predict_uncertainty(Q)
        np.testing.assert_array_equal(r2.model, res.model)
        assert isinstance(clone(est).algorithm, (str, FaissNeighbors))


def test_missing_faiss_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)
    with pytest.raises(ImportError, match=r"bayesrisk\[scale\]"):
        make_neighbors("faiss-ivf")
    with pytest.raises(ValueError, match="faiss-hnsw"):
        make_neighbors("faiss-lsh")
    with pytest.raises(ValueError, match="index must be"):
        FaissNeighbors("pq").fit(np.zeros((5, 2)))


def test_chunked_predict_memory_is_bounded():
    """float32 queries are cast per chunk; no (n, k) arrays beyond one chunk."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(3000, 8))
    y = X[:, 0]
    nuq = NUQKernelRegressor(bandwidth=0.5, n_neighbors=20, batch_size=2000).fit(X, y)
    Q = rng.normal(size=(100_000, 8)).astype(np.float32)
    ref = nuq.predict_uncertainty(Q[:5000].astype(np.float64))
    tracemalloc.start()
    res = nuq.predict_uncertainty(Q)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    outputs = 4 * 8 * len(Q)               # mean, var, tau2, log mass: 3.2 MB
    full_knn = len(Q) * 20 * 8             # one (n, k) float64 array: 16 MB
    assert peak < outputs + 4e6 < full_knn, peak  # one 2000-query chunk: ~2.5 MB
    np.testing.assert_allclose(res.model[:5000], ref.model, rtol=1e-12)
