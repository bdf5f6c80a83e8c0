"""The command line: demo --quick, predict (files and folders), evaluate, clear errors."""
import json
import os
import re
import shutil
import stat

import cv2
import numpy as np
import pytest
import torch

from bayesrisk.stereo import datasets as sd
from bayesrisk.stereo.cli import build_parser, main
from bayesrisk.stereo.datasets import BUNDLED_MIDDLEBURY_DIR


@pytest.fixture(scope="module")
def saved_model(tiny_pipeline, tmp_path_factory):
    return tiny_pipeline.save(tmp_path_factory.mktemp("model") / "tiny.bayesrisk")


def _tsukuba_pair(tmp_path):
    src = BUNDLED_MIDDLEBURY_DIR / "tsukuba"
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    shutil.copy(src / "im3.png", tmp_path / "L" / "tsukuba.png")
    shutil.copy(src / "im4.png", tmp_path / "R" / "tsukuba.png")
    return tmp_path / "L", tmp_path / "R"


def test_predict_single_pair_writes_maps(saved_model, tmp_path, capsys):
    left, right = _tsukuba_pair(tmp_path)
    out = tmp_path / "out"
    rc = main(["predict", str(saved_model), str(left / "tsukuba.png"), str(right / "tsukuba.png"),
               "--out", str(out), "--formats", "npy,pfm,png"])
    assert rc == 0
    disp = np.load(out / "tsukuba_disparity.npy")
    assert disp.shape == (288, 384) and np.isfinite(disp).all()
    for name in ("data_uncertainty", "model_uncertainty", "total_uncertainty", "lower", "upper"):
        assert (out / f"tsukuba_{name}.npy").exists()
        assert (out / f"tsukuba_{name}.pfm").exists()
    assert (out / "tsukuba_total_uncertainty.png").exists()
    # nothing is silently overwritten
    rc = main(["predict", str(saved_model), str(left / "tsukuba.png"), str(right / "tsukuba.png"), "--out", str(out)])
    assert rc == 1
    assert "exists" in capsys.readouterr().err


def test_predict_disparity_only_writes_the_disparity_of_the_full_predict(saved_model, tmp_path, capsys):
    left, right = _tsukuba_pair(tmp_path)
    full, alone = tmp_path / "full", tmp_path / "alone"
    pair = [str(left / "tsukuba.png"), str(right / "tsukuba.png")]
    assert main(["predict", str(saved_model), *pair, "--out", str(full), "--formats", "npy"]) == 0
    assert main(["predict", str(saved_model), *pair, "--out", str(alone), "--formats", "npy,kitti",
                 "--disparity-only"]) == 0
    assert "(disparity only)" in capsys.readouterr().out
    assert sorted(p.name for p in alone.iterdir()) == ["tsukuba_disparity.npy", "tsukuba_disparity_kitti.png"]
    np.testing.assert_array_equal(np.load(alone / "tsukuba_disparity.npy"), np.load(full / "tsukuba_disparity.npy"))
    rc = main(["predict", str(saved_model), *pair, "--out", str(tmp_path / "x"), "--disparity-only",
               "--accept-density", "0.5"])
    assert rc != 0 and "--disparity-only computes no uncertainty" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_predict_fast_writes_the_reference_maps_up_to_rounding(saved_model, tmp_path):
    left, right = _tsukuba_pair(tmp_path)
    pair = [str(left / "tsukuba.png"), str(right / "tsukuba.png")]
    ref, fast = tmp_path / "ref", tmp_path / "fast"
    assert main(["predict", str(saved_model), *pair, "--out", str(ref), "--formats", "npy"]) == 0
    assert main(["predict", str(saved_model), *pair, "--out", str(fast), "--formats", "npy", "--fast"]) == 0
    assert sorted(p.name for p in fast.iterdir()) == sorted(p.name for p in ref.iterdir())
    for name in ("tsukuba_disparity.npy", "tsukuba_data_uncertainty.npy"):
        np.testing.assert_allclose(np.load(fast / name), np.load(ref / name), rtol=0, atol=1e-3)


