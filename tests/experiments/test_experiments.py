"""Experiment runner: profiles, table writing and every table under --quick."""
import json

import pytest

from bayesrisk.experiments import TABLES, get_profile, run_tables
from bayesrisk.experiments.__main__ import main as cli_main
from bayesrisk.experiments.report import run_metadata, write_table
from bayesrisk.stereo.evaluation import format_markdown_table


def test_profiles():
    paper = get_profile("paper")
    assert paper.preset == "paper" and paper.max_disp == 64 and paper.device == "cuda"
    quick = get_profile("paper", quick=True)
    assert quick.max_disp == 16 and quick.device == "cpu" and quick.quick
    assert get_profile("laptop", n_members=3).n_members == 3
    with pytest.raises(ValueError, match="unknown profile field"):
        get_profile("laptop", bogus=1)
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile("desktop")


def test_write_table(tmp_path):
    rows = [{"name": "a", "epe": 1.0, "ci95": 0.5}, {"name": "b", "epe": float("nan")}]
    cols = (("epe", "EPE", "{:.2f}"), ("ci95", "95CI (%)", "{:.1f}"))
    assert "| a | 1.00 | 50.0 |" in format_markdown_table(rows, cols)
    paths = write_table(tmp_path, "t", rows, cols, run_metadata(get_profile("laptop", quick=True), 1.0))
    assert all(p.exists() for p in paths.values())
    meta = json.loads(paths["json"].read_text())["meta"]
    assert meta["seed"] == 0 and meta["versions"]["torch"] and meta["machine"]["cpu_count"]
    assert paths["csv"].read_text().splitlines()[0] == "name,epe,ci95"


def test_bins_tabular_quick(tmp_path):
    res = run_tables(["bins_tabular"], quick=True, out=tmp_path, verbose=0)
    assert (tmp_path / "bins_tabular.md").exists() and len(res["bins_tabular"]["rows"]) == 8


