"""Write the generated tables of ``docs/uci_benchmark.md`` from ``docs/results/uci.json``.

``docs/uci_benchmark.md`` marks its tables with ``<!-- generated:uci -->`` …
``<!-- /generated:uci -->``; this script replaces what lies between the markers by the tables
rendered from the JSON written by ``benchmarks/uci.py`` (the reading around them is written by
hand; the numbers never are). Published numbers are quoted as anchors, with their source, in
:data:`PUBLISHED`.

    python3 docs/gen_uci.py            # rewrite docs/uci_benchmark.md in place
    python3 docs/gen_uci.py --check    # exit 1 if the block differs from the JSON
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS))
from gen_results import BLOCK  # noqa: E402  (the generated-block markers of every docs page)

PAGE = DOCS / "uci_benchmark.md"
RESULTS = DOCS / "results" / "uci.json"

#: published mean test NLL (nats, original units of y) on the same 20 splits. NGBoost: Duan et
#: al. 2020, Table 1; deep ensembles: Lakshminarayanan et al. 2017, Table 1; MC dropout: Gal &
#: Ghahramani 2016, the grid-search re-run in their repository (yaringal/DropoutUncertaintyExps,
#: readme at commit fef89d0). See the page for which of them were checked against the source.
PUBLISHED = {
    "NGBoost (paper)": {"yacht": 0.20, "energy": 0.60, "concrete": 3.04, "wine-quality-red": 0.91},
    "deep ensembles (paper)": {"yacht": 1.18, "energy": 1.38, "concrete": 3.06, "wine-quality-red": 0.94},
    "MC dropout (repository)": {"yacht": 1.25, "energy": 1.21, "concrete": 2.93, "wine-quality-red": 0.93},
}
DEFAULT = "default"
ABLATION = "default (no model part)"


def _fmt(value, digits=2):
    if value is None:
        return "–"
    return f"{value:.{digits}f}"


def _pm(entry, key, digits=2):
    if key not in entry:
        return "–"
    return f"{entry[key]:.{digits}f} ± {entry[key + '_se']:.{digits}f}"


def _by(summary):
    return {(s["dataset"], s["method"]): s for s in summary}


def render_tables(result):
    """Markdown of the measured tables and the targets of issue 21 (a string)."""
    summary, meta = result["summary"], result["meta"]
    by = _by(summary)
    datasets = list(dict.fromkeys(s["dataset"] for s in summary))
    methods = list(dict.fromkeys(s["method"] for s in summary))
    n_splits = sorted({s["n_splits"] for s in summary})
    lines = [f"Command: `{meta['command']}`; splits per dataset: "
             f"{', '.join(map(str, n_splits))}; machine: {meta['machine']}; versions: "
             + ", ".join(f"{k} {v}" for k, v in meta["versions"].items())
             + f"; wall time {meta['wall_seconds'] / 60:.1f} min (sum of the runs).", ""]
    if meta.get("merged"):
        lines[-1:-1] = ["", "Runs merged: " + "; ".join(f"`{c}`" for c in meta["merged"]) + "."]
    for d in datasets:
        lines += [f"**{d}** — mean ± standard error over the splits (NLL in nats, RMSE, CRPS and "
                  "width in the units of y; coverage of the 95 % interval in %)", "",
                  "| method | NLL | RMSE | CRPS | 95 % coverage | mean width | fit + predict s | "
                  "model part kept |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in methods:
            e = by.get((d, m))
            if e is None:
                continue
            kept = (f"{e['model_kept']}/{e['n_splits']} (b = {e['model_scale']:.2g})"
                    if "model_kept" in e else "–")
            lines.append(f"| {m} | {_pm(e, 'nll')} | {_pm(e, 'rmse', 3)} | {_pm(e, 'crps', 3)} | "
                         f"{_fmt(e.get('coverage'), 1)} | {_fmt(e.get('width'), 3)} | "
                         f"{_fmt(e.get('seconds'), 2)} | {kept} |")
        pub = " · ".join(f"{name} {values[d]:.2f}" for name, values in PUBLISHED.items() if d in values)
        lines += ["", f"Published NLL on these splits: {pub}.", ""]
    lines += _targets(by, datasets)
    return "\n".join(lines).rstrip("\n") + "\n"


def _targets(by, datasets):
    """The issue's targets for the default, one row per dataset, each marked met or not."""
    if not all((d, DEFAULT) in by for d in datasets):
        return []
    out = ["**Targets for `CalibratedUncertaintyRegressor()`** (met: ✓, not met: ✗)", "",
           "| dataset | NLL − NGBoost's (≤ 0.02) | NLL vs best published DE / MCD | 95 % coverage "
           "in 93–97 | RMSE / HGB alone (≤ 1.05) | seconds / NGBoost's (≤ 1) | "
           "NLL without the model part − with |",
           "|---|---|---|---|---|---|---|"]
    n_pub = 0
    for d in datasets:
        e = by[(d, DEFAULT)]
        cells = [d]
        ng = by.get((d, "NGBoost"))
        cells.append(_mark(e["nll"] - ng["nll"], 0.02) if ng else "–")
        best = min(PUBLISHED[k][d] for k in ("deep ensembles (paper)", "MC dropout (repository)"))
        ok = e["nll"] <= best
        n_pub += ok
        cells.append(f"{e['nll']:.2f} vs {best:.2f} {'✓' if ok else '✗'}")
        cov = e["coverage"]
        cells.append(f"{cov:.1f} {'✓' if 93 <= cov <= 97 else '✗'}")
        hgb = by.get((d, "HGB alone"))
        cells.append(_mark(e["rmse"] / hgb["rmse"], 1.05) if hgb else "–")
        cells.append(_mark(e["seconds"] / ng["seconds"], 1.0) if ng else "–")
        ab = by.get((d, ABLATION))
        cells.append(f"{ab['nll'] - e['nll']:+.3f} (kept {e.get('model_kept', 0)}/{e['n_splits']})"
                     if ab else "–")
        out.append("| " + " | ".join(cells) + " |")
    out += ["", f"Below the best published deep-ensembles / MC-dropout NLL on {n_pub} of "
            f"{len(datasets)} datasets (target: 3 of 4).", ""]
    return out


def _mark(value, limit):
    return f"{value:+.3f} {'✓' if value <= limit else '✗'}" if limit == 0.02 else \
        f"{value:.2f} {'✓' if value <= limit else '✗'}"


def render(text, result):
    """``text`` with its generated block replaced by the tables of ``result``."""
    if not any(m.group("name") == "uci" for m in BLOCK.finditer(text)):
        raise ValueError(f"{PAGE.name} has no <!-- generated:uci --> block")
    return BLOCK.sub(lambda m: m.group(1) + render_tables(result) + m.group(4)
                     if m.group("name") == "uci" else m.group(0), text)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    result = json.loads(RESULTS.read_text())
    text = PAGE.read_text()
    new = render(text, result)
    if "--check" in argv:
        if new != text:
            print(f"{PAGE} is out of date; run python3 docs/gen_uci.py")
            return 1
        return 0
    PAGE.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
