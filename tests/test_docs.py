"""The Python examples in the README and the user guide run as written."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/user_guide.md", "docs/stereo.md", "docs/baselines.md"]


def _blocks():
    for doc in DOCS:
        path = ROOT / doc
        if not path.exists():
            continue
        for i, code in enumerate(re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)):
            if "# doctest: +SKIP" in code or "<not run>" in code:
                continue
            yield pytest.param(code, id=f"{doc}#{i}")


@pytest.mark.parametrize("code", list(_blocks()))
def test_example_runs(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "<doc>", "exec"), {"__name__": "__doc_example__"})
