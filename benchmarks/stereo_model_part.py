"""Which model part carries information on a stereo model: NUQ variants side by side (issue 26).

On the shipped model (or any finalized model file) every variant gets the same network outputs:
each scene of the training, calibration, val-real and test splits of
``bayesrisk.experiments.pretrain`` is predicted once as ``predict`` does (``inference_scale``
"auto"), and its 1/4-grid embeddings, the network-resolution disparity and data map, the
input-size maps and the ground truth are cached (``--cache``). A variant is a NUQ fit plus the
model map read from it (on the cells and upsampled as :class:`bayesrisk.stereo.uncertainty.NUQMaps` does):

- disparity targets: the file's NUQ before this study (ground-truth disparities of the stored
  training cells, bandwidth "knn"): map = tau**2 (the paper's NUQ), or the disagreement
  (network disparity - NUQ mean)**2 per cell;
- residual targets: NUQ on the network's residuals (its disparity minus the ground truth) of
  cells of the real training scenes at the inference scale: map = b_hat**2 (the squared kernel
  mean: the network's local bias; ``nuq_target="residual"``) or b_hat**2 + tau**2;
- scaled residual targets: the residuals divided by the square root of the cell's data variance
  (+ floor), map = that cell variance times b_hat**2 (``nuq_target="scaled_residual"``),
  times b_hat**2 + tau**2, or times max(b_hat**2 - tau**2, 0) (debiased);
- with ``--factors``, the residual NUQs also with the "knn" bandwidth multiplied by F;
- squared scaled residual targets: NUQ's kernel mean of z**2 (z the scaled residual, capped at
  Z2_CAP), map = cell variance times max(mean - 1, 0): the local excess of the squared error
  over the data part's prediction (``excess``);
- held-out cells (issue 26, hypothesis 1): the scaled-residual and squared variants fitted on the
  cells of the calibration scenes, which the network never trained on (alone, or with the
  training cells); calibration scene i is mapped by a NUQ fitted without it (cross-fitted).

- second predictions of the network itself (issue 26, "new information"): ``view`` variants
  from extra network passes cached per scene (``<split>__<scene>__views.npz``): the right view
  of the mirrored pair (the library's ``left_right=True`` map,
  :func:`bayesrisk.stereo.left_right.left_right_disagreement`), the right view read from the
  left view's own PMF volume without a second pass (p_R(k | x') ∝ p_L(k | x' + k), the same
  map), and the auto scale's half-size pass (half its squared disagreement with the network,
  box-averaged); and ``parts`` variants, several model maps calibrated with one scale each
  (the shipped map with the left-right one, as ``left_right=True`` with NUQ);
- ``scaled residual targets (knn): b2 alone``: b_hat_z**2 without its U_d factor (what the
  embeddings add beyond the data part).

Each variant is calibrated on the calibration scenes only (risk scales a, b by the likelihood
with its ratio test, split-conformal 95 % quantile, as ``StereoUncertaintyPipeline.calibrate``)
and evaluated per group: AUSE of a random ranking, of the data part, of the raw model part and
of the calibrated total a U_d + b U_m, b, the coverage of the conformal 95 % interval under
each of COVERAGE_RULES (score |e| / total**g for several g, as ``calibrate(score_exponent=g)``;
per-bin quantiles of a binned conformal), and the mean U_d and U_m (px**2) after calibration.
The shipped score exponent was chosen on the val-real rows; the bundled test rows serve no choice.

Run (about 10 min of network passes on 2 cores, then about a minute per variant)::

    OMP_NUM_THREADS=1 nice -n 5 python3 benchmarks/stereo_model_part.py --data-root ../shared/data \\
        --cache /tmp/model_part_cache --out docs/model_part_tables.md
    ... --variants "scaled residual targets (knn): b2;cross-fitted"   # a subset (';'-separated substrings)
    ... --oracle   # also the best weighting of U_m chosen on each group itself (a bound)
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayesrisk.calibration import fit_risk_scales  # noqa: E402
from bayesrisk.metrics import ause_score  # noqa: E402
from bayesrisk.nuq import NUQKernelRegressor  # noqa: E402
from bayesrisk.stereo.calibration import conformal_quantile  # noqa: E402
from bayesrisk.stereo.embeddings import cell_targets, resize_ground_truth  # noqa: E402
from bayesrisk.stereo.inference_scale import resize_images, resize_map, variance_to_input  # noqa: E402
from bayesrisk.stereo.left_right import left_right_disagreement, right_view_disparity  # noqa: E402
from bayesrisk.stereo.prediction import image_pair  # noqa: E402
from bayesrisk.stereo.uncertainty import NUQMaps, cell_spread, project  # noqa: E402

GROUP_OF_VAL = {"Middlebury": "Middlebury 2005/06 (val-real)", "ETH3D": "ETH3D (val-real)",
                "KITTI2012": "KITTI 2012 (val-real)"}
CALIBRATION_PIXELS = 20_000  # per calibration scene, as the pipeline's calibrate
TRAIN_CELLS = 4_000  # residual cells per training scene
Z2_CAP = 100.0  # squared scaled residuals capped at (10 PMF standard deviations)**2
HELD_OUT_CELLS = 20_000  # cells per calibration scene in the held-out NUQ variants
#: box side (px) of the second-view rows: the pipeline's left_right_window when they were first
#: measured (docs/left_right_tables.md chooses the pipeline's on its own calibration set)
SECOND_VIEW_WINDOW = 15
#: the interval rules whose 95 % coverage is reported: (label, score exponent g, bins): the
#: conformal quantile of |e| / total**g, per ``bins`` quantile bins of the calibrated total
COVERAGE_RULES = (("g 0.5", 0.5, 1), ("g 0.55", 0.55, 1), ("g 0.6", 0.6, 1), ("g 0.65", 0.65, 1),
                  ("g 0.7", 0.7, 1), ("3 bins", 0.5, 3), ("10 bins", 0.5, 10))


def _splits():
    from bayesrisk.experiments import pretrain as P

    return {"train": ("real", P.TRAIN_SCENES), "train_bundled": ("bundled", P.BUNDLED_TRAIN_SCENES),
            "calibration": ("real", P.CALIBRATION_SCENES), "val": ("real", P.VAL_SCENES),
            "test": ("bundled", P.TEST_SCENES)}, P.GT_OFFSETS


def cache_scenes(pipe, data_root, cache: Path, verbose=True) -> dict:
    """{split: [scene dict]} of network outputs, computed once per scene into ``cache``
    (``<split>__<scene>.npz``): ``feats`` (cells, C) float16 the NUQ features of every 1/4-grid
    cell (projected as the file's NUQ sees them), ``grid`` (h, w), ``net_mean`` / ``net_data``
    the network-resolution disparity and data map, ``disp`` / ``data`` the input-size maps,
    ``gt``, ``valid``, ``scale``."""
    from bayesrisk.stereo.datasets import BundledMiddlebury, RealScenes

    splits, offsets = _splits()
    seen = {}
    original = NUQMaps.maps

    def recording(self, forward, left, right, data, centers):
        out = original(self, forward, left, right, data, centers)
        seen["emb"], seen["mean"], seen["data"] = forward(left, right)[1][0], out.mean[0], out.data[0]
        return out

    cache.mkdir(parents=True, exist_ok=True)
    scenes = {}
    for split, (source, names) in splits.items():
        kw = {"offsets": offsets} if split == "train" else {}
        ds = (BundledMiddlebury(list(names), max_disp=1e4) if source == "bundled"
              else RealScenes(Path(data_root) / "real", scenes=list(names), max_disp=1e4, **kw))
        scenes[split] = []
        for i, scene in enumerate(ds.names):
            path = cache / f"{split}__{scene.replace('/', '_')}.npz"
            if not path.exists():
                s = ds[i]
                t0 = time.perf_counter()
                NUQMaps.maps = recording
                try:
                    pred = pipe.predict(s["left"], s["right"], calibrated=False)
                finally:
                    NUQMaps.maps = original
                e, gh, gw = seen["emb"].shape
                feats = project(seen["emb"].reshape(e, -1).T.numpy(), pipe.embedding_projection_).astype(np.float16)
                np.savez_compressed(path, feats=feats, grid=np.array([gh, gw]), scale=pred.inference_scale,
                                    disp=pred.disparity, data=pred.data_uncertainty,
                                    net_mean=seen["mean"].numpy().astype(np.float32),
                                    net_data=seen["data"].numpy().astype(np.float32),
                                    gt=s["disparity"].numpy(), valid=s["valid"].numpy())
                if verbose:
                    print(f"  cached {split} {scene} (scale {pred.inference_scale:.2f}, "
                          f"{time.perf_counter() - t0:.1f} s)", flush=True)
            z = {k: torch.from_numpy(np.asarray(v)) for k, v in np.load(path).items()}
            z["name"] = scene
            scenes[split].append(z)
    return scenes


def _scene_datasets(data_root, splits=("calibration", "val", "test")):
    """{split: dataset} of the scenes the evaluation reads, as :func:`cache_scenes` builds them."""
    from bayesrisk.stereo.datasets import BundledMiddlebury, RealScenes

    table, _ = _splits()
    return {split: (BundledMiddlebury(list(table[split][1]), max_disp=1e4) if table[split][0] == "bundled"
                    else RealScenes(Path(data_root) / "real", scenes=list(table[split][1]), max_disp=1e4))
            for split in splits}


def volume_right_view(logits):
    """(B, h, w) right-view disparity (px) read from the left view's (B, K, h, w) logits over
    1-px bins: p_R(k | x') ∝ p_L(k | x' + k), its most probable bin's centre."""
    logp = torch.log_softmax(logits.float(), 1)
    width = logp.shape[-1]
    shifted = torch.full_like(logp, -float("inf"))
    for k in range(min(logp.shape[1], width)):
        shifted[:, k, :, : width - k] = logp[:, k, :, k:]
    return shifted.argmax(1).float() + 0.5


def cache_second_views(pipe, data_root, cache: Path, scenes, verbose=True):
    """Add to each calibration / val / test scene of ``scenes`` the network's second
    predictions (network grid, px of the resized pair): ``right`` (the mirrored pair's pass),
    ``volume_right`` (:func:`volume_right_view`) and ``half`` (the half-size pass, resized to
    the network grid), cached in ``<split>__<scene>__views.npz``."""
    data_strategy = pipe._strategies()[0]
    edges = torch.as_tensor(pipe.bin_edges_, dtype=torch.float32)
    centers = 0.5 * (edges[1:] + edges[:-1])
    for split, ds in _scene_datasets(data_root).items():
        for i, scene in enumerate(ds.names):
            z = next(z for z in scenes[split] if z["name"] == scene)
            path = cache / f"{split}__{scene.replace('/', '_')}__views.npz"
            if not path.exists():
                s = ds[i]
                t0 = time.perf_counter()
                lt, rt = image_pair(s["left"], s["right"])
                size = tuple(z["net_mean"].shape)
                half = pipe._forward(resize_images(lt, 0.5), resize_images(rt, 0.5))[0]
                half = resize_map(data_strategy.point(half, centers), size) * (size[1] / half.shape[-1])
                scale = float(z["scale"])
                if scale != 1.0:
                    lt, rt = resize_images(lt, scale), resize_images(rt, scale)
                logits = pipe._forward(lt, rt)[0]
                right = right_view_disparity(lambda a, b: data_strategy.point(pipe._forward(a, b)[0], centers), lt, rt)
                np.savez_compressed(path, right=right[0].numpy(), volume_right=volume_right_view(logits)[0].numpy(),
                                    half=half[0].numpy())
                if verbose:
                    print(f"  cached second views of {split} {scene} ({time.perf_counter() - t0:.1f} s)", flush=True)
            z.update({f"view_{k}": torch.from_numpy(v) for k, v in np.load(path).items()})


def view_map(kind, z, window=SECOND_VIEW_WINDOW):
    """(H, W) model map (px**2 of the input) from a cached second prediction ``kind``
    ("right", "volume_right": the left-right disagreement; "half": half the squared difference
    with the half-size pass, box-averaged), on the network grid, then resized to the input."""
    d = z["net_mean"].double()[None]
    if kind == "half":
        sq = 0.5 * (d - z["view_half"].double()[None]) ** 2
        m = torch.nn.functional.avg_pool2d(sq[:, None], window, 1, window // 2, count_include_pad=False)[:, 0]
    else:
        m = left_right_disagreement(d, z[f"view_{kind}"].double()[None], window)
    shape = tuple(z["disp"].shape)
    return (m if tuple(m.shape[-2:]) == shape else variance_to_input(m, shape))[0].numpy()


def _cell_grid(z):
    """(1, C, h, w) float32 NUQ features of a cached scene's cells."""
    gh, gw = (int(v) for v in z["grid"])
    return z["feats"].float().T.reshape(1, -1, gh, gw)


def _cell_means(z, values):
    """Per 1/4-grid cell of a network-resolution (h', w') map: its mean (the edge replicated)."""
    gh, gw = (int(v) for v in z["grid"])
    hn, wn = values.shape
    padded = torch.nn.functional.pad(values.double()[None, None], (0, gw * 4 - wn, 0, gh * 4 - hn), mode="replicate")
    return torch.nn.functional.avg_pool2d(padded, 4)[0, 0]


def residual_training_set(scenes, *, scaled=False, squared=False, splits=("train", "train_bundled"),
                          cells=TRAIN_CELLS, seed=0):
    """NUQ features and residuals (network px; ``scaled``: divided by the cell's PMF standard
    deviation; ``squared``: the scaled residual squared, capped at Z2_CAP) of up to ``cells``
    cells of each scene of ``splits`` whose pixels are at least half valid (the library's
    ``extract_embeddings`` rule)."""
    X, y = [], []
    for i, z in enumerate(z for split in splits for z in scenes[split]):
        gt, valid = resize_ground_truth(z["gt"].float(), z["valid"].bool(), z["net_mean"].shape)
        mean, frac = cell_targets(torch.where(valid, z["net_mean"] - gt, 0.0), valid)
        if scaled or squared:
            mean = mean / torch.sqrt(cell_spread(z["net_data"][None], tuple(mean.shape))[0]).float()
        if squared:
            mean = (mean ** 2).clamp_max(Z2_CAP)
        ok = np.flatnonzero((frac >= 0.5).numpy().ravel())
        pick = np.sort(np.random.default_rng([seed, i]).choice(ok, min(cells, len(ok)), replace=False))
        X.append(z["feats"].numpy().astype(np.float32)[pick])
        y.append(mean.numpy().ravel()[pick])
    return np.concatenate(X), np.concatenate(y).astype(np.float64)


def _upsample(cells, size):
    """(h, w) cell values -> (1, H', W') on the network grid, bilinear as NUQMaps.tau2 does."""
    gh, gw = cells.shape
    return torch.nn.functional.interpolate(cells[None, None], size=(gh * 4, gw * 4), mode="bilinear",
                                           align_corners=False)[0, :, : size[0], : size[1]]


_QUERIES = {}


def _nuq_cells(estimator, z, stride):
    """NUQ's (mean, tau**2) on every ``stride``-th cell of a cached scene, upsampled to the cell
    grid as NUQMaps.tau2 does (memoised per estimator and scene)."""
    key = (id(estimator), z["name"], stride)
    if key in _QUERIES and _QUERIES[key][0] is not estimator:  # the id of a freed estimator, reused
        del _QUERIES[key]
    if key not in _QUERIES:
        grid = _cell_grid(z)[:, :, ::stride, ::stride]
        qh, qw = grid.shape[-2:]
        u = estimator.predict_uncertainty(grid[0].reshape(grid.shape[1], -1).T.numpy())
        gh, gw = (int(v) for v in z["grid"])
        up = [torch.nn.functional.interpolate(torch.from_numpy(np.asarray(v, np.float64)).reshape(1, 1, qh, qw),
                                              size=(gh, gw), mode="bilinear", align_corners=False)[0, 0]
              if stride > 1 else torch.from_numpy(np.asarray(v, np.float64)).reshape(gh, gw)
              for v in (u.mean, u.model)]
        _QUERIES[key] = (estimator, tuple(up))  # the estimator kept: its id stays its own
    return _QUERIES[key][1]


def model_map(variant, z, stride):
    """(H, W) model map of one cached scene, px**2 of the input. ``variant`` = (form, estimator):
    form "tau2", "disagreement" ((network disparity - NUQ mean)**2), "b2" (NUQ mean**2),
    "b2+tau2", "b2-tau2" (max(mean**2 - tau**2, 0): the squared mean less its own posterior
    variance, an unbiased estimate of the squared bias where the kernel mean is noise),
    "excess" (max(NUQ mean - 1, 0): NUQ of the squared scaled residuals), each optionally
    prefixed "scaled " (times the cell's U_d + floor); "view KIND" (:func:`view_map`, no
    estimator); "parts" with a list of variants as the estimator: a list of maps."""
    form, estimator = variant[:2]
    if form == "parts":  # several maps, one calibration scale each
        return [model_map(v, z, stride) for v in estimator]
    if form.startswith("view "):
        return view_map(form.removeprefix("view "), z)
    size = tuple(z["net_mean"].shape)
    mean, tau2 = _nuq_cells(estimator, z, stride)
    scaled = form.startswith("scaled ")
    form = form.removeprefix("scaled ")
    cells = {"tau2": lambda: tau2, "b2": lambda: mean ** 2, "b2+tau2": lambda: mean ** 2 + tau2,
             "b2-tau2": lambda: (mean ** 2 - tau2).clamp_min(0.0),
             "excess": lambda: (mean - 1.0).clamp_min(0.0),
             "disagreement": lambda: (_cell_means(z, z["net_mean"]) - mean) ** 2}[form]()
    if scaled:
        cells = cells * cell_spread(z["net_data"][None], tuple(cells.shape))[0]
    up = _upsample(cells, size)
    shape = tuple(z["disp"].shape)
    out = up if tuple(up.shape[-2:]) == shape else resize_map(up, shape) * (shape[1] / size[1]) ** 2
    return out[0].numpy()


def held_out_variants(scenes):
    """Variants whose NUQ also sees cells the network did not train on: the calibration scenes'
    (every cell at least half valid); calibration scene i is mapped by a NUQ fitted without it.
    {name: () -> variant}: nothing is fitted until a variant is built."""
    n_cal = len(scenes["calibration"])

    def fit(keep, squared, with_train):
        sub = dict(scenes, calibration=[scenes["calibration"][j] for j in keep])
        parts = [residual_training_set(sub, scaled=True, squared=squared, splits=("calibration",), cells=HELD_OUT_CELLS)]
        if with_train:
            parts.append(residual_training_set(sub, scaled=True, squared=squared))
        X, y = (np.concatenate(v) for v in zip(*parts))
        return NUQKernelRegressor(algorithm="torch").fit(X, y)

    def build(form, squared, with_train):
        cross = [fit([j for j in range(n_cal) if j != i], squared, with_train) for i in range(n_cal)]
        return form, fit(range(n_cal), squared, with_train), cross

    out = {}
    for squared, form, label in ((False, "scaled b2", "scaled residual"), (True, "scaled excess", "squared scaled residual")):
        for with_train, where in ((False, "calibration cells"), (True, "training + calibration cells")):
            out[f"{label} targets, {where} (knn, cross-fitted): {form.split()[1]}"] = \
                (lambda f=form, q=squared, w=with_train: build(f, q, w))
    return out


def _parts(m):
    """A model map or a list of them -> the list."""
    return m if isinstance(m, list) else [m]


def binned_quantiles(total, scores, bins, level=0.95):
    """Binned (Mondrian) conformal: inner edges of ``bins`` quantile bins of the calibration
    totals and the conformal quantile of the scores within each bin."""
    edges = np.quantile(total, np.linspace(0, 1, bins + 1)[1:-1])
    idx = np.searchsorted(edges, total)
    return edges, np.array([conformal_quantile(np.sort(scores[idx == k]), level) for k in range(bins)])


#: ``--oracle``: mixing weights of the model part, relative to mean(U_d) / mean(U_m) on the calibration pixels
ORACLE_WEIGHTS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


def evaluate_variant(name, variant, scenes, stride, rules=COVERAGE_RULES, oracle=False):
    """Calibrate on the calibration scenes, evaluate every group: a list of table rows.
    ``variant`` = (form, estimator) or (form, estimator, per-calibration-scene estimators):
    with the third, calibration scene i is mapped by an estimator fitted without it
    (cross-fitting), the val and test scenes by ``estimator``. ``oracle``: also the lowest
    AUSE(U_d + w U_m) / AUSE(U_d) over ORACLE_WEIGHTS chosen on each group itself — a bound on
    what any weighting could give there, not a method."""
    cross = variant[2] if len(variant) > 2 else None
    maps = {split: [model_map(variant, z, stride) for z in scenes[split]] for split in ("val", "test")}
    maps["calibration"] = [model_map(variant if cross is None else (variant[0], cross[i]), z, stride)
                           for i, z in enumerate(scenes["calibration"])]
    e, Z = [], []
    for i, (z, m) in enumerate(zip(scenes["calibration"], maps["calibration"])):
        idx = np.flatnonzero(z["valid"].numpy().ravel())
        idx = np.sort(np.random.default_rng([0, 7, i]).choice(idx, min(CALIBRATION_PIXELS, len(idx)), replace=False))
        e.append(z["disp"].numpy().ravel()[idx] - z["gt"].numpy().ravel()[idx])
        Z.append(np.stack([z["data"].numpy().ravel()[idx]] + [p.ravel()[idx] for p in _parts(m)], 1))
    e, Z = np.concatenate(e).astype(np.float64), np.concatenate(Z).astype(np.float64)
    scales, _ = fit_risk_scales(Z, e ** 2)
    a, b = float(scales[0]), scales[1:]
    cal_total = np.maximum(Z @ scales, 1e-12)
    unit = float(np.mean(Z[:, 0]) / max(np.mean(Z[:, 1:].mean(1)), 1e-12))
    binned = {label: (g, binned_quantiles(cal_total, np.abs(e) / cal_total ** g, k)) for label, g, k in rules}
    groups = {}
    for split in ("val", "test"):
        for z, m in zip(scenes[split], maps[split]):
            family = next((k for k in GROUP_OF_VAL if z["name"].startswith(k)), None)
            groups.setdefault("bundled test" if split == "test" else GROUP_OF_VAL[family], []).append((z, m))
    rows = []
    for group, items in groups.items():
        acc = {k: [] for k in ("random", "data", "model", "total", "ud", "um") + tuple(f"cov {label}" for label, _, _ in rules)
               + (tuple(f"oracle {w}" for w in ORACLE_WEIGHTS) if oracle else ())}
        weights = []
        for z, m in items:
            v = z["valid"].numpy().astype(bool)
            gt, disp, ud = z["gt"].numpy()[v], z["disp"].numpy()[v], z["data"].numpy()[v]
            parts = [p[v] for p in _parts(m)]
            um, scaled_um = np.mean(parts, 0), sum(bj * p for bj, p in zip(b, parts))
            total = a * ud + scaled_um
            acc["random"].append(ause_score(gt, disp, np.random.default_rng(0).random(v.sum())))
            acc["data"].append(ause_score(gt, disp, ud))
            acc["model"].append(ause_score(gt, disp, um))
            acc["total"].append(ause_score(gt, disp, total))
            for w in ORACLE_WEIGHTS if oracle else ():
                acc[f"oracle {w}"].append(ause_score(gt, disp, ud + w * unit * um))
            for label, (g, (edges, q_bins)) in binned.items():
                q_pixel = q_bins[np.searchsorted(edges, total)]
                acc[f"cov {label}"].append(float(np.mean(np.abs(disp - gt) <= q_pixel * np.maximum(total, 1e-12) ** g)))
            acc["ud"].append(float(np.mean(a * ud)))
            acc["um"].append(float(np.mean(scaled_um)))
            weights.append(v.sum())
        w = np.asarray(weights, float)
        row = {k: float(np.sum(np.asarray(v) * w) / w.sum()) for k, v in acc.items()}
        if oracle:
            best = min(ORACLE_WEIGHTS, key=lambda c: row[f"oracle {c}"])
            row["oracle"] = (row[f"oracle {best}"] / row["data"], best)
        rows.append(dict(row, variant=name, group=group, a=a, b=[float(v) for v in b],
                         rules=[label for label, _, _ in rules]))
    return rows


def markdown(rows) -> str:
    rules = rows[0]["rules"]
    lines = ["| variant | group | AUSE random | AUSE data | AUSE model (raw) | AUSE total (calibrated) | "
             "total / data | model / random | a | b | 95 % coverage (" + " / ".join(rules) + ") | mean a·U_d (px²) | "
             "mean b·U_m (px²) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    oracle = all("oracle" in r for r in rows)
    if oracle:
        lines[0] += " oracle: lowest total / data over the weights (weight w) |"
        lines[1] += "---|"
    for r in rows:
        lines.append(f"| {r['variant']} | {r['group']} | {r['random']:.3f} | {r['data']:.3f} | {r['model']:.3f} | "
                     f"{r['total']:.3f} | {r['total'] / r['data']:.3f} | {r['model'] / r['random']:.2f} | "
                     f"{r['a']:.3f} | {' / '.join(f'{v:.3g}' for v in r['b'])} | " + " / ".join(f"{100 * r[f'cov {label}']:.1f}" for label in rules) + " | "
                     f"{r['ud']:.3g} | {r['um']:.3g} |" + (f" {r['oracle'][0]:.3f} ({r['oracle'][1]:g}) |" if oracle else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="pretrained", help="'pretrained' or a model file")
    parser.add_argument("--data-root", default=str(ROOT.parent / "shared" / "data"))
    parser.add_argument("--cache", default="/tmp/bayesrisk_model_part_cache")
    parser.add_argument("--factors", default="1,4", help="bandwidth factors of the residual NUQs")
    parser.add_argument("--out", default=None, help="write the markdown table here")
    parser.add_argument("--oracle", action="store_true",
                        help="also the best AUSE(U_d + w U_m) / AUSE(U_d) over ORACLE_WEIGHTS, chosen on each group "
                             "(a bound, not a method)")
    parser.add_argument("--variants", default=None,
                        help="';'-separated substrings: run only the variants whose name contains one")
    args = parser.parse_args(argv)
    from bayesrisk.stereo import StereoUncertaintyPipeline

    pipe = (StereoUncertaintyPipeline.pretrained() if args.model == "pretrained"
            else StereoUncertaintyPipeline.load(args.model))
    stride = int(pipe.nuq_query_stride)
    pipe.set_params(nuq_query_stride=1, nuq_target="disparity")  # the cache holds every cell
    scenes = cache_scenes(pipe, args.data_root, Path(args.cache))
    memo = {}

    def once(key, make):
        if key not in memo:
            memo[key] = make()
        return memo[key]

    def shipped():
        return once("shipped", lambda: NUQKernelRegressor(algorithm="torch").fit(pipe.nuq_train_embeddings_,
                                                                                 pipe.nuq_train_targets_))

    def residual_nuq(kind, factor):
        def make():
            X, r = once(("cells", kind), lambda: residual_training_set(scenes, scaled=kind == "scaled residual",
                                                                        squared=kind == "squared"))
            if factor == 1:
                return NUQKernelRegressor(algorithm="torch").fit(X, r)
            base = residual_nuq(kind, 1.0)
            return NUQKernelRegressor(algorithm="torch", bandwidth=(base.bandwidth_ * factor).tolist()).fit(X, r)
        return once(("nuq", kind, factor), make)

    variants = {"disparity targets: tau2 (the paper's; shipped before)": lambda: ("tau2", shipped()),
                "disparity targets: disagreement": lambda: ("disagreement", shipped())}
    for kind in ("residual", "scaled residual"):
        prefix = "scaled " if kind != "residual" else ""
        for f in (float(v) for v in args.factors.split(",")):
            bw = "knn" if f == 1 else f"knn x {f:g}"
            for form in ("b2", "b2+tau2", "b2-tau2"):
                variants[f"{kind} targets ({bw}): {form}"] = (lambda k=kind, f=f, form=prefix + form:
                                                             (form, residual_nuq(k, f)))
    variants["squared scaled residual targets (knn): excess"] = lambda: ("scaled excess", residual_nuq("squared", 1.0))
    variants["scaled residual targets (knn): b2 alone"] = lambda: ("b2", residual_nuq("scaled residual", 1.0))
    variants.update(held_out_variants(scenes))

    def view(kind):
        once("views", lambda: cache_second_views(pipe, args.data_root, Path(args.cache), scenes))
        return (f"view {kind}", None)

    box = f"box {SECOND_VIEW_WINDOW}"
    variants[f"second view: left-right, mirrored pass ({box})"] = lambda: view("right")
    variants[f"second view: left-right from the left's PMF volume, no second pass ({box})"] = \
        lambda: view("volume_right")
    variants[f"second view: the half-size pass ({box})"] = lambda: view("half")
    variants[f"parts: scaled residual b2 + left-right, mirrored pass ({box})"] = \
        lambda: ("parts", [("scaled b2", residual_nuq("scaled residual", 1.0)), view("right")])
    if args.variants:
        keep = [v.strip() for v in args.variants.split(";")]
        variants = {k: v for k, v in variants.items() if any(w in k for w in keep)}
    rows = []
    for name, build in variants.items():
        t0 = time.perf_counter()
        rows += evaluate_variant(name, build(), scenes, stride, oracle=args.oracle)
        print(f"  {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    table = markdown(rows)
    print(table)
    if args.out:
        header = (f"Generated by `benchmarks/stereo_model_part.py --factors {args.factors}"
                  f"{' --oracle' if args.oracle else ''}` on model "
                  f"`{args.model}` ({TRAIN_CELLS} residual training cells per real training scene; "
                  f"calibration on {', '.join(z['name'] for z in scenes['calibration'])}).\n\n")
        Path(args.out).write_text(header + table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
