"""TorchBruteForce's selections (torch threshold pruning, numba kernel) against a float64
numpy brute force."""
import numpy as np
import pytest

import bayesrisk.neighbors.brute_force as nb
from bayesrisk.neighbors import TorchBruteForce


@pytest.fixture(params=["torch", "numba"])
def selection(request):
    """Each selection of TorchBruteForce; the numba one only where numba is installed."""
    if request.param == "numba":
        pytest.importorskip("numba")
    return request.param


def _reference(X, Q, k):
    """k smallest squared distances per row, float64, sorted."""
    sq = ((Q[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    return np.sort(sq, axis=1)[:, :k], sq


def _check(X, Q, k, selection="torch", **params):
    nn = TorchBruteForce(n_jobs=1, selection=selection, **params).fit(X)
    sq, idx = nn.kneighbors(Q, k)
    assert nn.selection_ == selection
    ref, full = _reference(X, Q, k)
    assert idx.shape == sq.shape == (len(Q), k)
    assert all(len(set(row)) == k for row in idx.tolist())  # no point returned twice
    np.testing.assert_allclose(sq, np.take_along_axis(full, idx, axis=1), rtol=1e-12)
    np.testing.assert_allclose(sq, ref, rtol=1e-12, atol=1e-12)  # same distances: ties may swap
    return idx


def _count_pool_merges(monkeypatch):
    calls = []
    merge = nb._merge_pool

    def counting(*args):
        calls.append(1)
        return merge(*args)

    monkeypatch.setattr(nb, "_merge_pool", counting)
    return calls


@pytest.mark.parametrize("n,index_block,group,k", [
    (1000, 128, 16, 10),   # 8 blocks, the last one partial (104 points)
    (1000, 96, 32, 25),    # index_block rounded up to a multiple of the group
    (777, 64, 4, 40),      # k + margin close to the block size
    (2000, 4096, 16, 12),  # N < index_block: one block
])
def test_random_data_matches_reference(monkeypatch, selection, n, index_block, group, k):
    rng = np.random.default_rng(n + k)
    X = rng.normal(size=(n, 8)) + 5.0
    Q = np.concatenate([X[:30] + 1e-3 * rng.normal(size=(30, 8)), rng.normal(size=(40, 8)) + 5.0])
    calls = _count_pool_merges(monkeypatch)
    idx = _check(X, Q, k, selection, index_block=index_block, group=group, query_block=32)
    assert np.all(idx[:30, 0] == np.arange(30))
    # the torch selection's pruned path ran wherever there were later blocks
    assert bool(calls) == (selection == "torch" and n > index_block)


def test_ties_and_duplicates(selection):
    rng = np.random.default_rng(1)
    X = rng.integers(0, 3, size=(900, 3)).astype(np.float64)  # 27 distinct points, many copies
    Q = np.concatenate([X[:20], rng.integers(0, 3, size=(20, 3)) + 0.5])
    _check(X, Q, 15, selection, index_block=64, group=8)
    _check(np.ones((300, 4)), np.zeros((5, 4)), 7, selection, index_block=32, group=4)  # all equal


@pytest.mark.parametrize("n,k", [(1, 1), (3, 2), (3, 3), (50, 49), (50, 50), (130, 120)])
def test_tiny_n_and_k_close_to_n(selection, n, k):
    rng = np.random.default_rng(n)
    X = rng.normal(size=(n, 5))
    _check(X, rng.normal(size=(9, 5)), k, selection, index_block=16, group=4)


def test_block_smaller_than_k(selection):
    # k + margin = 18 > index_block = 4: several blocks are merged before a threshold exists
    rng = np.random.default_rng(2)
    X = rng.normal(size=(101, 6))
    _check(X, rng.normal(size=(17, 6)), 10, selection, index_block=4, group=2)


def test_far_queries_and_data_ordered_towards_them(monkeypatch, selection):
    rng = np.random.default_rng(3)
    X = rng.normal(size=(3000, 6))
    far = 1e3 * np.ones((12, 6)) + rng.normal(size=(12, 6))
    calls = _count_pool_merges(monkeypatch)
    _check(X, far, 9, selection, index_block=256, group=16)  # few groups pass the threshold
    assert bool(calls) == (selection == "torch")
    # points sorted by decreasing distance to the queries: every later block beats the
    # threshold, so most blocks take the unpruned fallback
    order = np.argsort(-((X - far[0]) ** 2).sum(1))
    _check(X[order], far, 9, selection, index_block=256, group=16)


def test_numba_threads_pickle_and_auto(monkeypatch):
    pytest.importorskip("numba")
    import pickle

    rng = np.random.default_rng(4)
    X, Q = rng.normal(size=(3000, 7)), rng.normal(size=(600, 7))
    nn = TorchBruteForce(n_jobs=2, query_block=64, index_block=500).fit(X)
    monkeypatch.setattr(nb, "_numba_loaded", lambda: False)  # as in a fresh process
    nn.kneighbors(Q[:5], 3)
    assert nn.selection_ == "torch"  # "auto": too small a search to repay numba's start-up
    monkeypatch.setattr(nb, "AUTO_NUMBA_MIN_PAIRS", len(Q) * len(X))
    sq, idx = nn.kneighbors(Q, 11)
    assert nn.selection_ == "numba"
    monkeypatch.undo()
    nn.kneighbors(Q[:5], 3)
    assert nn.selection_ == "numba"  # loaded now: "auto" takes it for any call
    np.testing.assert_allclose(sq, _reference(X, Q, 11)[0], rtol=1e-12)
    sq2, idx2 = pickle.loads(pickle.dumps(nn)).kneighbors(Q, 11)
    np.testing.assert_array_equal(idx2, idx)
    state = nn.__getstate__()
    del state["selection"]  # pickled by an earlier bayesrisk
    old = TorchBruteForce.__new__(TorchBruteForce)
    old.__setstate__(state)
    np.testing.assert_array_equal(old.kneighbors(Q, 11)[1], idx)


def test_selection_without_numba_and_bad_values(monkeypatch):
    import sys

    import bayesrisk

    monkeypatch.setitem(sys.modules, "numba", None)  # import numba raises ImportError
    monkeypatch.delitem(sys.modules, "bayesrisk.neighbors._select_numba", raising=False)
    monkeypatch.delattr(bayesrisk.neighbors, "_select_numba", raising=False)
    monkeypatch.setattr(nb, "AUTO_NUMBA_MIN_PAIRS", 0)
    monkeypatch.setattr(nb, "_numba_loaded", lambda: False)
    X = np.random.default_rng(5).normal(size=(50, 3))
    nn = TorchBruteForce().fit(X)
    assert nn.kneighbors(X[:2], 1)[1].ravel().tolist() == [0, 1]
    assert nn.selection_ == "torch"
    with pytest.raises(ImportError, match=r"bayesrisk\[fast\]"):
        TorchBruteForce(selection="numba").fit(X)
    with pytest.raises(ValueError, match="selection must be one of"):
        TorchBruteForce(selection="heap").fit(X)
    with pytest.raises(ValueError, match="CPU only"):
        TorchBruteForce(selection="numba", device="cuda").fit(X)


@pytest.mark.parametrize("n_workers", [1, 3])
def test_run_one_thread_workers_covers_every_part_once_with_one_torch_thread(n_workers):
    import threading

    import torch

    from bayesrisk.scale.backends import run_one_thread_workers

    seen, threads, lock = [], set(), threading.Lock()

    def work(part):
        with lock:
            seen.extend(part)
            threads.add((threading.get_ident(), torch.get_num_threads()))

    before = torch.get_num_threads()
    run_one_thread_workers(work, list(range(10)), n_workers)
    assert sorted(seen) == list(range(10))
    assert {n for _, n in threads} == {1}  # every worker (and the inline call) ran one torch thread
    assert len(threads) <= n_workers
    assert torch.get_num_threads() == before  # the caller's setting is restored


def test_run_one_thread_workers_restores_threads_when_work_fails():
    import torch

    from bayesrisk.scale.backends import run_one_thread_workers

    def work(part):
        raise RuntimeError("boom")

    before = torch.get_num_threads()
    with pytest.raises(RuntimeError, match="boom"):
        run_one_thread_workers(work, [0, 1], 2)
    assert torch.get_num_threads() == before
