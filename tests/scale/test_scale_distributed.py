"""DDP training (bayesrisk.scale.distributed): 2 CPU processes == 1 process, same global batch."""
import os
import subprocess
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from bayesrisk.bins import make_bin_edges
from bayesrisk.persistence import load_checked
from bayesrisk.scale.distributed import DistributedEpochBatches, train_distributed
from bayesrisk.stereo.synthetic import SyntheticStereo
from bayesrisk.stereo.training import CHECKPOINT_KIND, TrainConfig, train_stereo_model

MAX_DISP = 16


class TinyStereo(nn.Module):
    """Two ordinal heads, no BatchNorm (so per-rank batches normalise identically)."""

    heads_weights = (0.5, 1.0)

    def __init__(self):
        super().__init__()
        self.a = nn.Conv2d(6, 8, 3, padding=1)
        self.b = nn.Conv2d(8, MAX_DISP, 3, padding=1)
        self.c = nn.Conv2d(8, MAX_DISP, 1)

    def forward(self, left, right):
        h = torch.relu(self.a(torch.cat([left, right], 1)))
        return {"logits": [self.c(h), self.b(h)]}


def _setup():
    torch.manual_seed(0)
    model = TinyStereo()
    data = SyntheticStereo(5, height=16, width=32, max_disp=MAX_DISP, seed=0, with_occluded=False)
    # global batch 4 over 5 samples: the last batch has 1 sample, rank 1's piece is empty
    cfg = TrainConfig(epochs=2, batch_size=4, lr=1e-2, tsud_quantile=0.9, tsud_start=0.5, seed=3)
    edges = torch.as_tensor(make_bin_edges(MAX_DISP, 0.0, float(MAX_DISP)), dtype=torch.float32)
    return model, data, edges, cfg


def _leave():
    """Both ranks leave together, then exit without the interpreter's teardown.

    Destroying the group while the other rank still tears down its gloo pairs aborted a
    process at exit now and then ("terminate called without an active exception", ~1 run in
    10), and with the barrier it still did rarely (SIGABRT in CI, 2026-12-15), always after the
    behaviour under test had happened and its files were written: gloo's threads are destroyed
    during static destruction. ``os._exit(0)`` skips that teardown (the worker's files are
    closed by then; a failure before this point still fails the test)."""
    dist.barrier()
    dist.destroy_process_group()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _worker(rank, world, tmp):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{tmp}/rendezvous", rank=rank,
                            world_size=world)
    model, data, edges, cfg = _setup()
    hist = train_distributed(model, data, edges, cfg, checkpoint_path=f"{tmp}/ddp.pt", verbose=0)
    torch.save({"hist": hist, "state": model.state_dict()}, f"{tmp}/rank{rank}.pt")
    _leave()


class _BadGroundTruth(torch.utils.data.Dataset):
    """``base`` with one valid pixel of sample ``index`` set to ``value`` (NaN, >= max_disp)."""

    def __init__(self, base, index, value):
        self.base, self.index, self.value = base, index, value

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        item = dict(self.base[i])
        if i == self.index:
            disparity = item["disparity"].clone()
            r, c = torch.nonzero(item["valid"])[0].tolist()
            disparity[r, c] = self.value
            item["disparity"] = disparity
        return item


def _bad_worker(rank, world, tmp, value):
    """Rank 0's piece of the first batch is bad; every rank must stop, none may hang."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{tmp}/rendezvous", rank=rank,
                            world_size=world)
    model, data, edges, cfg = _setup()
    first = DistributedEpochBatches(len(data), cfg.batch_size, 0, world, cfg.seed)
    data = _BadGroundTruth(data, next(iter(first))[0], value)
    try:
        train_distributed(model, data, edges, cfg, verbose=0)
        msg = "no error"
    except ValueError as exc:
        msg = str(exc)
    with open(f"{tmp}/err{rank}.txt", "w") as f:
        f.write(msg)
    _leave()


@pytest.mark.parametrize("value,match", [(float("nan"), "NaN/non-finite values marked valid"),
                                         (MAX_DISP + 4.0, "values >= max_disp=16 marked valid")])
def test_bad_ground_truth_raises_in_the_distributed_loop(tmp_path, value, match):
    """The single-process loop's check_ground_truth, here on one in-process rank (gloo)."""
    model, data, edges, cfg = _setup()
    bad = _BadGroundTruth(data, 2, value)
    with pytest.raises(ValueError, match=match):
        train_stereo_model(model, bad, edges, cfg, verbose=0)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path}/rendezvous", rank=0,
                            world_size=1)
    try:
        model, _, _, _ = _setup()
        with pytest.raises(ValueError, match=rf"batch \[.*'{data[2]['name']}'.*\] \(rank 0\): .*{match}"):
            train_distributed(model, bad, edges, cfg, verbose=0)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # ~10-25 s: two spawned processes importing torch
def test_bad_ground_truth_on_one_rank_stops_both(tmp_path):
    mp.spawn(_bad_worker, args=(2, str(tmp_path), float("nan")), nprocs=2, join=True)
    err0 = (tmp_path / "err0.txt").read_text()
    err1 = (tmp_path / "err1.txt").read_text()
    assert "(rank 0)" in err0 and "NaN" in err0
    assert "other rank(s)" in err1 and "rank 1" in err1


def test_batches_split_the_single_process_batches():
    for n, b, w in [(10, 4, 2), (7, 3, 2), (5, 4, 3)]:
        parts = [list(DistributedEpochBatches(n, b, r, w, seed=1)) for r in range(w)]
        ref = DistributedEpochBatches(n, b, 0, 1, seed=1)
        assert all(len(p) == len(ref) for p in parts)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(1 * 7919 + 0)).tolist()
        glob = [[i for p in parts for i in p[t]] for t in range(len(ref))]
        assert glob == [order[s:s + b] for s in range(0, n, b)]


@pytest.mark.slow  # ~10-25 s: two spawned processes importing torch
def test_two_processes_match_one(tmp_path):
    model, data, edges, cfg = _setup()
    ref_hist = train_stereo_model(model, data, edges, cfg, verbose=0)
    mp.spawn(_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert [h["tsud"] for h in r0["hist"]] == [False, True]
    for h, ref in zip(r0["hist"], ref_hist):
        assert h["loss"] == pytest.approx(ref["loss"], rel=1e-5)
        assert h["pixels_used"] == ref["pixels_used"] and h["pixels_valid"] == ref["pixels_valid"]
    ckpt = load_checked(tmp_path / "ddp.pt", kind=CHECKPOINT_KIND)
    assert ckpt["epoch"] == 1
    for k, v in model.state_dict().items():
        torch.testing.assert_close(r0["state"][k], v, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(r1["state"][k], r0["state"][k], rtol=0, atol=0)
        torch.testing.assert_close(ckpt["model"][k], r0["state"][k], rtol=0, atol=0)
    # rank 0 alone wrote: no temporary or per-rank checkpoint files
    assert sorted(p.name for p in tmp_path.iterdir() if "ddp" in p.name) == ["ddp.pt"]


@pytest.mark.slow
def test_torchrun_cli(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", "29517", "-m", "bayesrisk.scale.distributed", "--synthetic", "4",
           "--height", "32", "--width", "64", "--max-disp", "16", "--batch-size", "2",
           "--checkpoint", str(tmp_path / "c.pt"), "--history", str(tmp_path / "h.json")]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert load_checked(tmp_path / "c.pt", kind=CHECKPOINT_KIND)["epoch"] == 0
    assert (tmp_path / "h.json").exists()
