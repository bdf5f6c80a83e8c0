"""A smoke run of benchmarks/uci.py on a tiny dataset in the UCI folder layout."""
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "uci.py"


def _load_benchmark():
    return load_script(BENCH, "uci_benchmark")


def _run(uci, tmp_path, methods, out, splits=1):
    uci.main(["--data", str(tmp_path / "data"), "--datasets", "toy", "--splits", str(splits),
              "--methods", methods, "--out", str(out)])


def _write_dataset(root, n=80, seed=0):
    """``root/toy``: 3 features and a target, two 90/10 splits (the benchmark's file layout)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 3))
    y = 10 + 5 * np.sin(3 * X[:, 0]) + X[:, 1] + 0.1 * rng.normal(size=n)
    folder = root / "toy"
    folder.mkdir(parents=True)
    np.savetxt(folder / "data.txt", np.column_stack([X, y]))
    np.savetxt(folder / "index_features.txt", [0, 1, 2], fmt="%d")
    np.savetxt(folder / "index_target.txt", [3], fmt="%d")
    np.savetxt(folder / "n_splits.txt", [2], fmt="%d")
    for k in range(2):
        perm = rng.permutation(n)
        np.savetxt(folder / f"index_train_{k}.txt", perm[: n - 8], fmt="%d")
        np.savetxt(folder / f"index_test_{k}.txt", perm[n - 8:], fmt="%d")
    return X, y


def test_summary_is_mean_and_standard_error_over_splits():
    uci = _load_benchmark()
    summary = uci.summarise([{"dataset": "toy", "method": "m", "split": k, "nll": v, "model_kept": v > 1}
                             for k, v in enumerate([1.0, 2.0, 3.0])])
    assert summary[0]["nll"] == 2.0 and np.isclose(summary[0]["nll_se"], 1 / np.sqrt(3))
    assert summary[0]["n_splits"] == 3 and summary[0]["model_kept"] == 2


@pytest.mark.slow
def test_benchmark_writes_csv_rows(tmp_path):
    uci = _load_benchmark()
    _write_dataset(tmp_path / "data")
    out = tmp_path / "uci.csv"
    _run(uci, tmp_path, "old default,HGB alone", out)
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and "rmse" in lines[0] and "coverage" in lines[0]


@pytest.mark.slow
def test_benchmark_scores_the_default_and_its_ablation(tmp_path):
    uci = _load_benchmark()
    _write_dataset(tmp_path / "data")
    out = tmp_path / "uci.json"
    _run(uci, tmp_path, "default,default (no model part),old default,HGB alone", out, splits=2)
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert {r["method"] for r in rows} == {"default", "default (no model part)", "old default", "HGB alone"}
    assert {r["split"] for r in rows} == {0, 1}
    default = [r for r in rows if r["method"] == "default"]
    # RMSE in the units of y (std 3.5), not of the standardised target
    assert all(0 < r["rmse"] < 3 for r in default)
    assert all(np.isfinite(r["nll"]) and 0 <= r["coverage"] <= 100 for r in default)
    assert all("model_kept" in r for r in default) and "nll" not in rows[-1]
    ablation = [r for r in rows if r["method"] == "default (no model part)"]
    assert all(r["model_scale"] == 0 for r in ablation)
    summary = {s["method"]: s for s in result["summary"]}
    assert summary["default"]["n_splits"] == 2 and "nll_se" in summary["default"]
    assert summary["default"]["rmse"] < summary["old default"]["rmse"]


def test_benchmark_refuses_unknown_methods_and_datasets(tmp_path):
    uci = _load_benchmark()
    _write_dataset(tmp_path / "data")
    with pytest.raises(SystemExit):
        uci.main(["--data", str(tmp_path / "data"), "--methods", "nope"])
    with pytest.raises(FileNotFoundError, match="dataset 'missing' not found"):
        uci.main(["--data", str(tmp_path / "data"), "--datasets", "missing", "--methods", "HGB alone"])


def test_merge_lets_a_later_run_replace_rows_of_the_same_method(tmp_path):
    uci = _load_benchmark()

    def run_file(name, rows):
        meta = {"command": name, "machine": "m", "versions": {}, "wall_seconds": 1.0, "level": 0.95}
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"meta": meta, "rows": rows, "summary": []}))
        return str(path)

    row = (lambda method, split, nll: {"dataset": "toy", "method": method, "split": split, "nll": nll})
    first = run_file("first", [row("a", 0, 1.0), row("a", 1, 1.0), row("b", 0, 5.0)])
    second = run_file("second", [row("a", 0, 2.0), row("a", 1, 4.0)])
    out = tmp_path / "merged.json"
    uci.main(["--merge", f"{first},{second}", "--out", str(out)])
    merged = json.loads(out.read_text())
    summary = {s["method"]: s for s in merged["summary"]}
    assert summary["a"]["nll"] == 3.0 and summary["a"]["n_splits"] == 2 and summary["b"]["nll"] == 5.0
    assert merged["meta"]["merged"] == ["first", "second"] and merged["meta"]["wall_seconds"] == 2.0
