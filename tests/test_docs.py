"""The Python examples in the README and the guides run as written.

The blocks of one document run in order in one namespace, like a reader pasting them into a
session (later blocks may use names defined by earlier ones).
"""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/user_guide.md", "docs/stereo.md", "docs/baselines.md"]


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
