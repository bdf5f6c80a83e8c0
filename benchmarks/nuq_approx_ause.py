"""Approximate neighbour search in a trained stereo pipeline: recall, time and AUSE.

Loads a saved :class:`~bayesrisk.stereo.pipeline.StereoUncertaintyPipeline`, runs its
network ONCE on the evaluation scenes (default: the bundled Middlebury scenes cones,
teddy, tsukuba and venus, as the experiments evaluate them), then, for every neighbour
backend, refits NUQ with the pipeline's own NUQ parameters (only ``algorithm`` changes) on
the pipeline's NUQ training set (``nuq_train_embeddings_``, ``nuq_train_targets_``) and
reports

- fit and predict time (predict: NUQ on every 1/4-grid cell of the evaluation images,
  mapped to full resolution by the pipeline's own strategy, ``bayesrisk.stereo.uncertainty.NUQMaps``);
- recall@k of the backend's neighbour sets against the exact torch search, on a seeded
  subsample of the evaluation cells (``--recall-queries``);
- AUSE of the model uncertainty and of the total (data + model) against the true error,
  with the pipeline's evaluation protocol (``evaluate_maps`` per image, pixel-weighted
  mean, i.e. ``bayesrisk.metrics.ause_score`` with the paper's defaults), and the
  relative change against the exact row; the median ratio of the model variance to the
  exact one on the valid pixels.

The network part mirrors ``StereoUncertaintyPipeline.predict``/``evaluate``: the same
image conversion (``to_image_tensor``), padding and strips (``run_network``), inference
scale (``resolve_scale``), data maps (``make_data_uncertainty``) and NUQ maps (``NUQMaps``),
so the exact row's AUSE equals
``pipe.evaluate(dataset).summary()`` when the pipeline's NUQ is itself exact.

Usage::

    python benchmarks/nuq_approx_ause.py --model pipe.pt
    python benchmarks/nuq_approx_ause.py --model pipe.pt --nprobe 32 --ef-search 128 --json out.json
    python benchmarks/nuq_approx_ause.py --model pipe.pt --scenes tsukuba,venus --downscale 2
    python benchmarks/nuq_approx_ause.py --model pipe.pt --quick     # 2 scenes at 1/4 size
    # the shipped model on the real validation groups (AUSE model per group), stride 2 and 4:
    python benchmarks/nuq_approx_ause.py --model pretrained --data-root ../shared/data \
        --backends torch,torch-ivf,faiss-ivf --query-strides 2,4

Backends (``--backends``): any NUQ ``algorithm`` string; default ``torch`` (exact, the
reference, always run), ``torch-ivf`` (approximate, no extra dependency; tuned by
``--ivf-nlist``/``--ivf-nprobe``, or ``torch-ivf:NPROBE`` for one row per value),
``coreset:N`` (exact search on N k-means centres weighted by their cluster sizes), ``faiss-flat`` (exact), ``faiss-ivf`` and ``faiss-hnsw``
(approximate; tuned by ``--nlist``/``--nprobe`` and ``--hnsw-m``/``--ef-search``). The
faiss rows are skipped with a note when faiss is not installed. ``--query-strides`` adds
rows that query NUQ on every ``s``-th cell of the 1/4 grid (the pipeline's
``nuq_query_stride``; the first stride is the reference's). ``--data-root`` evaluates the
real validation groups of the shipped model's recipe (``bayesrisk.experiments.pretrain``)
instead of bundled scenes and reports AUSE(model) per group; ``--model pretrained`` loads
the shipped model. The network runs at the pipeline's inference scale, as ``predict`` does.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
import warnings

import numpy as np

EVAL_SCENES = ("cones", "teddy", "tsukuba", "venus")
QUICK_SCENES = ("tsukuba", "venus")
BACKENDS = ("torch", "torch-ivf", "faiss-flat", "faiss-ivf", "faiss-hnsw")
REFERENCE = "torch"


def _has_faiss():
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True


def _algorithm(name, args):
    """The NUQ ``algorithm`` value for a backend name and the tuning flags."""
    from bayesrisk.neighbors import FaissNeighbors, TorchIVF

    if name.startswith("torch-ivf:"):  # torch-ivf:NPROBE
        return TorchIVF(nlist=args.ivf_nlist, nprobe=int(name.split(":")[1]), random_state=0)
    if name == "torch-ivf" and (args.ivf_nlist is not None or args.ivf_nprobe is not None):
        kw = {"nlist": args.ivf_nlist, "random_state": 0}
        if args.ivf_nprobe is not None:
            kw["nprobe"] = args.ivf_nprobe
        return TorchIVF(**kw)
    if name == "faiss-ivf" and (args.nlist is not None or args.nprobe is not None):
        kw = {"nlist": args.nlist, "random_state": 0}
        if args.nprobe is not None:
            kw["nprobe"] = args.nprobe
        return FaissNeighbors("ivf", **kw)
    if name == "faiss-hnsw" and (args.hnsw_m is not None or args.ef_search is not None):
        kw = {"ef_search": args.ef_search}
        if args.hnsw_m is not None:
            kw["M"] = args.hnsw_m
        return FaissNeighbors("hnsw", **kw)
    return name


def pipeline_forward(pipe):
    """``forward(left, right) -> (final-head logits, embeddings)`` of ``pipe``'s network, as its
    ``predict`` runs it (:func:`~bayesrisk.stereo.inference.run_network`: padding and strips)."""
    from bayesrisk.stereo.inference import run_network

    def forward(left, right):
        out = run_network(pipe.model_, left, right, device=pipe.device, max_forward_pixels=pipe.max_forward_pixels)
        return out.logits[-1], out.embedding

    return forward


def evaluation_inputs(pipe, dataset, verbose=True, group=None):
    """Run the network once per image: what the NUQ maps and the metrics need.

    Returns a list of dicts (name, gt, valid, disparity, data, emb, size, factor, group),
    as ``pipe.predict`` + ``evaluate_prediction`` would compute them (at the pipeline's
    inference scale: ``size`` is the resized pair's, ``factor`` the px of the input per px
    of it; the model map is brought back by :func:`model_map`).
    """
    import torch

    from bayesrisk.stereo.inference_scale import resize_images, resize_map, resolve_scale
    from bayesrisk.stereo.prediction import to_image_tensor
    from bayesrisk.stereo.uncertainty import make_data_uncertainty

    edges = torch.as_tensor(pipe.bin_edges_, dtype=torch.float32)
    centers = 0.5 * (edges[1:] + edges[:-1])
    forward, data_strategy = pipeline_forward(pipe), make_data_uncertainty(pipe.data_uncertainty, pipe.point_estimate, pipe.mode_radius)
    images = []
    with torch.no_grad():
        for i in range(len(dataset)):
            sample = dataset[i]
            lt = to_image_tensor(sample["left"], "left")
            rt = to_image_tensor(sample["right"], "right")
            h, w = lt.shape[-2:]
            scale = resolve_scale(pipe.inference_scale, forward, lt, rt, centers, pipe.max_disp)
            if scale != 1.0:
                lt, rt = resize_images(lt, scale), resize_images(rt, scale)
            logits, emb = forward(lt, rt)
            mean, data = data_strategy(logits, centers)
            factor = w / lt.shape[-1]
            if scale != 1.0:
                mean = resize_map(mean, (h, w)) * factor
                data = resize_map(data, (h, w)) * (factor ** 2 if data_strategy.is_variance else 1.0)
            images.append({
                "name": sample.get("name", str(i)),
                "gt": sample["disparity"].numpy(),
                "valid": sample["valid"].numpy(),
                "disparity": mean.numpy().astype(np.float32, copy=False)[0],
                "data": data.numpy().astype(np.float32, copy=False)[0],
                "emb": emb,
                "size": tuple(lt.shape[-2:]),
                "full_size": (h, w),
                "factor": factor,
                "group": group,
            })
            if verbose:
                print(f"  {images[-1]['name']}: {lt.shape[-2]}x{lt.shape[-1]} px (scale {scale:.3g}), "
                      f"{emb.shape[-2] * emb.shape[-1]} cells, {int(images[-1]['valid'].sum())} valid px",
                      flush=True)
    return images


def model_map(view, im):
    """The pipeline's NUQ map of one evaluation image at its input size (px**2)."""
    from bayesrisk.stereo.inference_scale import resize_map
    from bayesrisk.stereo.uncertainty import NUQMaps

    model = NUQMaps(view.nuq_, view.embedding_projection_, view.nuq_query_stride).tau2(im["emb"], im["size"])
    if tuple(im["size"]) != tuple(im.get("full_size", im["size"])):
        model = resize_map(model, im["full_size"]) * im["factor"] ** 2
    return model.numpy().astype(np.float64, copy=False)[0]


