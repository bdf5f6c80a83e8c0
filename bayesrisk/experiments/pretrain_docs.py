"""The generated blocks of docs/pretrained.md, written from the shipped model's records.

:func:`report_markdown` turns one ``finalize.json`` (:func:`bayesrisk.experiments.pretrain.finalize`)
into the tables of the shipped model, :func:`versions_markdown` sets several recorded models side
by side, and :func:`write_pretrained_docs` rewrites both blocks of the page
(``python -m bayesrisk.experiments pretrain docs``).
"""
from __future__ import annotations

import json
from pathlib import Path

from .pretrain import EVAL_GROUPS

__all__ = ["report_markdown", "versions_markdown", "write_pretrained_docs", "SGBM_SCORE_ROWS"]


def report_markdown(result: dict) -> str:
    """The generated part of docs/pretrained.md from a ``finalize.json`` result."""
    from ..stereo.calibration import point_setting

    info, cal = result["training_info"], result["calibration"]
    lines = [
        f"Model `{info['recipe']['name']}`: {info['epochs_trained']} epochs "
        f"({info['training_hours']:.2f} h of training on this machine's CPU), trained at commit "
        f"`{(info['training_commit'] or '?')[:10]}`, finalized at `{(info['finalize_commit'] or '?')[:10]}`, "
        f"torch {info['torch']}.",
        "",
        "| group | method | EPE (px) | D1 (%) | AUSE data | AUSE model | AUSE total | 95CI (%) | mean U_d (px²) | mean U_m (px) | s / pair |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    labels = _sgbm_labels(result)

    def cell(v, fmt, pct=False):
        if v is None or v != v:
            return "–"
        return fmt.format(100 * v if pct else v)

    for r in result["rows"]:
        unc = r["method"] == "ours"
        lines.append(
            f"| {r['group']} | {labels[r['method']]} | {cell(r['epe'], '{:.3f}')} | {cell(r['d1'], '{:.2f}', True)} | "
            + " | ".join(cell(r.get(k), "{:.4f}") if unc or r["method"] in SGBM_SCORE_ROWS else "–"
                         for k in ("ause_data", "ause_model", "ause_total"))
            + f" | {cell(r['ci95'], '{:.2f}', True) if unc else '–'} | {cell(r['mean_data'], '{:.4g}') if unc else '–'}"
            f" | {cell(r['mean_model'], '{:.4g}') if unc else '–'} | {cell(r.get('seconds'), '{:.2f}')} |")
    lines += [
        "",
        f"Calibration on {cal['n_pixels']} pixels of the calibration split: data scale a = {cal['data_scale']:.4g}, "
        f"model scale b = {cal['model_scale']:.4g}, conformal score |e| / total^{cal.get('score_exponent', 0.5):g}; "
        f"raw 95 % coverage there {100 * cal['coverage_before']:.1f} %.",
        "StereoSGBM block sizes tried on the training scenes (EPE px): "
        + ", ".join(f"{b}: {e:.3f}" for b, e in result["sgbm_block_epe"].items()) + ".",
    ]
    lines += _sgbm_ranking_lines(result)
    comp = result.get("compression")
    if comp:
        lines += ["", f"NUQ compression (AUSE model on each group; exact = raw {comp['embedding_dim']}-dim embeddings, "
                      f"every 1/4-grid cell; shipped = {comp['shipped_settings']}):", "",
                  "| group | exact | shipped | difference |", "|---|---|---|---|"]
        for g, v in comp["exact"].items():
            lines.append(f"| {g} | {v:.4f} | {comp['shipped'][g]:.4f} | {comp['shipped'][g] - v:+.4f} |")
        if comp.get("note"):
            lines += ["", f"({comp['note']}.)"]
    points = result.get("point_ablation")
    if points:
        names = list(points)
        lines += ["", "Disparity read from the PMF (EPE px / D1 %, uncalibrated; the network and NUQ are the same; "
                      f"shipped: {point_setting(cal)}):", "",
                  "| group | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for g in points[names[0]]:
            lines.append(f"| {g} | " + " | ".join(f"{points[n][g]['epe']:.3f} / {100 * points[n][g]['d1']:.2f}"
                                                 for n in names) + " |")
    autos = result.get("auto_scale_ablation")
    if autos:
        limits = list(autos)
        lines += ["", "How far \"auto\" may enlarge a pair (`max_auto_scale`; EPE px / D1 % / s per pair, uncalibrated; "
                      f"shipped: {result.get('inference_settings', {}).get('max_auto_scale', '?')}):", "",
                  "| group | " + " | ".join(f"max_auto_scale {v}" for v in limits) + " |", "|---|" + "---|" * len(limits)]
        for g in autos[limits[0]]:
            lines.append(f"| {g} | " + " | ".join(
                f"{autos[v][g]['epe']:.3f} / {100 * autos[v][g]['d1']:.2f} / {cell(autos[v][g].get('seconds'), '{:.2f}')}"
                for v in limits) + " |")
    scales = result.get("scale_ablation")
    if scales:
        lines += ["", "Inference scale (EPE px / D1 % / s per pair; the network is the same):", "",
                  "| group | input size (scale 1) | auto |", "|---|---|---|"]
        for g, v in scales["1.0"].items():
            a = scales["auto"][g]
            lines.append(f"| {g} | {v['epe']:.3f} / {100 * v['d1']:.2f} / {cell(v.get('seconds'), '{:.2f}')} | "
                         f"{a['epe']:.3f} / {100 * a['d1']:.2f} / {cell(a.get('seconds'), '{:.2f}')} |")
    return "\n".join(lines) + "\n"


#: the SGBM rows that carry an uncertainty score (its AUSE goes in the data and total columns)
SGBM_SCORE_ROWS = ("sgbm_tuned", "sgbm_pkrn")


def _sgbm_labels(result: dict) -> dict:
    block = result["sgbm_block"]
    if "sgbm_fill" not in result:  # a record of before the devkit fill: rows without a score
        return {"ours": "ours (shipped)", "sgbm": "StereoSGBM, library settings",
                "sgbm_tuned": f"StereoSGBM, tuned (block {block})"}
    return {"ours": "ours (shipped)", "sgbm": "StereoSGBM, library settings",
            "sgbm_tuned": f"StereoSGBM, tuned (block {block}), score: left-right check",
            "sgbm_pkrn": f"StereoSGBM, tuned (block {block}), score: census PKRN"}


def _sgbm_ranking_lines(result: dict) -> list:
    """How our uncertainty and StereoSGBM's own scores rank their errors, on the same pixels:
    AUSE, the non-normalised sparsification area and the AURC (px); [] for an older record."""
    if "sgbm_fill" not in result:
        return []
    rng = result.get("sgbm_range")
    pkrn = result.get("sgbm_pkrn", {})
    lines = ["", "StereoSGBM's holes are filled as the KITTI devkit does (background interpolation); its search range is "
                 + ("each group's (`EVAL_GROUPS`)" if rng is None else f"{rng} px") + ". Its rows' AUSE is that of its "
                 "own uncertainty score: the left-right check |d_L(x) − d_R(x − d_L(x))| (a second SGBM run on the "
                 f"mirrored pair) or the census PKRN ratio ({', '.join(f'{k} {v}' for k, v in pkrn.items())}; chosen on "
                 "the training scenes by `benchmarks/sgbm_fair.py select`).", "",
              "Ranking of the errors by each uncertainty on the same valid pixels (lower is better; AUSE divides by "
              "the method's own EPE, the sparsification area and the AURC are in px):", "",
              "| group | uncertainty | EPE (px) | AUSE | sparsification area (px) | AURC (px) |", "|---|---|---|---|---|---|"]
    names = {"sgbm_tuned": "StereoSGBM: left-right check", "sgbm_pkrn": "StereoSGBM: census PKRN"}
    for r in result["rows"]:
        if r["method"] == "ours":
            parts = (("data", "ours: data part U_d"), ("total", "ours: calibrated total"))
        elif r["method"] in names:
            parts = (("data", names[r["method"]]),)
        else:
            continue
        for kind, name in parts:
            lines.append(f"| {r['group']} | {name} | {r['epe']:.3f} | {r.get(f'ause_{kind}', float('nan')):.4f} | "
                         f"{r.get(f'area_{kind}', float('nan')):.4f} | {r.get(f'aurc_{kind}', float('nan')):.4f} |")
    return lines


def versions_markdown(results: dict) -> str:
    """Per evaluation group, the rows of several finalized models side by side (``results``:
    model name -> its ``finalize.json``), with the tuned StereoSGBM of the first for reference."""
    from ..stereo.calibration import point_setting

    lines = ["| group | model | epochs | disparity | EPE (px) | D1 (%) | AUSE data | AUSE model | 95CI (%) |",
             "|---|---|---|---|---|---|---|---|---|"]
    first = next(iter(results.values()))
    for group in EVAL_GROUPS:
        for name, result in results.items():
            row = next(r for r in result["rows"] if r["group"] == group and r["method"] == "ours")
            lines.append(f"| {group} | {name} | {result['training_info']['epochs_trained']} | "
                         f"{point_setting(result['calibration'])} | {row['epe']:.3f} | "
                         f"{100 * row['d1']:.2f} | {row['ause_data']:.4f} | {row['ause_model']:.4f} | "
                         f"{100 * row['ci95']:.2f} |")
        sgbm = next(r for r in first["rows"] if r["group"] == group and r["method"] == "sgbm_tuned")
        lines.append(f"| {group} | StereoSGBM, tuned (block {first['sgbm_block']}) | – | – | {sgbm['epe']:.3f} | "
                     f"{100 * sgbm['d1']:.2f} | – | – | – |")
    return "\n".join(lines) + "\n"


def write_pretrained_docs(doc="docs/pretrained.md", records="pretrain", shipped=None) -> Path:
    """Rewrite the generated blocks of ``doc``: ``pretrained`` (:func:`report_markdown` of the
    shipped model's ``<records>/<name>/finalize.json``) and ``pretrained-versions``
    (:func:`versions_markdown` of every ``<records>/*/finalize.json``). Returns the doc path."""
    import re

    from ..stereo.model_file import DEFAULT_PRETRAINED

    doc, records = Path(doc), Path(records)
    results = {f.parent.name: json.loads(f.read_text()) for f in sorted(records.glob("*/finalize.json"))}
    shipped = shipped or DEFAULT_PRETRAINED
    if shipped not in results:
        raise FileNotFoundError(f"no {records / shipped / 'finalize.json'} for the shipped model {shipped!r}")
    text = doc.read_text()
    for tag, body in (("pretrained", report_markdown(results[shipped])), ("pretrained-versions", versions_markdown(results))):
        pattern = re.compile(rf"(<!-- generated:{tag} -->\n).*?(<!-- /generated:{tag} -->)", flags=re.S)
        if not pattern.search(text):
            raise ValueError(f"{doc} has no <!-- generated:{tag} --> block")
        text = pattern.sub(lambda m: m.group(1) + body + m.group(2), text)
    from .._files import atomic_write_bytes

    atomic_write_bytes(text.encode(), doc, overwrite=True)
    return doc
