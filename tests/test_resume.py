"""Kill-and-resume: a CLI training run SIGKILLed in the middle of epoch 2 and resumed with
``--resume`` ends with the same weights as an uninterrupted run with the same seed."""
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from bayesrisk.persistence import load_checked

ARGS = ["--dataset", "bundled", "--downscale", "2", "--crop", "64", "128", "--max-disp", "32",
        "--epochs", "3", "--batch-size", "2", "--nuq-pixels", "50", "--seed", "5", "--quiet"]


def _env():
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")
    return env


def _train(out, *extra, wait=True):
    cmd = [sys.executable, "-m", "bayesrisk", "train", "--out", str(out), *ARGS, *extra]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if wait:
        out_text, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0, out_text
    return proc


@pytest.mark.slow
def test_kill_mid_epoch_and_resume_gives_same_weights(tmp_path):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    _train(ref_dir)

    proc = _train(run_dir, wait=False)
    ckpt = run_dir / "checkpoint.bayesrisk"
    t0 = time.monotonic()
    try:
        while not ckpt.exists():  # written atomically by rename: complete once visible
            assert proc.poll() is None, "training ended before writing the first checkpoint"
            assert time.monotonic() - t0 < 90, "no checkpoint after 90 s"
            time.sleep(0.02)
        time.sleep(0.5)  # an epoch here takes ~2 s: now well inside epoch 2
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (run_dir / "model.bayesrisk").exists()
    state = load_checked(ckpt, kind="stereo-checkpoint")  # the checkpoint survived the kill intact
    assert state["epoch"] == 0, f"killed after epoch {state['epoch'] + 1}, not in the middle of epoch 2"

    # a second run without --resume refuses to clobber the interrupted one
    again = _train(run_dir, wait=False)
    text, _ = again.communicate(timeout=120)
    assert again.returncode == 2 and "--resume" in text

    _train(run_dir, "--resume")
    ref = StereoUncertaintyPipeline.load(ref_dir / "model.bayesrisk")
    res = StereoUncertaintyPipeline.load(run_dir / "model.bayesrisk")
    a, b = ref.model_.state_dict(), res.model_.state_dict()
    assert a.keys() == b.keys()
    worst = max(float((a[k].double() - b[k].double()).abs().max()) if a[k].numel() else 0.0 for k in a)
    assert worst <= 1e-6, f"resumed weights differ from the uninterrupted run by {worst:g}"
    assert [h["epoch"] for h in res.history_] == [0, 1, 2]
    assert torch.equal(torch.as_tensor(ref.nuq_train_targets_), torch.as_tensor(res.nuq_train_targets_))