def _flat_cells(images):
    return np.concatenate([im["emb"][0].permute(1, 2, 0).reshape(-1, im["emb"].shape[1]).numpy()
                           for im in images])


def run_backend(pipe, images, name, algorithm, recall_queries, reference=None, stride=None):
    """Refit NUQ with ``algorithm`` (and ``nuq_query_stride=stride`` if given), predict the
    maps, score them. Returns (row, extras)."""
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.stereo.evaluation import StereoEvaluation, evaluate_maps

    params = pipe.nuq_.get_params(deep=False)
    params["algorithm"] = algorithm
    view = copy.copy(pipe)  # shares the network; only NUQ differs
    if stride is not None:
        view.nuq_query_stride = stride
    if name.startswith("coreset:"):  # exact search on k-means centres weighted by their cluster sizes
        est, fit_s = _coreset_nuq(pipe, params, int(name.split(":")[1]))
        view.nuq_ = est
    else:
        view.refit_nuq(NUQKernelRegressor(**params))
        est, fit_s = view.nuq_, view.nuq_seconds_
    evaluation, models, predict_s = StereoEvaluation(), [], 0.0
    groups = {}
    for im in images:
        t0 = time.perf_counter()
        model = model_map(view, im)
        seconds = time.perf_counter() - t0
        predict_s += seconds
        models.append(model)
        row_im = evaluate_maps(im["gt"], im["valid"], im["disparity"], data=im["data"], model=model,
                               name=im["name"], seconds=seconds, curves=False)
        evaluation.add(row_im)
        if im.get("group") is not None:
            groups.setdefault(im["group"], StereoEvaluation()).add(row_im)
    summary = evaluation.summary()
    k = est.n_neighbors_
    _, idx = est.neighbors_.kneighbors(recall_queries / est.bandwidth_, k)
    idx = np.asarray(idx, dtype=np.int64)
    label = name if isinstance(algorithm, str) else f"{name} ({_describe(algorithm)})"
    if stride is not None:
        label += f", stride {stride}"
    row = {
        "backend": label,
        "fit_s": fit_s,
        "predict_s": predict_s,
        "recall_at_k": 1.0,
        "ause_model": summary["ause_model"],
        "ause_total": summary["ause_total"],
        "ause_data": summary["ause_data"],
        "rel_ause_model": 0.0,
        "rel_ause_total": 0.0,
        "median_model_ratio": 1.0,
        "groups": {g: ev.summary()["ause_model"] for g, ev in groups.items()},
    }
    if reference is not None:
        ref_idx, ref_models, ref_row = reference
        row["recall_at_k"] = (float("nan") if name.startswith("coreset:")  # other points: no recall
                              else float(np.mean([len(np.intersect1d(a, b)) / k for a, b in zip(idx, ref_idx)])))
        for key in ("ause_model", "ause_total"):
            row[f"rel_{key}"] = (row[key] - ref_row[key]) / ref_row[key] if ref_row[key] else float("nan")
        ref_models = ref_models if len(ref_models) == len(models) else models
        ratios = np.concatenate([
            (m[im["valid"].astype(bool)] / np.maximum(r[im["valid"].astype(bool)], np.finfo(float).tiny))
            for m, r, im in zip(models, ref_models, images)])
        row["median_model_ratio"] = float(np.median(ratios)) if ratios.size else float("nan")
    return row, (idx, models)


