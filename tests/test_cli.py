"""The command line: demo --quick, predict (files and folders), evaluate, clear errors."""
import json
import shutil

import numpy as np
import pytest

from bayesrisk.stereo.cli import main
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
