"""Kill-and-resume: a CLI training run SIGKILLed in the middle of epoch 2 and resumed with
``--resume`` ends with the same weights as an uninterrupted run with the same seed."""
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from bayesrisk.persistence import load_checked, save_checked
from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo
from bayesrisk.stereo.training import TrainConfig, resume_state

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
    from bayesrisk.persistence import save_checked
    from bayesrisk.stereo.cli import main
    from bayesrisk.stereo.training import TrainConfig

    cfg = TrainConfig(epochs=1, batch_size=2, lr=0.5).to_dict()
    save_checked({"train_config": cfg, "model": {}, "optimizer": {}, "history": [], "epoch": 0, "extra": {}},
                 tmp_path / "checkpoint.bayesrisk", kind="stereo-checkpoint")
    assert main([*TINY, "--out", str(tmp_path), "--resume"]) == 2
    assert "different training configuration" in capsys.readouterr().err


def test_model_file_of_another_kind_as_checkpoint_exits_2(tmp_path, capsys):
    from bayesrisk.persistence import save_checked
    from bayesrisk.stereo.cli import main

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


pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


# --------------------------------------------------------------------------- resume refuses a changed configuration (unit level)
def _resume_with(tmp_path, saved_cfg, now_cfg, saved_extra, now_extra, history=None):
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.Adam(model.parameters())
    path = tmp_path / "checkpoint.bayesrisk"
    done = len(history) if history is not None else 1
    save_checked({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": done - 1,
                  "history": history if history is not None else [{"epoch": 0, "tsud": False}],
                  "train_config": saved_cfg.to_dict(), "extra": saved_extra},
                 path, kind="stereo-checkpoint", overwrite=True)
    return resume_state(path, True, now_cfg, model, opt, "cpu", now_extra)


def test_resume_names_every_changed_field(tmp_path):
    cfg = TrainConfig(epochs=3, seed=1, tsud_quantile=None)
    extra = {"model_config": {"max_disp": 32, "n_bins": None}, "crop_size": [64, 128]}
    with pytest.raises(ValueError) as err:
        _resume_with(tmp_path, cfg, TrainConfig(epochs=3, seed=2, tsud_quantile=None),
                     extra, {"model_config": {"max_disp": 48, "n_bins": None}, "crop_size": [32, 64]})
    text = str(err.value)
    assert "model_config.max_disp: checkpoint 32, now 48" in text
    assert "crop_size: checkpoint [64, 128], now [32, 64]" in text and "seed: checkpoint 1, now 2" in text


def test_resume_may_extend_epochs_but_not_move_tsud_or_shrink(tmp_path):
    extra = {"model_config": {"max_disp": 32}}
    base = TrainConfig(epochs=2, tsud_quantile=None)
    history, start = _resume_with(tmp_path, base, TrainConfig(epochs=5, tsud_quantile=None), extra, extra)
    assert start == 1 and len(history) == 1
    # TSUD: epochs=4 with tsud_start 0.5 starts TSUD at epoch 2; the two epochs done followed epochs=2 (TSUD at 1)
    tsud = TrainConfig(epochs=2, tsud_start=0.5)
    done = [{"epoch": 0, "tsud": False}, {"epoch": 1, "tsud": True}]
    with pytest.raises(ValueError, match=r"epochs: with epochs=4 TSUD would start at epoch 2"):
        _resume_with(tmp_path, tsud, TrainConfig(epochs=4, tsud_start=0.5), extra, extra, done)
    with pytest.raises(ValueError, match=r"the checkpoint has 2 epochs trained, more than the 1 asked for"):
        _resume_with(tmp_path, base, TrainConfig(epochs=1, tsud_quantile=None), extra, extra,
                     [{"epoch": 0, "tsud": False}, {"epoch": 1, "tsud": False}])


def test_resume_may_reschedule_future_epochs_only(tmp_path):
    """A continuation may add decay milestones and keep the TSUD start by a new tsud_start, as
    long as every trained epoch keeps its learning rate and TSUD use."""
    extra = {"model_config": {"max_disp": 32}}
    done = [{"epoch": e, "tsud": e >= 1} for e in range(3)]
    saved = TrainConfig(epochs=3, lr_decay_epochs=(2,), tsud_start=0.2)
    longer = TrainConfig(epochs=10, lr_decay_epochs=(2, 7), tsud_start=0.1)  # TSUD still from epoch 1
    history, start = _resume_with(tmp_path, saved, longer, extra, extra, done)
    assert start == 3 and len(history) == 3
    with pytest.raises(ValueError, match=r"lr_decay_epochs: checkpoint \[2\], now \[1, 7\] changes the learning "
                                         r"rate of trained epoch\(s\) \[2\]"):
        _resume_with(tmp_path, saved, TrainConfig(epochs=10, lr_decay_epochs=(1, 7), tsud_start=0.1),
                     extra, extra, done)
    with pytest.raises(ValueError, match=r"TSUD would start at epoch 5"):
        _resume_with(tmp_path, saved, TrainConfig(epochs=10, lr_decay_epochs=(2,), tsud_start=0.5),
                     extra, extra, done)


def test_pipeline_resume_refuses_other_bins_crop_or_dataset(tmp_path):
    ckpt = tmp_path / "checkpoint.bayesrisk"
    data = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0, with_occluded=False)
    kw = dict(max_disp=16, epochs=1, crop_size=None, nuq_pixels_per_image=10, verbose=0)
    StereoUncertaintyPipeline(**kw).fit(data, checkpoint_path=ckpt)
    other = [(dict(kw, n_bins=8), "model_config.n_bins"), (dict(kw, max_disp=32), "model_config.max_disp"),
             (dict(kw, crop_size=(32, 32)), "crop_size")]
    for params, field in other:
        with pytest.raises(ValueError, match=rf"different training configuration.*{field}"):
            StereoUncertaintyPipeline(**params).fit(data, checkpoint_path=ckpt, resume=True)
    bigger = SyntheticStereo(3, height=32, width=64, max_disp=16, seed=0, with_occluded=False)
    with pytest.raises(ValueError, match=r"dataset.n: checkpoint 2, now 3"):
        StereoUncertaintyPipeline(**kw).fit(bigger, checkpoint_path=ckpt, resume=True)
    more = StereoUncertaintyPipeline(**dict(kw, epochs=2)).fit(data, checkpoint_path=ckpt, resume=True)
    assert [h["epoch"] for h in more.history_] == [0, 1]  # a longer continuation is allowed
