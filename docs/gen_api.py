"""Generate docs/api.md from the public docstrings: ``python docs/gen_api.py``.

The page lists each public class and function with its signature and the first paragraph of
its docstring, module by module, so it cannot drift from the code.
"""
from __future__ import annotations

import importlib
import inspect
from pathlib import Path

MODULES = [
    ("bayesrisk.decomposition", "Uncertainty results"),
    ("bayesrisk.bins", "Bins"),
    ("bayesrisk.distribution", "Distributions over bins"),
    ("bayesrisk.losses", "Losses"),
    ("bayesrisk.ordinal", "Ordinal distribution regression"),
    ("bayesrisk.kernels", "Kernels"),
    ("bayesrisk.neighbors", "Neighbour search"),
    ("bayesrisk.nuq", "NUQ kernel regression"),
    ("bayesrisk.meta", "Any regressor + model uncertainty"),
    ("bayesrisk.calibration", "Calibration and conformal intervals"),
    ("bayesrisk.metrics", "Metrics"),
    ("bayesrisk.scorers", "Scorers"),
    ("bayesrisk.selection", "Selective prediction"),
    ("bayesrisk.curation", "Label-noise curation"),
    ("bayesrisk.acquisition", "Active learning"),
    ("bayesrisk.shift", "Domain shift"),
    ("bayesrisk.baselines", "Baselines (general)"),
    ("bayesrisk.persistence", "Files"),
    ("bayesrisk._validation", "Validation helpers (parameter constraints, shared checks)"),
    ("bayesrisk.stereo.io", "Stereo: file formats"),
    ("bayesrisk.stereo.transforms", "Stereo: transforms"),
    ("bayesrisk.stereo.datasets", "Stereo: datasets"),
    ("bayesrisk.stereo.synthetic", "Stereo: synthetic scenes"),
    ("bayesrisk.stereo.models.gwcnet", "Stereo: GwcNet"),
    ("bayesrisk.stereo.training", "Stereo: training"),
    ("bayesrisk.stereo.inference", "Stereo: running the network"),
    ("bayesrisk.stereo.pipeline", "Stereo: pipeline"),
    ("bayesrisk.stereo.evaluation", "Stereo: evaluation"),
    ("bayesrisk.stereo.baselines", "Stereo: baselines"),
    ("bayesrisk.stereo.sgbm", "Stereo: StereoSGBM"),
    ("bayesrisk.stereo.viz", "Stereo: figures"),
    ("bayesrisk.experiments.demo", "Experiments: the demo (`bayesrisk demo`)"),
    ("bayesrisk.stereo.tools", "Stereo: uncertainty tools"),
]


def _first_paragraph(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    return doc.split("\n\n")[0].replace("\n", " ").strip()


def _signature(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return "(...)"


def _public_names(module):
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n, v in vars(module).items()
                 if not n.startswith("_") and getattr(v, "__module__", None) == module.__name__
                 and (inspect.isclass(v) or inspect.isfunction(v))]
    return names


def render() -> str:
    lines = ["# API reference", "", "Generated from the docstrings by `python docs/gen_api.py`; "
             "see each object's docstring (`help(...)`) for parameters, shapes and units.", ""]
    for modname, title in MODULES:
        try:
            module = importlib.import_module(modname)
        except ImportError:
            continue
        lines += [f"## {title} — `{modname}`", "", _first_paragraph(module), ""]
        for name in _public_names(module):
            obj = getattr(module, name, None)
            if obj is None or not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            kind = "class" if inspect.isclass(obj) else "def"
            lines.append(f"- **`{kind} {name}{_signature(obj)}`** — {_first_paragraph(obj)}")
            if inspect.isclass(obj):
                for mname, member in inspect.getmembers(obj, inspect.isfunction):
                    if mname.startswith("_") or member.__qualname__.split(".")[0] != obj.__name__:
                        continue
                    lines.append(f"  - `{mname}{_signature(member)}` — {_first_paragraph(member)}")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    out = Path(__file__).with_name("api.md")
    out.write_text(render())
    print(f"wrote {out}")