def _coreset_nuq(pipe, params, n_centres):
    """NUQ on a k-means coreset of the pipeline's NUQ training set: the centres, weighted by
    their cluster sizes (``sample_weight``), with the clusters' mean targets; exact search."""
    from sklearn.cluster import MiniBatchKMeans

    from bayesrisk.nuq import NUQKernelRegressor

    X, y = np.asarray(pipe.nuq_train_embeddings_, dtype=np.float64), np.asarray(pipe.nuq_train_targets_)
    t0 = time.perf_counter()
    km = MiniBatchKMeans(n_clusters=n_centres, random_state=0, n_init=1, batch_size=8192).fit(X)
    counts = np.bincount(km.labels_, minlength=n_centres).astype(np.float64)
    keep = counts > 0
    target = np.bincount(km.labels_, weights=y, minlength=n_centres)[keep] / counts[keep]
    params = dict(params, algorithm="torch")
    est = NUQKernelRegressor(**params).fit(km.cluster_centers_[keep], target, sample_weight=counts[keep])
    return est, time.perf_counter() - t0


def _describe(algorithm):
    keys = ("nlist", "nprobe") if getattr(algorithm, "index", "ivf") == "ivf" else ("M", "ef_search")
    return ", ".join(f"{k}={getattr(algorithm, k)}" for k in keys)


