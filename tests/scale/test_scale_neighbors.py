"""faiss backends, NUQ's algorithm options at scale, memory-bounded chunked prediction,
and a smoke run of benchmarks/nuq_approx_ause.py on a tiny trained pipeline."""
import json
import pickle
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script
from sklearn.base import clone

from bayesrisk.neighbors import FaissNeighbors, TorchBruteForce, TorchIVF, make_neighbors
from bayesrisk.nuq import NUQKernelRegressor

try:
    import faiss
except ImportError:
    faiss = None
needs_faiss = pytest.mark.skipif(faiss is None, reason="faiss is not installed (pip install 'bayesrisk[scale]')")
pytestmark = pytest.mark.filterwarnings("ignore::bayesrisk.nuq.TruncationWarning")


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6000, 16)) + 30.0  # off the origin: centring matters in float32
    Q = X[:200] + 0.3 * rng.normal(size=(200, 16))
    return X, Q


def _recall(idx, ref):
    return np.mean([len(set(a) & set(b)) / len(b) for a, b in zip(idx, ref)])


@needs_faiss
def test_faiss_flat_is_exact(data):
    X, Q = data
    sq0, i0 = TorchBruteForce().fit(X).kneighbors(Q, 10)
    sq, idx = FaissNeighbors("flat").fit(X).kneighbors(Q, 10)
    np.testing.assert_array_equal(idx, i0)
    np.testing.assert_allclose(sq, sq0, rtol=1e-12)


@needs_faiss
@pytest.mark.parametrize("backend,min_recall", [
    (FaissNeighbors("ivf", nlist=32, nprobe=8, random_state=0), 0.8),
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


@needs_faiss
def test_ivf_short_rows_fall_back_to_exhaustive():
    X = np.random.default_rng(1).normal(size=(400, 4))
    b = FaissNeighbors("ivf", nlist=40, nprobe=1, random_state=0).fit(X)  # lists of ~10 points, k = 30
    sq, idx = b.kneighbors(X[:20], 30)
    assert (idx >= 0).all() and np.isfinite(sq).all()
    assert len(np.unique(idx[0])) == 30


@needs_faiss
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


BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "nuq_approx_ause.py"


def _load_benchmark():
    return load_script(BENCH, "nuq_approx_ause")


@pytest.fixture(scope="module")
def tiny_saved_pipeline(tmp_path_factory):
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
    from bayesrisk.stereo.synthetic import SyntheticStereo

    train = SyntheticStereo(4, height=32, width=64, max_disp=16, seed=0, with_occluded=False)
    pipe = StereoUncertaintyPipeline(max_disp=16, epochs=1, batch_size=2, crop_size=None,
                                     nuq_pixels_per_image=40, random_state=0, verbose=0).fit(train)
    return pipe.save(tmp_path_factory.mktemp("approx") / "tiny.pt")


def test_approx_ause_benchmark_smoke(tiny_saved_pipeline, tmp_path, capsys):
    from bayesrisk.stereo.datasets import BundledMiddlebury
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    bench = _load_benchmark()
    out = tmp_path / "approx.json"
    res = bench.main(["--model", str(tiny_saved_pipeline), "--quick", "--json", str(out)])
    assert json.loads(out.read_text())["rows"] == json.loads(json.dumps(res["rows"]))
    assert "| backend |" in capsys.readouterr().out
    rows = {r["backend"]: r for r in res["rows"]}
    expected = ["torch", "torch-ivf"] + (["faiss-flat", "faiss-ivf", "faiss-hnsw"] if faiss is not None else [])
    assert list(rows) == expected
    assert res["skipped"] == ([] if faiss is not None else ["faiss-flat", "faiss-ivf", "faiss-hnsw"])
    assert res["n_train"] == 160 and res["recall_queries"] > 0
    for r in rows.values():
        assert r["fit_s"] >= 0 and r["predict_s"] > 0 and 0 <= r["recall_at_k"] <= 1
        assert np.isfinite([r["ause_model"], r["ause_total"], r["median_model_ratio"]]).all()
    # the exact row is the pipeline's own evaluation of the same scenes
    pipe = StereoUncertaintyPipeline.load(tiny_saved_pipeline)
    summary = pipe.evaluate(BundledMiddlebury(list(bench.QUICK_SCENES), max_disp=16, downscale=4.0)).summary()
    for key in ("ause_model", "ause_total", "ause_data"):
        assert rows["torch"][key] == pytest.approx(summary[key], rel=1e-12, abs=1e-12)
    if faiss is not None:  # faiss-flat is exact too
        flat = rows["faiss-flat"]
        assert flat["recall_at_k"] == 1.0 and flat["median_model_ratio"] == pytest.approx(1.0, rel=1e-9)
        assert flat["ause_model"] == pytest.approx(rows["torch"]["ause_model"], rel=1e-6)


def test_approx_ause_benchmark_without_faiss(tiny_saved_pipeline, monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)
    res = _load_benchmark().main(["--model", str(tiny_saved_pipeline), "--quick",
                                  "--scenes", "tsukuba", "--backends", "faiss-ivf"])
    assert [r["backend"] for r in res["rows"]] == ["torch"] and res["skipped"] == ["faiss-ivf"]


# --------------------------------------------------------------------------- TorchIVF
def _clustered(n=4000, d=12, n_queries=300, seed=1):
    rng = np.random.default_rng(seed)
    centres = 4.0 * rng.normal(size=(40, d))
    X = centres[rng.integers(0, 40, n)] + rng.normal(size=(n, d)) + 25.0
    Q = X[rng.integers(0, n, n_queries)] + 0.5 * rng.normal(size=(n_queries, d))
    return X, Q


def test_torch_ivf_probing_every_cell_is_exact():
    X, Q = _clustered()
    sq0, i0 = TorchBruteForce().fit(X).kneighbors(Q, 15)
    ivf = TorchIVF(nlist=30, nprobe=1000, query_block=128, random_state=0).fit(X)  # every cell, several query blocks
    sq, idx = ivf.kneighbors(Q, 15)
    assert ivf.nlist_ >= 30 and ivf.slot_ % 16 == 0
    np.testing.assert_array_equal(idx, i0)
    np.testing.assert_allclose(sq, sq0, rtol=1e-12, atol=1e-12)


def test_torch_ivf_is_approximate_with_exact_distances():
    X, Q = _clustered()
    _, i0 = TorchBruteForce().fit(X).kneighbors(Q, 20)
    recalls = {}
    for nprobe in (1, 4, 12):
        sq, idx = TorchIVF(nlist=64, nprobe=nprobe, random_state=0).fit(X).kneighbors(Q, 20)
        recalls[nprobe] = _recall(idx, i0)
        np.testing.assert_allclose(sq, ((X[idx] - Q[:, None]) ** 2).sum(-1), rtol=1e-12)  # exact for its set
        assert np.all(np.diff(sq, axis=1) >= 0) and all(len(set(r)) == 20 for r in idx)
    assert recalls[1] < recalls[4] <= recalls[12] and recalls[12] > 0.97, recalls


def test_torch_ivf_cuts_big_cells_and_falls_back_to_exact_for_short_rows():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(size=(900, 3)), 50 + rng.normal(size=(20, 3))])  # one dense blob
    ivf = TorchIVF(nlist=2, nprobe=1, n_iter=5, max_train_per_list=500, random_state=0).fit(X)  # k-means sees both blobs
    sizes = (ivf._slots.reshape(ivf.nlist_, ivf.slot_) >= 0).sum(1)
    assert sizes.max() <= ivf.slot_ and sizes.sum() == len(X) and ivf.nlist_ > 2  # the blob was cut
    Q = np.array([[50.0, 50.0, 50.0]])  # its cell holds 20 points < k: answered exactly
    sq, idx = ivf.kneighbors(Q, 25)
    sq0, i0 = TorchBruteForce().fit(X).kneighbors(Q, 25)
    np.testing.assert_array_equal(idx, i0)
    np.testing.assert_allclose(sq, sq0)