def test_predict_reference_overrides_a_fast_model_and_excludes_fast(saved_model, tmp_path, monkeypatch, capsys):
    """--reference runs the network as trained even when the model file says inference_path='fast'
    (the shipped one does); --fast and --reference together are refused."""
    from bayesrisk.stereo import StereoUncertaintyPipeline

    fast_model = StereoUncertaintyPipeline.load(saved_model).set_params(inference_path="fast").save(tmp_path / "f.bayesrisk")
    seen = []
    real_predict = StereoUncertaintyPipeline.predict

    def spy(self, *a, **k):
        seen.append(self.inference_path)
        return real_predict(self, *a, **k)

    monkeypatch.setattr(StereoUncertaintyPipeline, "predict", spy)
    left, right = _tsukuba_pair(tmp_path)
    pair = [str(left / "tsukuba.png"), str(right / "tsukuba.png")]
    assert main(["predict", str(fast_model), *pair, "--out", str(tmp_path / "a"), "--formats", "npy"]) == 0
    assert main(["predict", str(fast_model), *pair, "--out", str(tmp_path / "b"), "--formats", "npy", "--reference"]) == 0
    assert seen == ["fast", "reference"]
    with pytest.raises(SystemExit):
        main(["predict", str(fast_model), *pair, "--out", str(tmp_path / "c"), "--fast", "--reference"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_predict_folder_reports_failures_and_goes_on(saved_model, tmp_path, capsys):
    left, right = _tsukuba_pair(tmp_path)
    (left / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    (right / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    out = tmp_path / "out"
    rc = main(["predict", str(saved_model), str(left), str(right), "--out", str(out)])
    assert rc == 1
    captured = capsys.readouterr()
    assert "FAIL broken.png" in captured.err
    assert "1 of 2 pairs written" in captured.out
    assert (out / "tsukuba_disparity.npy").exists()


def test_evaluate_bundled_writes_json(saved_model, tmp_path, capsys):
    js = tmp_path / "m.json"
    rc = main(["evaluate", str(saved_model), "--dataset", "bundled", "--max-disp", "16", "--downscale", "4",
               "--json", str(js), "--quiet"])
    assert rc == 0
    data = json.loads(js.read_text())
    assert len(data["per_image"]) == 7 and np.isfinite(data["summary"]["epe"])
    assert "AUSE data" in capsys.readouterr().out


def test_clear_errors(tmp_path, capsys):
    assert main(["predict", str(tmp_path / "missing.bayesrisk"), "a.png", "b.png"]) == 2
    assert "no bayesrisk file" in capsys.readouterr().err
    assert main(["train", "--dataset", "kitti2015", "--root", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    assert "kitti" in capsys.readouterr().err.lower()
    with pytest.raises(SystemExit):
        main(["predict", "m", "a", "b", "--formats", "jpg"])


@pytest.mark.slow
def test_demo_quick_writes_the_report(tmp_path):
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--out", str(out), "--quiet"]) == 0
    for name in ("report.md", "metrics.json", "metrics.csv", "model.bayesrisk", "figure_tsukuba.png",
                 "sparsification_tsukuba.png"):
        assert (out / name).exists(), name
    results = json.loads((out / "metrics.json").read_text())
    assert np.isfinite(results["ours"]["summary"]["epe"]) and np.isfinite(results["sgbm"]["summary"]["epe"])
    assert main(["demo", "--quick", "--out", str(out), "--quiet"]) == 2  # refuses to overwrite


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(0)
    left, right = tmp_path / "a_left.png", tmp_path / "a_right.png"
    img = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    cv2.imwrite(str(left), img)
    cv2.imwrite(str(right), np.roll(img, -3, axis=1))
    return left, right


def _predict(model, pair, out, *extra):
    return main(["predict", str(model), str(pair[0]), str(pair[1]), "--out", str(out), *extra])


pytestmark = pytest.mark.filterwarnings("ignore:the .*-th neighbour still has")


# --------------------------------------------------------------------------- predict over a folder with a corrupt pair; exit codes
@pytest.fixture(scope="module")
def folder_model(tmp_path_factory):
    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # restored: a global thread count changes other tests' training numerics
    try:
        ds = SyntheticStereo(2, height=32, width=64, max_disp=16, seed=0)
        pipe = StereoUncertaintyPipeline(random_state=0, max_disp=16, epochs=1, crop_size=None,
                                         nuq_pixels_per_image=20, verbose=0).fit(ds)
    finally:
        torch.set_num_threads(threads)
    return pipe.save(tmp_path_factory.mktemp("model") / "model.bayesrisk")


def test_cli_predict_folder_goes_on_after_a_corrupt_pair(tmp_path, folder_model, capsys):
    from bayesrisk.stereo.cli import main

    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir()
    right.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png", "c.png"):
        for d in (left, right):
            cv2.imwrite(str(d / name), rng.integers(0, 256, (32, 48, 3), dtype=np.uint8))
    (right / "b.png").write_bytes((right / "b.png").read_bytes()[:60])  # corrupt right view of b
    cv2.imwrite(str(left / "d.png"), rng.integers(0, 256, (32, 48, 3), dtype=np.uint8))  # no right view
    out = tmp_path / "out"
    rc = main(["predict", str(folder_model), str(left), str(right), "--out", str(out), "--formats", "npy"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "FAIL b.png" in err and "b.png" in err.split("FAIL b.png", 1)[1].splitlines()[0]
    assert "FAIL d.png" in err and "not found" in err
    for stem in ("a", "c"):
        d = np.load(out / f"{stem}_disparity.npy")
        assert d.shape == (32, 48) and np.isfinite(d).all()
    assert not list(out.glob("b_*")) and not list(out.glob("d_*"))
    # rerun without --overwrite: existing outputs are not replaced silently
    rc2 = main(["predict", str(folder_model), str(left / "a.png"), str(right / "a.png"), "--out", str(out),
                "--formats", "npy"])
    assert rc2 == 1 and "exists" in capsys.readouterr().err


def test_cli_errors_exit_2(tmp_path, folder_model, capsys):
    from bayesrisk.stereo.cli import main

    assert main(["predict", str(tmp_path / "none.bayesrisk"), "a", "b", "--out", str(tmp_path)]) == 2
    assert "none.bayesrisk" in capsys.readouterr().err
    assert main(["evaluate", str(folder_model), "--dataset", "kitti2015", "--root", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["predict", str(folder_model), "a", "b", "--formats", "tiff"])


def test_dataset_without_root_shows_no_none_path():
    with pytest.raises(sd.DatasetLayoutError) as err:
        sd.make_dataset("kitti2015", None)
    assert "None/" not in str(err.value) and "<root>/" in str(err.value) and "no root given" in str(err.value)


# --------------------------------------------------------------------------- --formats
@pytest.mark.parametrize("formats", [",", " , ", ""])
def test_empty_formats_are_refused(saved_model, pair, tmp_path, formats, capsys):
    with pytest.raises(SystemExit) as exit_:
        _predict(saved_model, pair, tmp_path / "out", "--formats", formats)
    assert exit_.value.code == 2 and "no format" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- one existing output blocks the whole pair
def test_one_existing_output_blocks_the_whole_pair(saved_model, pair, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a_left_total_uncertainty.npy").write_bytes(b"the user's file")
    assert _predict(saved_model, pair, out, "--formats", "npy,png") == 1
    err = capsys.readouterr().err
    assert "FAIL a_left.png" in err and "a_left_total_uncertainty.npy already exists" in err
    assert "--overwrite" in err and "overwrite=True" not in err
    assert sorted(p.name for p in out.iterdir()) == ["a_left_total_uncertainty.npy"]
    assert (out / "a_left_total_uncertainty.npy").read_bytes() == b"the user's file"


# --------------------------------------------------------------------------- SIGKILL during predict
def _dead_pid():
    import subprocess

    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_rerun_after_a_kill_completes_the_half_written_pair(saved_model, pair, tmp_path, capsys):
    out = tmp_path / "out"
    assert _predict(saved_model, pair, out, "--formats", "npy") == 0
    names = sorted(p.name for p in out.iterdir())
    # what a SIGKILL in the middle of the pair leaves: the journal, some outputs, a temporary
    pid = _dead_pid()
    (out / f".a_left.pair-incomplete-{pid}").write_text(json.dumps(names))
    for name in names[3:]:
        (out / name).unlink()
    (out / f".{names[3]}.tmp-{pid}").write_bytes(b"half")
    assert _predict(saved_model, pair, out, "--formats", "npy") == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == names  # journal and temporary gone, pair complete
    # without a journal of a dead run, existing outputs are still protected
    assert _predict(saved_model, pair, out, "--formats", "npy") == 1


# --------------------------------------------------------------------------- formats, dtypes, modes, colour bars
def test_maps_are_float32_files_are_0644_and_kitti_png_is_written(saved_model, pair, tmp_path):
    from bayesrisk.stereo.io import read_kitti_disparity, read_pfm

    out = tmp_path / "out"
    old = os.umask(0o022)
    try:
        assert _predict(saved_model, pair, out, "--formats", "npy,pfm,png,kitti") == 0
    finally:
        os.umask(old)
    for p in out.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p.name
    for name in ("disparity", "model_uncertainty", "total_uncertainty", "model_uncertainty_bound"):
        assert np.load(out / f"a_left_{name}.npy").dtype == np.float32, name
    disp = np.load(out / "a_left_disparity.npy")
    kitti, valid = read_kitti_disparity(out / "a_left_disparity_kitti.png")
    assert valid.all() and np.abs(kitti - disp).max() <= 1 / 512 + 1e-6
    assert np.array_equal(read_pfm(out / "a_left_disparity.pfm"), disp)


def test_png_maps_have_a_colour_bar_and_a_fixed_scale_option(saved_model, pair, tmp_path):
    from bayesrisk.stereo.viz import colorize

    assert _predict(saved_model, pair, tmp_path / "bar", "--formats", "npy,png", "--disp-range", "0", "16") == 0
    assert _predict(saved_model, pair, tmp_path / "plain", "--formats", "png", "--no-colorbar") == 0
    with_bar = cv2.imread(str(tmp_path / "bar" / "a_left_disparity.png"))[..., ::-1]
    plain = cv2.imread(str(tmp_path / "plain" / "a_left_disparity.png"))
    assert plain.shape == (32, 48, 3) and with_bar.shape[0] > 32 and with_bar.shape[1] == 48
    disp = np.load(tmp_path / "bar" / "a_left_disparity.npy")
    assert np.array_equal(with_bar[:32], colorize(disp, cmap="turbo", vmin=0, vmax=16))  # the fixed scale
    with pytest.raises(SystemExit):
        _predict(saved_model, pair, tmp_path / "x", "--disp-range", "5", "1")


# --------------------------------------------------------------------------- inputs checked before outputs are created
def test_predict_checks_inputs_before_creating_the_folder(saved_model, pair, tmp_path, capsys):
    out = tmp_path / "new"
    assert main(["predict", str(saved_model), str(tmp_path / "nope.png"), str(pair[1]), "--out", str(out)]) == 2
    assert "LEFT image" in capsys.readouterr().err and not out.exists()
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n junk")
    assert main(["predict", str(saved_model), str(broken), str(pair[1]), "--out", str(out)]) == 1
    assert not out.exists()  # no pair written: no folder
    assert main(["predict", str(tmp_path / "missing.bayesrisk"), str(pair[0]), str(pair[1]), "--out", str(out)]) == 2
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert _predict(saved_model, pair, afile) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "is a file, expected a folder" in err and "Errno" not in err


def test_model_path_that_is_a_directory(tiny_pipeline, pair, tmp_path, capsys):
    folder = tiny_pipeline.save(tmp_path / "models" / "model.bayesrisk").parent
    assert main(["predict", str(folder), str(pair[0]), str(pair[1])]) == 2
    err = capsys.readouterr().err
    assert "is a directory, expected a bayesrisk file; did you mean" in err and "model.bayesrisk" in err


def test_predict_on_a_text_file_as_model(pair, tmp_path, capsys):
    report = tmp_path / "report.md"
    report.write_text("# not a model\n")
    assert main(["predict", str(report), str(pair[0]), str(pair[1]), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "report.md is not a readable bayesrisk file: not a torch archive" in err and "weights_only" not in err


def test_train_needs_root_and_creates_nothing_on_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--dataset", "kitti2015", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--dataset kitti2015 needs --root" in err and "None" not in err
    assert main(["train", "--dataset", "bundled", "--out", str(out), "--max-disp", "20", "--quiet"]) == 2
    assert "max_disp must be a positive multiple of 16" in capsys.readouterr().err
    assert main(["train", "--dataset", "bundled", "--root", str(tmp_path), "--out", str(out), "--quiet"]) == 2
    assert "--root does not apply to --dataset bundled" in capsys.readouterr().err
    assert main(["train", "--dataset", "bundled", "--out", str(out), "--crop", "0", "0", "--quiet"]) == 2
    assert not out.exists()


def test_evaluate_checks_root_and_json_before_loading_the_model(tmp_path, capsys):
    never = tmp_path / "never-read.bayesrisk"  # does not exist: the cheap checks must speak first
    assert main(["evaluate", str(never), "--dataset", "kitti2015"]) == 2
    assert "needs --root" in capsys.readouterr().err
    js = tmp_path / "m.json"
    js.write_text("{}")
    assert main(["evaluate", str(never), "--dataset", "bundled", "--json", str(js)]) == 2
    err = capsys.readouterr().err
    assert "m.json already exists; pass --overwrite" in err and "overwrite=True" not in err
    assert main(["evaluate", str(never), "--dataset", "bundled", "--json", str(tmp_path / "no" / "m.json")]) == 2
    assert "does not exist" in capsys.readouterr().err and js.read_text() == "{}"


# --------------------------------------------------------------------------- SIGINT in train
def test_sigint_during_train_prints_where_the_checkpoint_is(tmp_path, monkeypatch, capsys):
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    def interrupted(self, dataset, checkpoint_path=None, **kw):
        checkpoint_path.write_bytes(b"epoch 1")
        raise KeyboardInterrupt

    monkeypatch.setattr(StereoUncertaintyPipeline, "fit", interrupted)
    out = tmp_path / "run"
    assert main(["train", "--dataset", "bundled", "--scenes", "tsukuba", "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert str(out / "checkpoint.bayesrisk") in err and "--resume" in err


# --------------------------------------------------------------------------- help and version
def test_every_option_has_help_and_version_is_printed(capsys):
    import argparse

    from bayesrisk import __version__

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"{name} {a.dest}" for name, p in [("bayesrisk", parser), *sub.choices.items()]
               for a in p._actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
               and not a.help]
    assert missing == []
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and __version__ in capsys.readouterr().out


# --------------------------------------------------------------------------- explicit train / evaluation split
def test_evaluation_on_training_scenes_is_refused(tiny_pipeline, tmp_path, capsys):
    from bayesrisk.stereo import StereoUncertaintyPipeline
    from bayesrisk.stereo.datasets import make_dataset

    pipe = StereoUncertaintyPipeline.load(tiny_pipeline.save(tmp_path / "m.bayesrisk"))
    # the case: train --subset 2 and evaluate --subset 2 (same seed) pick the same scenes
    pipe.training_data_ = {"dataset": "BundledMiddlebury", "names": make_dataset("bundled", subset=2).names}
    model = pipe.save(tmp_path / "subset.bayesrisk")
    args = ["evaluate", str(model), "--dataset", "bundled", "--downscale", "4", "--max-disp", "16", "--quiet"]
    assert main([*args, "--subset", "2"]) == 2
    assert "2 of the 2 evaluation pairs were used to train or calibrate this model" in capsys.readouterr().err
    pipe.training_data_ = {"dataset": "BundledMiddlebury", "names": ["tsukuba", "venus"]}
    model = pipe.save(tmp_path / "bundled.bayesrisk")
    args[1] = str(model)
    assert main([*args, "--scenes", "tsukuba,cones"]) == 2
    err = capsys.readouterr().err
    assert "1 of the 2 evaluation pairs were used to train or calibrate this model (tsukuba)" in err
    assert "--allow-train-overlap" in err
    assert main([*args, "--scenes", "cones"]) == 0
    assert main([*args, "--scenes", "tsukuba", "--allow-train-overlap"]) == 0
    assert "training pairs (--allow-train-overlap)" in capsys.readouterr().out
    assert main([*args, "--scenes", "tsukuba,nope"]) == 2
    assert "unknown bundled scene" in capsys.readouterr().err


# --------------------------------------------------------------------------- resume through the CLI
TRAIN = ["train", "--dataset", "bundled", "--scenes", "tsukuba,venus", "--downscale", "4", "--crop", "32", "64",
         "--max-disp", "32", "--epochs", "1", "--batch-size", "2", "--nuq-pixels", "10", "--quiet"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main([*TRAIN, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("change, field", [
    (["--max-disp", "48"], "model_config.max_disp: checkpoint 32, now 48"),
    (["--crop", "32", "32"], "crop_size: checkpoint [32, 64], now [32, 32]"),
    (["--seed", "3"], "seed: checkpoint 0, now 3"),
    (["--scenes", "tsukuba,cones"], "dataset.names_sha256"),
    (["--preset", "paper"], "model_config."),
])
def test_cli_resume_refuses_changed_settings(finished_run, tmp_path, change, field, capsys):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    before = (run / "checkpoint.bayesrisk").read_bytes()
    assert main([*TRAIN, "--out", str(run), "--resume", "--overwrite", *change]) == 2
    err = capsys.readouterr().err
    assert "different training configuration" in err and field in err
    assert (run / "checkpoint.bayesrisk").read_bytes() == before


def test_cli_resume_may_add_epochs(finished_run, tmp_path):
    from bayesrisk.stereo import StereoUncertaintyPipeline

    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    assert main([*TRAIN, "--out", str(run), "--resume", "--overwrite", "--epochs", "2"]) == 0
    assert [h["epoch"] for h in StereoUncertaintyPipeline.load(run / "model.bayesrisk").history_] == [0, 1]
    trained = StereoUncertaintyPipeline.load(run / "model.bayesrisk").training_data_
    assert trained == {"dataset": "BundledMiddlebury", "names": ["tsukuba", "venus"]}


def test_shipped_model_record_guards_its_training_scenes(tiny_pipeline, tmp_path, capsys):
    """(docs/reliability.md S3) the guard read only fit's record, not a recipe's provenance, so the shipped
    model was evaluated on its own training scene Cloth3 without a word."""
    from bayesrisk.stereo import StereoUncertaintyPipeline
    from bayesrisk.stereo.cli import _training_overlap
    from bayesrisk.stereo.datasets import make_dataset

    shipped = StereoUncertaintyPipeline.pretrained()
    assert _training_overlap(shipped, make_dataset("bundled", scenes=["Cloth3", "cones"])) == ["Cloth3"]
    pipe = StereoUncertaintyPipeline.load(tiny_pipeline.save(tmp_path / "m.bayesrisk"))
    pipe.training_data_ = {"recipe": {"name": "x"}, "data": dict(shipped.training_data_["data"])}
    model = pipe.save(tmp_path / "recipe.bayesrisk")
    args = ["evaluate", str(model), "--dataset", "bundled", "--downscale", "4", "--max-disp", "16", "--quiet"]
    assert main([*args, "--scenes", "Cloth3,Reindeer,cones"]) == 2
    assert "2 of the 3 evaluation pairs were used to train or calibrate this model (Cloth3, Reindeer)" \
        in capsys.readouterr().err


# --------------------------------------------------------------------------- folder stems, messages in the CLI's terms, devices
def test_folder_stems_that_collide_are_refused(saved_model, pair, tmp_path, capsys):
    """S8: a.png and a.jpg would write the same outputs; refused before anything is written."""
    left, right = tmp_path / "L", tmp_path / "R"
    left.mkdir(), right.mkdir()
    img = cv2.imread(str(pair[0]))
    for folder in (left, right):
        cv2.imwrite(str(folder / "a.png"), img)
        cv2.imwrite(str(folder / "a.jpg"), img)
    out = tmp_path / "out"
    assert main(["predict", str(saved_model), str(left), str(right), "--out", str(out)]) == 2
    assert "a.jpg and a.png" in capsys.readouterr().err and not out.exists()


def test_cli_messages_speak_the_cli(saved_model, pair, tmp_path, capsys):
    """Weak messages: a 16-bit PNG names --allow-16bit (which now exists); MODEL LEFT without
    RIGHT says a pair is expected; an unknown scene is printed without repr quotes."""
    left16, right16 = tmp_path / "l16.png", tmp_path / "r16.png"
    for src, dst in zip(pair, (left16, right16)):
        cv2.imwrite(str(dst), cv2.imread(str(src)).astype(np.uint16) * 257)
    out = tmp_path / "out"
    assert main(["predict", str(saved_model), str(left16), str(right16), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "pass --allow-16bit" in err and "allow_16bit=True" not in err
    assert main(["predict", str(saved_model), str(left16), str(right16), "--out", str(out), "--allow-16bit"]) == 0
    capsys.readouterr()
    assert main(["predict", str(saved_model), str(pair[0]), "--out", str(tmp_path / "o2")]) == 2
    assert "is a model file, not an image" in capsys.readouterr().err
    assert main(["train", "--dataset", "bundled", "--scenes", "foo", "--out", str(tmp_path / "t"), "--epochs", "1"]) == 2
    err = capsys.readouterr().err
    assert "foo" in err and not err.startswith("error: \"") and not err.startswith("error: '")


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a CPU-only torch")
def test_unavailable_device_is_named_up_front(saved_model, pair, tmp_path, capsys):
    """C3: --device cuda on a CPU-only torch: one clear error (train, predict, check_params,
    pretrained), not a traceback after the work started."""
    from bayesrisk.stereo import StereoUncertaintyPipeline

    with pytest.raises(ValueError, match="CUDA is not available"):
        StereoUncertaintyPipeline(device="cuda").check_params()
    with pytest.raises(ValueError, match="CUDA is not available"):
        StereoUncertaintyPipeline.pretrained(device="cuda")
    assert _predict(saved_model, pair, tmp_path / "o", "--device", "cuda") == 2
    assert "CUDA is not available" in capsys.readouterr().err
    assert main(["train", "--dataset", "bundled", "--out", str(tmp_path / "t"), "--device", "cuda:0"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err and not (tmp_path / "t").exists()


def test_predict_left_right_needs_a_calibration_for_it(tiny_pipeline, tiny_stereo, pair, tmp_path, capsys):
    import copy

    pipe = copy.deepcopy(tiny_pipeline)
    pipe.calibration_ = pipe.other_calibrations_ = None
    pipe.calibrate(tiny_stereo, pixels_per_image=200)  # NUQ's map only
    plain = pipe.save(tmp_path / "plain.bayesrisk")
    assert _predict(plain, pair, tmp_path / "a", "--left-right") == 2
    assert "model parts ['nuq']" in capsys.readouterr().err and not (tmp_path / "a").exists()
    pipe.set_params(left_right=True, left_right_window=3).calibrate(tiny_stereo, pixels_per_image=200)
    both = pipe.set_params(left_right=False).save(tmp_path / "both.bayesrisk")
    assert _predict(both, pair, tmp_path / "b", "--left-right", "--formats", "npy") == 0
    out = capsys.readouterr().out
    assert "ok " in out and re.search(r"b = [0-9.e+-]+ / [0-9.e+-]+\)", out), out
    assert _predict(both, pair, tmp_path / "c", "--formats", "npy") == 0
    lr, alone = (np.load(tmp_path / d / "a_left_model_uncertainty.npy") for d in ("b", "c"))
    assert lr.shape == alone.shape and not np.allclose(lr, alone)
    # evaluate takes the flag too, and refuses it with the same message
    bundled = ["evaluate", "--dataset", "bundled", "--scenes", "cones", "--max-disp", "16", "--downscale", "4",
               "--quiet"]
    assert main([*bundled[:1], str(both), *bundled[1:], "--left-right"]) == 0
    assert "AUSE" in capsys.readouterr().out
    assert main([*bundled[:1], str(plain), *bundled[1:], "--left-right"]) == 2
    assert "model parts ['nuq']" in capsys.readouterr().err
