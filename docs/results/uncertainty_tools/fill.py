import re, sys
from pathlib import Path
L = Path(__file__).resolve().parent  # the run logs
"""Fill docs/uncertainty_tools.md from the benchmark logs here:
    python docs/results/uncertainty_tools/fill.py docs/results/uncertainty_tools/uncertainty_tools.md.in docs/uncertainty_tools.md
"""

def tab(log, head, scott=False):
    lines = (L / log).read_text().splitlines()
    i = next(k for k, l in enumerate(lines) if l.startswith("## " + head))
    j = i + 2
    out = []
    while j < len(lines) and lines[j].startswith("|"):
        out.append(lines[j]); j += 1
    res = []
    for n, l in enumerate(out):
        if n == 1:
            res.append(l); continue
        # split on " | " boundaries, cells may contain |r|
        cells = [c.strip() for c in re.split(r"\s\|\s", l.strip()[2:-2])]
        new = []
        for c in cells:
            c = c.replace("model (tau^2)", "model (τ²)").replace("tau^2", "τ²")
            c = c.replace("sqrt(U_d + τ²)", "√(U_d + τ²)").replace("sqrt(U_d)", "√U_d").replace("|r|", "\\|r\\|")
            c = c.replace(" +- ", " ± ").replace("area <= random", "area ≤ random")
            c = re.sub(r"^model \((diverse|top)\)$", r"τ² (\1)", c)
            c = c.replace("random (top)", "random")
            m = re.match(r"^(\S+) \*\*best\*\*$", c)
            if m: c = f"**{m.group(1)}**"
            new.append(c)
        if n > 1 and new[1] == "random" and new[-1] == "100%":
            new[-1] = "—"
        res.append("| " + " | ".join(new) + " |")
    return "\n".join(res)

def line(log, prefix):
    return next(l for l in (L / log).read_text().splitlines() if l.startswith(prefix))

def total(log):
    return re.search(r"total (\d+) s wall, (\d+) s CPU", (L / log).read_text()).groups()

tpl = Path(sys.argv[1]).read_text()
out = re.sub(r"\{\{(.*?)\}\}", lambda m: str(eval(m.group(1))), tpl)
Path(sys.argv[2]).write_text(out)