def test_torch_ivf_pickles_builds_from_strings_and_checks_params():
    X, Q = _clustered(n=1500)
    ivf = TorchIVF(nprobe=3, random_state=0).fit(X)
    sq, idx = ivf.kneighbors(Q, 5)
    sq2, idx2 = pickle.loads(pickle.dumps(ivf)).kneighbors(Q, 5)
    np.testing.assert_array_equal(idx, idx2)
    assert isinstance(make_neighbors("torch-ivf"), TorchIVF)
    with pytest.raises(ValueError, match="nprobe"):
        TorchIVF(nprobe=0).fit(X)
    with pytest.raises(ValueError, match="nlist"):
        TorchIVF(nlist=-1).fit(X)
    huge = np.random.default_rng(0).normal(size=(200, 4)) * 1e19  # float32 keys would overflow
    sq, idx = ivf.fit(huge).kneighbors(huge[:3], 2)  # refit: no stale index of the first fit
    assert idx[:, 0].tolist() == [0, 1, 2] and np.all(sq[:, 0] == 0)


def test_nuq_torch_ivf_knn_rule_uses_exact_neighbours():
    """The "knn" bandwidth is read off exact neighbours whatever the backend, so an
    approximate index changes the neighbour sets only, not the bandwidth."""
    X, Q = _clustered(n=3000)
    y = X[:, 0] + 0.1 * np.random.default_rng(0).normal(size=len(X))
    exact = NUQKernelRegressor(algorithm="torch").fit(X, y)
    approx = NUQKernelRegressor(algorithm=TorchIVF(nlist=64, nprobe=1, random_state=0)).fit(X, y)
    np.testing.assert_array_equal(approx.bandwidth_, exact.bandwidth_)
    assert isinstance(approx.neighbors_, TorchIVF)
    close = NUQKernelRegressor(algorithm=TorchIVF(nlist=64, nprobe=16, random_state=0)).fit(X, y)
    a, e = close.predict_uncertainty(Q), exact.predict_uncertainty(Q)
    assert np.median(np.abs(a.model / e.model - 1)) < 1e-3
    np.testing.assert_allclose(a.mean, e.mean, atol=0.05 * y.std())
