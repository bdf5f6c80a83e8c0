"""Run experiment tables and write their files."""
from __future__ import annotations

import time
from pathlib import Path

from .profiles import get_profile
from .report import run_metadata, write_table

__all__ = ["TABLES", "run_tables"]

#: Table names in the order ``all`` runs them.
TABLES = ("main", "tsud", "fraction", "kernels", "cost", "bins", "bins_tabular", "tabular")

_TITLES = {
    "main": "Main table: data and model uncertainty of stereo baselines and ours",
    "tsud": "Ablation: TSUD quantile",
    "fraction": "Ablation: fraction of the training data",
    "kernels": "Ablation: NUQ kernel and bandwidth",
    "cost": "Cost of the model-uncertainty estimators",
    "bins": "Ablation: number and spacing of the ordinal bins (stereo)",
    "bins_tabular": "Ablation: number and spacing of the ordinal bins (tabular ODR)",
    "tabular": "Tabular regression: ODR + NUQ against standard uncertainty regressors",
}


def run_tables(tables=("main",), profile="laptop", quick=False, out="bayesrisk-experiments", verbose=1, cache=True,
               **overrides):
    """Run ``tables`` under ``profile`` and write ``<out>/<table>.{md,csv,json}`` (+ plots).

    Parameters
    ----------
    tables : iterable of str
        Names from :data:`TABLES` (or ``"all"``).
    profile : str or Profile
    quick : bool
        Tiny settings: every table in seconds (checks the code path, numbers meaningless).
    out : path
    cache : bool
        Save fitted stereo pipelines in ``<out>/models`` and reuse them in later runs of the
        same profile (tables run in separate processes then train each network once).
    **overrides : Profile fields (e.g. ``dataset="kitti2015", root="/data/kitti", device="cuda"``).

    Returns
    -------
    dict : table name -> {"rows": [...], "paths": {...}, "seconds": float}
    """
    from .profiles import Profile

    tables = list(TABLES) if "all" in tables else list(tables)
    unknown = [t for t in tables if t not in TABLES]
    if unknown:
        raise ValueError(f"unknown table(s) {unknown}; choose from {TABLES} or 'all'")
    prof = profile if isinstance(profile, Profile) else get_profile(profile, quick=quick, **overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = print if verbose else (lambda *a, **k: None)
    ctx = None
    results = {}
    for name in tables:
        t0 = time.perf_counter()
        say(f"[bayesrisk.experiments] {name} (profile {prof.name}{', quick' if prof.quick else ''}) ...", flush=True)
        if name in ("bins_tabular", "tabular"):
            from .tabular import BINS_COLUMNS, TABULAR_COLUMNS, bins_table, tabular_table

            rows, notes = (bins_table if name == "bins_tabular" else tabular_table)(prof)
            columns, evals = (BINS_COLUMNS if name == "bins_tabular" else TABULAR_COLUMNS), None
        else:
            from . import stereo_tables as st

            if ctx is None:
                ctx = st.Context(prof, say=say, cache_dir=out / "models" if cache else None)
            n_loaded = len(ctx.loaded)
            rows, notes, evals = getattr(st, f"{name}_table")(ctx)
            if len(ctx.loaded) > n_loaded:
                notes = list(notes) + [f"Loaded from {out / 'models'} (trained by an earlier run of this profile; "
                                       f"fit times are from that run): {', '.join(ctx.loaded[n_loaded:])}."]
            columns = st.columns_for(name)
        seconds = time.perf_counter() - t0
        meta = run_metadata(prof, seconds)
        paths = write_table(out, name, rows, columns, meta, title=_TITLES[name], notes=notes)
        if evals:
            from .stereo_tables import plot_main

            paths["sparsification"] = plot_main(out / f"{name}_sparsification.png", evals)
        results[name] = {"rows": rows, "paths": {k: str(v) for k, v in paths.items()}, "seconds": seconds}
        say(paths["md"].read_text() if hasattr(paths["md"], "read_text") else "", flush=True)
    return results