def test_cli_rejects_unknown_table(tmp_path):
    with pytest.raises(SystemExit):
        cli_main(["nope", "--quick", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown table"):
        run_tables(["nope"], quick=True, out=tmp_path)


@pytest.mark.slow
def test_every_table_quick(tmp_path):
    assert cli_main(["all", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    for name in TABLES:
        for ext in ("md", "csv", "json"):
            assert (tmp_path / f"{name}.{ext}").stat().st_size > 0, (name, ext)
    assert (tmp_path / "main_sparsification.png").exists()
    rows = json.loads((tmp_path / "main.json").read_text())["rows"]
    assert any(r["name"].startswith("ours") for r in rows) and any("SEDNet" in r["name"] for r in rows)


def test_fitted_pipelines_are_cached_per_profile(tmp_path):
    first = run_tables(["kernels"], quick=True, out=tmp_path, verbose=0)
    saved = sorted(p.name for p in (tmp_path / "models").iterdir())
    assert any(n.startswith("ours_qNone-") and n.endswith(".bayesrisk") for n in saved)
    second = run_tables(["kernels"], quick=True, out=tmp_path, verbose=0)
    notes = json.loads((tmp_path / "kernels.json").read_text())["notes"]
    assert any("Loaded from" in n and "ours_qNone" in n for n in notes)
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == saved  # nothing rewritten
    for a, b in zip(first["kernels"]["rows"], second["kernels"]["rows"]):
        assert a["epe"] == b["epe"]  # the same network
        assert a["ause_model"] == pytest.approx(b["ause_model"], rel=1e-4)  # NUQ is refitted on load
    # another profile (different seed) does not reuse the file
    run_tables(["kernels"], quick=True, out=tmp_path, verbose=0, seed=1)
    assert len(list((tmp_path / "models").glob("ours_qNone-*.bayesrisk"))) == 2
    run_tables(["kernels"], quick=True, out=tmp_path / "nocache", verbose=0, cache=False)
    assert not (tmp_path / "nocache" / "models").exists()


def test_cache_file_depends_on_profile_and_torch_threads(tmp_path):
    """A network trained with another torch thread count is another network: not reused."""
    import torch

    from bayesrisk.experiments.stereo_tables import Context

    ctx = Context.__new__(Context)  # only the cache naming; no data built
    ctx.profile, ctx.cache_dir = get_profile("laptop", quick=True), tmp_path
    threads = torch.get_num_threads()
    here = ctx._cache_path("ours_qNone")
    try:
        torch.set_num_threads(1 if threads != 1 else 2)
        other_threads = ctx._cache_path("ours_qNone")
    finally:
        torch.set_num_threads(threads)
    assert here.name.startswith("ours_qNone-") and here.parent == tmp_path
    assert other_threads != here and ctx._cache_path("ours_qNone") == here
    ctx.profile = get_profile("laptop", quick=True, seed=1)
    assert ctx._cache_path("ours_qNone") != here


def test_stereo_bins_quick(tmp_path):
    res = run_tables(["bins"], quick=True, out=tmp_path, verbose=0)
    rows = res["bins"]["rows"]
    assert [(r["n_bins"], r["spacing"]) for r in rows] == [(8, "uniform"), (16, "uniform"), (8, "log"), (16, "log")]
    assert rows[2]["min_width"] < rows[0]["min_width"] == rows[0]["max_width"] == 2.0
    assert all(r["epe"] == r["epe"] for r in rows)  # finite


def test_sgbm_range_is_a_profile_field_and_keeps_the_cache_hash():
    from dataclasses import asdict

    prof = get_profile("laptop", quick=True)
    assert prof.sgbm_range == prof.max_disp and "sgbm_max_disp" not in prof.to_dict()
    later = ("sgbm_max_disp", "nuq_target", "calibration_holdout")  # fields added later: absent at their defaults
    assert prof.to_dict() == {k: v for k, v in asdict(prof).items() if k not in later}
    wide = get_profile("laptop", quick=True, sgbm_max_disp=32)
    assert wide.sgbm_range == 32 and wide.to_dict()["sgbm_max_disp"] == 32
    residual = get_profile("laptop", quick=True, nuq_target="scaled_residual")
    assert residual.to_dict()["nuq_target"] == "scaled_residual"


def test_main_table_sgbm_rows_score_its_uncertainty_on_the_same_pixels():
    from bayesrisk.experiments.stereo_tables import Context, _sgbm_evaluations

    ctx = Context(get_profile("laptop", quick=True))
    lr, pkrn = _sgbm_evaluations(ctx)
    a, b = lr.summary(), pkrn.summary()
    assert a["n_valid"] == b["n_valid"] == sum(int(ctx.eval[i]["valid"].sum()) for i in range(len(ctx.eval)))
    assert a["epe"] == pytest.approx(b["epe"])  # one SGBM disparity, two scores
    for s in (a, b):
        assert all(s[k] == s[k] for k in ("ause_data", "ause_total", "aurc_total", "area_total"))
        assert s["ause_model"] != s["ause_model"]  # no model part


def test_demo_calibrates_on_bundled_scenes_it_neither_trains_nor_evaluates_on():
    from bayesrisk.experiments.profiles import build_calibration_data
    from bayesrisk.stereo.datasets import BUNDLED_CALIBRATION_SCENES

    prof = get_profile("demo")
    assert set(BUNDLED_CALIBRATION_SCENES) <= set(prof.calibration_scenes)
    assert not set(prof.calibration_scenes) & (set(prof.train_scenes) | set(prof.eval_scenes))
    cal = build_calibration_data(prof)
    assert len(cal) == len(prof.calibration_scenes)
    assert max(cal[i]["left"].shape[-1] for i in range(len(cal))) < 360  # half of the HalfSize images


def test_calibration_holdout_keeps_blocks_of_the_training_scenes_out_of_training():
    from bayesrisk.experiments.profiles import build_calibration_data, build_stereo_data

    prof = get_profile("demo", quick=True, calibration_holdout=0.25)
    _, nuq_set, _ = build_stereo_data(prof)  # residual targets: the real training scenes
    cal = build_calibration_data(prof)  # the held-out scene(s), then the held-out blocks
    n_scenes = len(prof.calibration_scenes)
    assert len(cal) == n_scenes + len(nuq_set) == n_scenes + len(prof.train_scenes)
    for i in range(len(nuq_set)):
        trained, held = nuq_set[i]["valid"], cal[n_scenes + i]["valid"]
        assert trained.sum() > 0 and held.sum() > 0 and not (trained & held).any()
        assert 0.15 < float(held.sum()) / float((trained | held).sum()) < 0.35
    assert get_profile("demo").calibration_holdout == 0  # the demo calibrates on its held-out scene
    assert build_calibration_data(get_profile("laptop", quick=True)) is None
