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


# --------------------------------------------------------------------------- CLI train faults (fast)
TINY = ["train", "--dataset", "bundled", "--downscale", "4", "--crop", "32", "64", "--max-disp", "32",
        "--epochs", "1", "--batch-size", "2", "--nuq-pixels", "20", "--quiet"]


def test_resume_from_damaged_checkpoint_exits_2(tmp_path, capsys):
    from bayesrisk.stereo.cli import main

    (tmp_path / "checkpoint.bayesrisk").write_bytes(b"\x00" * 100)
    assert main([*TINY, "--out", str(tmp_path), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint.bayesrisk" in err and "not a readable bayesrisk file" in err
    assert (tmp_path / "checkpoint.bayesrisk").read_bytes() == b"\x00" * 100  # left for inspection


def test_resume_with_other_settings_exits_2(tmp_path, capsys):
    from bayesrisk.stereo.cli import main
    from bayesrisk.persistence import save_checked
    from bayesrisk.stereo.training import TrainConfig

    cfg = TrainConfig(epochs=1, batch_size=2, lr=0.5).to_dict()
    save_checked({"train_config": cfg, "model": {}, "optimizer": {}, "history": [], "epoch": 0, "extra": {}},
                 tmp_path / "checkpoint.bayesrisk", kind="stereo-checkpoint")
    assert main([*TINY, "--out", str(tmp_path), "--resume"]) == 2
    assert "different training configuration" in capsys.readouterr().err


def test_model_file_of_another_kind_as_checkpoint_exits_2(tmp_path, capsys):
    from bayesrisk.stereo.cli import main
    from bayesrisk.persistence import save_checked

    save_checked({"x": 1}, tmp_path / "checkpoint.bayesrisk", kind="stereo-pipeline")
    assert main([*TINY, "--out", str(tmp_path), "--resume"]) == 2
    assert "holds a 'stereo-pipeline', expected a 'stereo-checkpoint'" in capsys.readouterr().err


def test_train_refuses_to_overwrite(tmp_path, capsys):
    from bayesrisk.stereo.cli import main

    (tmp_path / "model.bayesrisk").write_bytes(b"old model")
    assert main([*TINY, "--out", str(tmp_path)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "model.bayesrisk").read_bytes() == b"old model"


@pytest.mark.parametrize("args, match", [
    (["--epochs", "0"], "epochs must be an integer >= 1"),
    (["--batch-size", "0"], "batch_size must be an integer >= 1"),
    (["--max-disp", "20"], "max_disp must be a positive multiple of 16"),
    (["--downscale", "-1"], "downscale factor must be >= 1"),
    (["--lr", "nan"], "lr must be a finite number > 0"),
])
def test_train_bad_arguments_exit_2(tmp_path, capsys, args, match):
    from bayesrisk.stereo.cli import main

    assert main([*TINY, "--out", str(tmp_path / "o"), *args]) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "o" / "model.bayesrisk").exists()


def test_train_zero_crop_exit_2(tmp_path, capsys):
    from bayesrisk.stereo.cli import main

    assert main([*TINY, "--out", str(tmp_path / "o"), "--crop", "0", "0"]) == 2
    assert "crop" in capsys.readouterr().err


def test_train_subset_zero_exit_2(tmp_path, capsys):
    from bayesrisk.stereo.cli import main

    assert main([*TINY, "--out", str(tmp_path / "o"), "--subset", "0"]) == 2
    assert "subset" in capsys.readouterr().err


def test_train_bad_nuq_pixels_fails_before_training(tmp_path, capsys):
    from bayesrisk.stereo.cli import main

    assert main([*TINY, "--out", str(tmp_path / "o"), "--nuq-pixels", "0"]) == 2
    assert "nuq_pixels_per_image" in capsys.readouterr().err
    assert not (tmp_path / "o" / "checkpoint.bayesrisk").exists()
