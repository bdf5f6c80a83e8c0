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
    ("bayesrisk.pmf", "PMF statistics on torch logits"),
    ("bayesrisk.losses", "Losses"),
    ("bayesrisk.ordinal", "Ordinal distribution regression"),
    ("bayesrisk.kernels", "Kernels"),
    ("bayesrisk.neighbors", "Neighbour search"),
    ("bayesrisk.nuq", "NUQ kernel regression"),
    ("bayesrisk.meta", "Any regressor + model uncertainty"),
    ("bayesrisk.calibration", "Calibration and conformal intervals"),
    ("bayesrisk.experimental.shift_holdout", "Experimental: risk scales with a shift hold-out"),
    ("bayesrisk.metrics.point", "Metrics: point accuracy"),
    ("bayesrisk.metrics.sparsification", "Metrics: sparsification and AUSE"),
    ("bayesrisk.metrics.intervals", "Metrics: intervals"),
    ("bayesrisk.metrics.proper", "Metrics: proper scores"),
    ("bayesrisk.metrics.selective", "Metrics: risk-coverage"),
    ("bayesrisk.metrics.scorers", "Metrics: scorers"),
    ("bayesrisk.tools.selection", "Selective prediction"),
    ("bayesrisk.tools.curation", "Label-noise curation"),
    ("bayesrisk.tools.acquisition", "Active learning"),
    ("bayesrisk.tools.shift", "Domain shift"),
    ("bayesrisk.baselines", "Baselines (general)"),
    ("bayesrisk.persistence", "Files"),
    ("bayesrisk.scale.sampling", "Scale: pixel sampling"),
    ("bayesrisk.scale.backends", "Scale: joblib backends"),
    ("bayesrisk.scale.dask", "Scale: Dask"),
    ("bayesrisk.scale.distributed", "Scale: distributed training"),
    ("bayesrisk.stereo.io", "Stereo: file formats"),
    ("bayesrisk.stereo.transforms", "Stereo: transforms"),
    ("bayesrisk.stereo.augment", "Stereo: training augmentation"),
    ("bayesrisk.stereo.datasets", "Stereo: datasets"),
    ("bayesrisk.stereo.synthetic", "Stereo: synthetic scenes"),
    ("bayesrisk.stereo.models.gwcnet", "Stereo: GwcNet"),
    ("bayesrisk.stereo.models.feature", "Stereo: GwcNet feature extractor"),
    ("bayesrisk.stereo.models.cost_volume", "Stereo: GwcNet cost volume"),
    ("bayesrisk.stereo.models.aggregation", "Stereo: GwcNet cost aggregation"),
    ("bayesrisk.stereo.models.heads", "Stereo: GwcNet heads"),
    ("bayesrisk.stereo.models.fold", "Stereo: GwcNet batch-norm folding (inference)"),
    ("bayesrisk.stereo.training", "Stereo: training"),
    ("bayesrisk.stereo.inference", "Stereo: running the network"),
    ("bayesrisk.stereo.inference_scale", "Stereo: inference scale"),
    ("bayesrisk.stereo.prediction", "Stereo: prediction result"),
    ("bayesrisk.stereo.uncertainty", "Stereo: uncertainty strategies"),
    ("bayesrisk.stereo.left_right", "Stereo: left-right disagreement (a second model part)"),
    ("bayesrisk.stereo.embeddings", "Stereo: NUQ training set"),
    ("bayesrisk.stereo.calibration", "Stereo: calibration"),
    ("bayesrisk.stereo.config", "Stereo: parameter routing"),
    ("bayesrisk.stereo.model_file", "Stereo: model file"),
    ("bayesrisk.stereo.pipeline", "Stereo: pipeline"),
    ("bayesrisk.stereo.evaluation", "Stereo: evaluation"),
    ("bayesrisk.stereo.baselines", "Stereo: baselines"),
    ("bayesrisk.stereo.sgbm", "Stereo: StereoSGBM"),
    ("bayesrisk.stereo.viz", "Stereo: figures"),
    ("bayesrisk.stereo.tools", "Stereo: uncertainty tools"),
    ("bayesrisk.stereo.cli", "Command line"),
    ("bayesrisk.experiments.runner", "Experiments: the runner (`python -m bayesrisk.experiments`)"),
    ("bayesrisk.experiments.profiles", "Experiments: profiles"),
    ("bayesrisk.experiments.tabular", "Experiments: tabular tables"),
    ("bayesrisk.experiments.stereo_tables", "Experiments: stereo tables"),
    ("bayesrisk.experiments.report", "Experiments: report files"),
    ("bayesrisk.experiments.demo", "Experiments: the demo (`bayesrisk demo`)"),
    ("bayesrisk.experiments.pretrain", "Experiments: the shipped model's recipes"),
    ("bayesrisk.experiments.pretrain_docs", "Experiments: the shipped model's page (docs/pretrained.md)"),
]