def format_table(rows):
    groups = list(rows[0].get("groups", {})) if rows else []
    head = ("backend", "fit (s)", "predict (s)", "recall@k", "AUSE model", "Δ model", "AUSE total",
            "Δ total", "median τ² / exact", *(f"AUSE model: {g}" for g in groups))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            f"| {r['backend']} | {r['fit_s']:.2f} | {r['predict_s']:.2f} | {r['recall_at_k']:.3f} | "
            f"{r['ause_model']:.4f} | {100 * r['rel_ause_model']:+.1f} % | {r['ause_total']:.4f} | "
            f"{100 * r['rel_ause_total']:+.1f} % | {r['median_model_ratio']:.3f} |"
            + "".join(f" {r['groups'].get(g, float('nan')):.4f} |" for g in groups))
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True,
                   help="a file written by StereoUncertaintyPipeline.save, or 'pretrained' (the shipped model)")
    p.add_argument("--data-root", default=None,
                   help="evaluate the real validation groups of the shipped model's recipe under this root "
                        "(<root>/real; with --with-test also the bundled test scenes) instead of --scenes")
    p.add_argument("--with-test", action="store_true", help="with --data-root: add the bundled test group")
    p.add_argument("--ivf-nlist", type=int, default=None, help="torch-ivf cells (default round(sqrt(N)))")
    p.add_argument("--ivf-nprobe", type=int, default=None, help="torch-ivf cells probed (default: TorchIVF's)")
    p.add_argument("--query-strides", default=None,
                   help="comma-separated nuq_query_stride values (default: the pipeline's); the reference "
                        "uses the first")
    p.add_argument("--scenes", default=None,
                   help=f"comma-separated bundled Middlebury scenes (default {','.join(EVAL_SCENES)})")
    p.add_argument("--downscale", type=float, default=None, help="downscale the scenes by this factor")
    p.add_argument("--backends", default=",".join(BACKENDS),
                   help=f"NUQ algorithms (default {','.join(BACKENDS)}; {REFERENCE} always runs)")
    p.add_argument("--nlist", type=int, default=None, help="faiss-ivf lists (default round(4 sqrt(N)))")
    p.add_argument("--nprobe", type=int, default=None, help="faiss-ivf lists probed (default 16)")
    p.add_argument("--hnsw-m", type=int, default=None, help="faiss-hnsw graph degree (default 32)")
    p.add_argument("--ef-search", type=int, default=None, help="faiss-hnsw beam (default max(64, 2(k+8)))")
    p.add_argument("--recall-queries", type=int, default=2000,
                   help="evaluation cells on which recall@k is measured (seeded subsample)")
    p.add_argument("--device", default=None, help="torch device of the network (default: as saved)")
    p.add_argument("--quick", action="store_true",
                   help=f"{','.join(QUICK_SCENES)} at 1/4 size (unless --scenes/--downscale), 500 recall queries")
    p.add_argument("--json", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)

    import torch

    from bayesrisk.stereo.datasets import BundledMiddlebury
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline

    scenes = args.scenes.split(",") if args.scenes else list(QUICK_SCENES if args.quick else EVAL_SCENES)
    downscale = args.downscale if args.downscale is not None else (4.0 if args.quick else None)
    n_recall = min(args.recall_queries, 500) if args.quick else args.recall_queries
    pipe = (StereoUncertaintyPipeline.pretrained(device=args.device) if args.model == "pretrained"
            else StereoUncertaintyPipeline.load(args.model, device=args.device))
    pipe.verbose = 0
    if pipe.nuq_ is None:
        raise SystemExit(f"{args.model}: the pipeline has no NUQ (model_uncertainty={pipe.model_uncertainty!r})")
    X = np.asarray(pipe.nuq_train_embeddings_)
    print(f"pipeline {args.model}: max_disp {pipe.max_disp}, NUQ {pipe.nuq_!r} fitted on {len(X)} cells, "
          f"E = {X.shape[1]}; torch threads {torch.get_num_threads()}")
    t0 = time.perf_counter()
    if args.data_root:
        from bayesrisk.experiments.pretrain import EVAL_GROUPS, group_dataset

        images, scenes = [], []
        for group, (source, group_scenes, _) in EVAL_GROUPS.items():
            if source == "bundled" and not args.with_test:
                continue
            print(f"network on {group} {list(group_scenes)}, once:")
            images += evaluation_inputs(pipe, group_dataset(args.data_root, source, group_scenes), group=group)
            scenes += list(group_scenes)
    else:
        dataset = BundledMiddlebury(scenes, max_disp=pipe.max_disp, downscale=downscale)
        print(f"network on {len(dataset)} scene(s) {scenes} (downscale {downscale}), once:")
        images = evaluation_inputs(pipe, dataset)
    network_s = time.perf_counter() - t0
    from bayesrisk.stereo.uncertainty import project

    cells = project(_flat_cells(images), getattr(pipe, "embedding_projection_", None))  # NUQ's features (PCA-reduced when the pipeline has one)
    pick = np.sort(np.random.default_rng(0).choice(len(cells), size=min(n_recall, len(cells)), replace=False))
    recall_q = np.asarray(cells[pick], dtype=np.float64)

    names = [b for b in args.backends.split(",") if b]
    names = [REFERENCE] + [b for b in names if b != REFERENCE]
    skipped = []
    if not _has_faiss():
        skipped = [b for b in names if b.startswith("faiss")]
        names = [b for b in names if not b.startswith("faiss")]
        if skipped:
            print(f"faiss is not installed: skipping {', '.join(skipped)} (pip install 'bayesrisk[scale]')")
    strides = [int(v) for v in args.query_strides.split(",")] if args.query_strides else [None]
    rows, reference = [], None
    for stride in strides:
        for name in names:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", category=UserWarning)  # truncation, as in the pipeline's fit
                row, (idx, models) = run_backend(pipe, images, name, _algorithm(name, args), recall_q, reference,
                                                 stride=stride)
            if reference is None:
                reference = (idx, models, row)
            rows.append(row)
            print(f"  {row['backend']}: fit {row['fit_s']:.2f} s, predict {row['predict_s']:.2f} s, "
                  f"recall@{pipe.nuq_.n_neighbors_} {row['recall_at_k']:.3f}, AUSE model {row['ause_model']:.4f}"
                  + "".join(f", {g} {v:.4f}" for g, v in row["groups"].items()), flush=True)
    result = {
        "model": str(args.model), "scenes": scenes, "downscale": downscale,
        "n_train": len(X), "embedding_dim": int(X.shape[1]), "k": int(pipe.nuq_.n_neighbors_),
        "nuq_params": {k: (v if isinstance(v, (int, float, str, type(None))) else repr(v))
                       for k, v in pipe.nuq_.get_params(deep=False).items()},
        "n_query_cells": len(cells), "n_valid_pixels": int(sum(int(im["valid"].sum()) for im in images)),
        "recall_queries": len(recall_q), "network_s": network_s, "skipped": skipped, "rows": rows,
    }
    print(f"\nN = {len(X)} training cells, E = {X.shape[1]}, k = {result['k']}, {len(cells)} query cells, "
          f"{result['n_valid_pixels']} valid px; network (once) {network_s:.2f} s; Δ = change vs {REFERENCE}\n")
    print(format_table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
