"""Writing tables (markdown, CSV, JSON), sparsification plots and run metadata."""
from __future__ import annotations

import csv
import io
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from .._files import atomic_write_bytes
from ..stereo.evaluation import COLUMNS as EVALUATION_COLUMNS, format_markdown_table

__all__ = ["run_metadata", "write_table", "plot_sparsification", "STEREO_COLUMNS"]

#: (key, header, format) of the stereo tables: the evaluation columns plus timings. The data
#: column is headed "mean data" because its unit depends on the row (px² for variances, nats
#: for entropy, a probability for confidence).
STEREO_COLUMNS = tuple((key, "mean data" if key == "mean_data" else header, fmt)
                       for key, header, fmt in EVALUATION_COLUMNS) + (
    ("fit_seconds", "fit (s)", "{:.1f}"),
    ("seconds_per_image", "predict (s/img)", "{:.3f}"),
)


def _version(name):
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # noqa: BLE001 - any failure means "not installed"
        return None


def _source_commit():
    """Git commit of the bayesrisk source tree (``+dirty`` with local changes), None outside git."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "") if commit else None


def run_metadata(profile, seconds, extra=None) -> dict:
    """Seeds, versions, machine and wall time of a run."""
    import torch

    from .. import __version__

    meta = {
        "profile": profile.to_dict(),
        "seed": profile.seed,
        "wall_seconds": float(seconds),
        "finished": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": " ".join(sys.argv),
        "source_commit": _source_commit(),
        "versions": {"bayesrisk": __version__, "python": platform.python_version(), "torch": torch.__version__,
                     "numpy": np.__version__, "scikit-learn": _version("scikit-learn"),
                     "scipy": _version("scipy"), "opencv": _version("opencv-python-headless") or _version("opencv-python"),
                     "mapie": _version("mapie"), "ngboost": _version("ngboost")},
        "machine": {"platform": platform.platform(), "machine": platform.machine(),
                    "processor": platform.processor(), "cpu_count": os.cpu_count(),
                    "torch_threads": torch.get_num_threads(),
                    "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None},
    }
    if extra:
        meta.update(extra)
    return meta


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items() if k != "curves"}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically, replacing it (``bayesrisk._files.atomic_write_bytes``)."""
    atomic_write_bytes(text.encode(), path, overwrite=True)


def write_table(out, name, rows, columns, meta, *, title="", notes=(), first=("name", "method")) -> dict:
    """Write ``<out>/<name>.md``, ``.csv`` and ``.json``; returns the paths.

    ``first`` = (key, header) of the first column; the table is :func:`format_markdown_table`'s.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = format_markdown_table(rows, columns, first=first[1], key=first[0])
    v = meta["versions"]
    md = [f"# {title or name}", "", table, ""]
    md += [f"- {n}" for n in notes]
    md += ["", f"Profile `{meta['profile']['name']}`{' (quick)' if meta['profile']['quick'] else ''}, seed "
           f"{meta['seed']}, wall time {meta['wall_seconds']:.1f} s; bayesrisk {v['bayesrisk']}, torch {v['torch']}, "
           f"scikit-learn {v['scikit-learn']}; {meta['machine']['platform']}, {meta['machine']['cpu_count']} CPUs, "
           f"{meta['machine']['torch_threads']} torch threads"
           + (f", GPU {meta['machine']['cuda']}" if meta['machine']['cuda'] else "")
           + (f"; source {meta['source_commit'][:12]}{'+dirty' if meta['source_commit'].endswith('+dirty') else ''}"
              if meta.get("source_commit") else "") + ".", ""]
    paths = {"md": out / f"{name}.md", "csv": out / f"{name}.csv", "json": out / f"{name}.json"}
    write_text(paths["md"], "\n".join(md))
    buf = io.StringIO()
    keys = [first[0]] + [k for k, _, _ in columns]
    writer = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k) for k in keys})
    write_text(paths["csv"], buf.getvalue())
    write_text(paths["json"], json.dumps({"table": name, "rows": _plain(rows), "meta": meta, "notes": list(notes)},
                                          indent=2, default=float))
    return paths


def mean_curve(evaluation, kind):
    """Pixel-weighted mean sparsification curve and oracle of ``kind`` over an evaluation's images."""
    curves, oracles, weights, fr = [], [], [], None
    for r in evaluation.rows:
        c = r.get("curves", {}).get(kind)
        if c is None or not r["n_valid"]:
            continue
        fr = np.asarray(c["fractions"])
        curves.append(c["curve"])
        oracles.append(c["oracle"])
        weights.append(r["n_valid"])
    if fr is None:
        return None
    w = np.asarray(weights, dtype=float)
    return fr, np.average(curves, axis=0, weights=w), np.average(oracles, axis=0, weights=w)


def plot_sparsification(path, named_evaluations, kind="total", title=""):
    """One figure with the mean sparsification curve of each method (and the oracle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    oracle_done = False
    colors = plt.get_cmap("tab20").colors  # 20 distinct colours, then line styles tell curves apart
    for i, (name, ev) in enumerate(named_evaluations):
        res = mean_curve(ev, kind) or mean_curve(ev, "data")
        if res is None:
            continue
        fr, curve, oracle = res
        ax.plot(fr, curve, label=name, color=colors[(2 * i) % 20 + (i // 10) % 2],
                ls=("-", "-.", ":")[(i // 20) % 3], lw=2.0 if name.startswith("ours") else 1.2)
        if not oracle_done:
            ax.plot(fr, oracle, "k--", label="oracle", lw=1.2)
            oracle_done = True
    ax.set_xlabel("fraction of pixels removed")
    ax.set_ylabel("mean error / EPE")
    ax.set_title(title or f"sparsification ({kind} uncertainty)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