#: Public modules that are not sections of their own: packages that re-export names of the
#: modules listed above, and the ``python -m`` entry points.
NOT_LISTED = {
    "bayesrisk": "re-exports the core estimators",
    "bayesrisk.__main__": "entry point of bayesrisk.stereo.cli",
    "bayesrisk.metrics": "re-exports the bayesrisk.metrics modules' public names",
    "bayesrisk.tools": "re-exports the bayesrisk.tools modules' public names",
    "bayesrisk.scale": "re-exports bayesrisk.scale.sampling.sample_pixels",
    "bayesrisk.stereo": "re-exports the stereo modules' main names",
    "bayesrisk.stereo.models": "re-exports bayesrisk.stereo.models.gwcnet and heads",
    "bayesrisk.experiments": "re-exports bayesrisk.experiments.runner and profiles",
    "bayesrisk.experimental": "re-exports the experimental options (bayesrisk.experimental.shift_holdout)",
    "bayesrisk.experiments.__main__": "entry point of bayesrisk.experiments.runner",
}


def public_modules() -> list[str]:
    """Every module of the package whose dotted name has no private (``_``) part."""
    import pkgutil

    import bayesrisk

    names = ["bayesrisk"] + [m.name for m in pkgutil.walk_packages(bayesrisk.__path__, "bayesrisk.")]
    return sorted(n for n in names
                  if n.endswith(".__main__") or not any(p.startswith("_") for p in n.split(".")))


def unlisted_modules() -> list[str]:
    """Public modules that neither have a section nor are in NOT_LISTED nor lie inside a listed package."""
    listed = {name for name, _ in MODULES}
    return [n for n in public_modules()
            if n not in listed and n not in NOT_LISTED and not any(n.startswith(p + ".") for p in listed)]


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


#: conventions shared by every component, written at the top of the page
CONVENTIONS = """## Conventions

- **Prediction intervals.** Every `predict_interval(X, confidence_level)` of the library (NUQ,
  `OrdinalDistributionRegressor`, `BayesRiskRegressor`, `CalibratedUncertaintyRegressor`, the
  baselines, `UncertaintyDecomposition.interval`, the stereo pipeline) returns a pair
  `lo, hi`: of shape (n_samples,) for one level, of shape (n_samples, L) for a list or 1-D array
  of L levels, column `j` for level `j` (target units). MAPIE's (n_samples, 2, L) array is
  `np.stack([lo, hi], axis=1)`.
- **Meta-estimators** (`BayesRiskRegressor`, `CalibratedUncertaintyRegressor`) pass a DataFrame
  to the wrapped estimator untouched and expose `<name>__<param>` of their `None` defaults to
  `set_params` / `GridSearchCV`.
- **Bad input** is refused with a `ValueError`/`TypeError` naming it; where the library handles
  or warns instead, docs/reliability.md says so.
"""


def render() -> str:
    lines = ["# API reference", "", "Generated from the docstrings by `python docs/gen_api.py`; "
             "see each object's docstring (`help(...)`) for parameters, shapes and units.", "",
             CONVENTIONS]
    for modname, title in MODULES:
        module = importlib.import_module(modname)  # every module imports without the extras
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
