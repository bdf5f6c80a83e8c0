"""The Python examples in the README and the guides run as written.

The blocks of one document run in order in one namespace, like a reader pasting them into a
session (later blocks may use names defined by earlier ones).
"""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/user_guide.md", "docs/stereo.md", "docs/baselines.md", "docs/calibration.md",
        "docs/metrics.md", "docs/uncertainty_tools.md"]


def _blocks(doc):
    text = (ROOT / doc).read_text()
    return [c for c in re.findall(r"```python\n(.*?)```", text, flags=re.S) if "# doctest: +SKIP" not in c]


@pytest.mark.parametrize("doc", [d for d in DOCS if (ROOT / d).exists()])
def test_examples_run(doc, tmp_path, monkeypatch):
    blocks = _blocks(doc)
    assert blocks, f"{doc} has no Python example"
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__doc_example__"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"<{doc} block {i}>", "exec"), namespace)


def test_results_tables_are_the_generated_files():
    """docs/results.md shows each table exactly as the experiment runner wrote it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_results", ROOT / "docs" / "gen_results.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (ROOT / "docs" / "results.md").read_text()
    blocks = list(gen.BLOCK.finditer(text))
    assert blocks, "docs/results.md has no generated table block"
    for m in blocks:
        assert m.group("body") == gen.table_body(m.group("name")), f"table {m.group('name')} differs from its file"


def _gen_api():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_api", ROOT / "docs" / "gen_api.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen


def test_api_reference_lists_every_public_module():
    """docs/gen_api.py has a section for each public module (or says why it has none)."""
    gen = _gen_api()
    assert gen.unlisted_modules() == [], "add these modules to MODULES (or NOT_LISTED) in docs/gen_api.py"
    assert not [m for m, _ in gen.MODULES if any(p.startswith("_") for p in m.split("."))]


def test_api_reference_is_the_generated_file():
    """docs/api.md is what ``python docs/gen_api.py`` writes now (regenerate it after docstring changes)."""
    assert (ROOT / "docs" / "api.md").read_text() == _gen_api().render()


def test_uncertainty_tools_doc_is_its_template_filled_from_the_logs(tmp_path):
    """docs/uncertainty_tools.md = fill.py(uncertainty_tools.md.in): tables come from the benchmark logs."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    here = root / "docs" / "results" / "uncertainty_tools"
    out = tmp_path / "filled.md"
    subprocess.run([sys.executable, str(here / "fill.py"), str(here / "uncertainty_tools.md.in"), str(out)], check=True)
    assert out.read_text() == (root / "docs" / "uncertainty_tools.md").read_text()


def test_uci_benchmark_page_is_the_generated_file():
    """docs/uci_benchmark.md shows the tables that ``python3 docs/gen_uci.py`` renders from
    docs/results/uci.json (the JSON that benchmarks/uci.py wrote)."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("gen_uci", ROOT / "docs" / "gen_uci.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (ROOT / "docs" / "uci_benchmark.md").read_text()
    result = json.loads((ROOT / "docs" / "results" / "uci.json").read_text())
    assert gen.BLOCK.search(text), "docs/uci_benchmark.md has no generated block"
    assert gen.render(text, result) == text, "run python3 docs/gen_uci.py"
    assert "default" in {s["method"] for s in result["summary"]}
