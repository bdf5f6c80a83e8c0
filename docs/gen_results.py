"""Copy the generated experiment tables into docs/results.md.

``docs/results.md`` marks each table with ``<!-- generated:NAME -->`` … ``<!-- /generated:NAME -->``;
this script replaces what lies between the markers by the body of ``docs/results/laptop/NAME.md``
(everything after its title line), as written by ``python -m bayesrisk.experiments``. The
reading around the tables is written by hand; the numbers never are.

    python docs/gen_results.py            # rewrite docs/results.md in place
    python docs/gen_results.py --check    # exit 1 if a block differs from its file
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
RESULTS = DOCS / "results.md"
TABLES = DOCS / "results" / "laptop"
BLOCK = re.compile(r"(<!-- generated:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /generated:(?P=name) -->)", re.S)


def table_body(name: str, folder: Path = TABLES) -> str:
    """The generated markdown of table ``name`` without its ``# title`` line."""
    path = folder / f"{name}.md"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run `python -m bayesrisk.experiments {name} --out {folder}`")
    lines = path.read_text().splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join(lines).strip("\n") + "\n"


def render(text: str, folder: Path = TABLES) -> str:
    """``text`` with every generated block replaced by its file's body."""
    return BLOCK.sub(lambda m: m.group(1) + table_body(m.group("name"), folder) + m.group(4), text)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = RESULTS.read_text()
    new = render(text)
    if "--check" in argv:
        stale = [m.group("name") for m in BLOCK.finditer(text) if m.group("body") != table_body(m.group("name"))]
        if stale:
            print(f"docs/results.md is out of date for: {', '.join(stale)}; run python docs/gen_results.py")
            return 1
        return 0
    RESULTS.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
