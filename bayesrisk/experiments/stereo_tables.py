"""Stereo tables: the main comparison and the ablations (TSUD, data fraction, kernels, cost).

Every table trains what it needs through a shared :class:`Context`, so that running several
tables in one process trains each network once. With a ``cache_dir`` the fitted pipelines are
also saved there (one file per model and profile) and reused by later runs of the same profile.
"""
from __future__ import annotations

import copy
import hashlib
import json
import time
from pathlib import Path

import numpy as np
from sklearn.base import clone

from ..nuq import NUQKernelRegressor
from ..stereo.baselines import SEDNetHead, StereoBootstrapEnsemble, make_recipe
from ..stereo.evaluation import RANKING_COLUMNS, evaluate_predictor
from ..stereo.sgbm import sgbm_predictor
from .profiles import build_stereo_data, pipeline_params
from .report import STEREO_COLUMNS, plot_sparsification


__all__ = ["Context", "bins_table", "cost_table", "fraction_table", "kernels_table", "main_table", "tsud_table"]


class Context:
    """Trained models and datasets of one run, built on first use.

    Parameters
    ----------
    profile : Profile
    say : callable or None
        Progress printer.
    cache_dir : path or None
        Where fitted :class:`StereoUncertaintyPipeline` models are saved as
        ``<key>-<hash>.bayesrisk`` (+ ``.json`` with the profile and fit times) and loaded
        from on later runs of the *same* profile with the *same* number of torch threads (the
        hash covers both: the thread count changes the order of float sums, and a 12-epoch
        training then ends in another network). Existing files are never replaced; delete
        the folder to retrain after changing the code.
    """

    def __init__(self, profile, say=None, cache_dir=None):
        self.profile = profile
        self.say = say or (lambda *a, **k: None)
        self.params = pipeline_params(profile)
        self.train, self.distinct, self.eval = build_stereo_data(profile)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.loaded = []
        self._cache = {}

    def _cache_path(self, key):
        import torch

        text = json.dumps({"profile": self.profile.to_dict(), "torch_threads": torch.get_num_threads()},
                          sort_keys=True, default=str)
        digest = hashlib.sha256(text.encode()).hexdigest()[:10]
        safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in key)
        return self.cache_dir / f"{safe}-{digest}.bayesrisk"

    def _load_cached(self, key):
        from ..stereo.pipeline import StereoUncertaintyPipeline

        if self.cache_dir is None:
            return None
        path = self._cache_path(key)
        meta_path = path.with_suffix(".json")
        if not (path.exists() and meta_path.exists()):
            return None
        meta = json.loads(meta_path.read_text())
        model = StereoUncertaintyPipeline.load(path, device=self.profile.device)
        model.train_seconds_, model.nuq_seconds_ = meta["train_seconds"], meta["nuq_seconds"]
        self.loaded.append(key)
        self.say(f"  loaded {key} from {path}", flush=True)
        return model, float(meta["fit_seconds"])

    def _store(self, key, model, seconds):
        from ..stereo.pipeline import StereoUncertaintyPipeline

        if self.cache_dir is None or not isinstance(model, StereoUncertaintyPipeline):
            return
        path = self._cache_path(key)
        if path.exists():
            return
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        model.save(path)
        import torch

        meta = {"key": key, "profile": self.profile.to_dict(), "fit_seconds": seconds,
                "torch_threads": torch.get_num_threads(),
                "train_seconds": model.train_seconds_, "nuq_seconds": model.nuq_seconds_}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1, default=str))

    def get(self, key, build):
        if key not in self._cache:
            cached = self._load_cached(key)
            if cached is None:
                self.say(f"  training {key} ...", flush=True)
                t0 = time.perf_counter()
                model = build()
                cached = (model, time.perf_counter() - t0)
                self._store(key, *cached)
            self._cache[key] = cached
        return self._cache[key]

    def row(self, name, evaluation, fit_seconds=float("nan"), **extra):
        """A table row: the evaluation's summary, ``fit_seconds`` and ``extra``; reported through ``say``."""
        row = dict(evaluation.summary(), name=name, fit_seconds=fit_seconds)
        self.say(f"  {name}: EPE {row['epe']:.3f} px, AUSE total {row['ause_total']:.4f}", flush=True)
        row.update(extra)
        return row

    def regression(self):
        """GwcNet trained with smooth-L1 on the soft-argmin (no model uncertainty)."""
        return self.get("regression", lambda: make_recipe("gwcnet_var", **self.params).fit(self.train))

    def ours(self, tsud_quantile=None, key=None, train=None, distinct=None, **params):
        """The paper's method: OR head + NUQ (TSUD when ``tsud_quantile`` is set); ``params``
        override pipeline parameters (e.g. ``n_bins``, ``bin_spacing``)."""
        key = key or f"ours_q{tsud_quantile}"
        recipe = "ours" if tsud_quantile is None else "ours_tsud"
        params = {**self.params, **params}
        if tsud_quantile is not None:
            params["tsud_quantile"] = float(tsud_quantile)
        return self.get(key, lambda: make_recipe(recipe, **params).fit(
            self.train if train is None else train, nuq_dataset=self.distinct if distinct is None else distinct))

    def bootstrap(self, kind, base_recipe="gwcnet_var", base=None):
        p = self.profile
        key = f"bootstrap_{kind}_{base_recipe}"
        ens = StereoBootstrapEnsemble(make_recipe(base_recipe, **self.params), n_members=p.n_members, kind=kind,
                                      finetune_epochs=p.finetune_epochs, finetune_lr=p.finetune_lr,
                                      random_state=p.seed)
        return self.get(key, lambda: ens.fit(self.train, base=base))

    def sednet(self, loss, tsud_quantile=None):
        reg, _ = self.regression()
        p = self.profile
        head = SEDNetHead(loss=loss, epochs=p.sednet_epochs, tsud_quantile=tsud_quantile,
                          tsud_finetune_epochs=p.finetune_epochs, tsud_finetune_lr=p.finetune_lr, random_state=p.seed)
        return self.get(f"sednet_{loss}_{tsud_quantile}",
                        lambda: head.fit(reg, self.distinct, train_dataset=self.train))


def _sgbm_evaluations(ctx):
    """StereoSGBM (KITTI-devkit hole filling, range ``profile.sgbm_range``) scored by its
    left-right check and by the cost-based PKRN ratio."""
    rng = ctx.profile.sgbm_range
    return tuple(evaluate_predictor(sgbm_predictor(rng, score=score), ctx.eval, curves=False)
                 for score in ("lr", "pkrn"))


def main_table(ctx):
    """Rows of the paper's main table. Returns (rows, notes, named evaluations for plots)."""
    reg, reg_s = ctx.regression()
    evals = []

    def add(name, ev, fit_s, unit="px²"):
        evals.append((name, ev))
        rows.append(ctx.row(name, ev, fit_s, data_unit=unit))

    units = {"variance": "px²", "entropy": "nats", "confidence": "1 − max p"}

    rows = []
    for kind, label in (("variance", "var"), ("entropy", "E"), ("confidence", "conf")):
        reg.set_params(data_uncertainty=kind)
        add(f"GwcNet + {label}", reg.evaluate(ctx.eval), reg_s, units[kind])
    reg.set_params(data_uncertainty="variance")
    kind = ctx.profile.bootstrap_kind
    ens, ens_s = ctx.bootstrap(kind, base=reg)
    for dkind, label in (("variance", "var"), ("entropy", "E"), ("confidence", "conf")):
        ens.set_data_uncertainty(dkind)
        add(f"GwcNet + {label} + BS ({kind}, M={ctx.profile.n_members})", ens.evaluate(ctx.eval), reg_s + ens_s,
            units[dkind])
    ens.set_data_uncertainty("variance")
    for loss, label in (("smooth_l1", "smooth-L1"), ("kg", "KG"), ("uc", "UC")):
        head, s = ctx.sednet(loss)
        add(f"SEDNet ({label})", head.evaluate(ctx.eval), reg_s + s, "–" if loss == "smooth_l1" else "px²")
    head, s = ctx.sednet("uc", tsud_quantile=0.95)
    add("SEDNet (UC) + TSUD", head.evaluate(ctx.eval), reg_s + s)
    ours, s = ctx.ours(None)
    add("ours (OR + NUQ)", ours.evaluate(ctx.eval), s)
    ours_t, s = ctx.ours(0.95)
    add("ours + TSUD", ours_t.evaluate(ctx.eval), s)
    lr_check, pkrn = _sgbm_evaluations(ctx)
    rows.append(ctx.row("OpenCV StereoSGBM (score = LR-check)", lr_check, 0.0, data_unit="px (score)"))
    rows.append(ctx.row("OpenCV StereoSGBM (score = census PKRN)", pkrn, 0.0, data_unit="ratio (score)"))
    notes = [
        "BS rows: members fine-tuned from the smooth-L1 GwcNet; data = mean of the members' data maps, model = "
        "variance of their means (px²); U_m = 2√(2/π)·√model.",
        "'mean data' is in the row's 'data unit': px² for var rows, SEDNet (2σ², Laplace variance) and ours; nats for "
        "E rows; 1 − max p for conf rows.",
        "SEDNet heads are trained on top of the frozen smooth-L1 GwcNet (not jointly), so the smooth-L1/KG/UC rows "
        "share its disparity; the smooth-L1 row has no uncertainty. SEDNet (UC) + TSUD: a copy of the backbone is "
        f"fine-tuned {ctx.profile.finetune_epochs} epoch(s) without the pixels above the per-image 95 % quantile of "
        "σ, then the UC head is refitted on it (a two-stage stand-in for joint training).",
        f"SGBM rows: search range {ctx.profile.sgbm_range} px, holes filled as the KITTI devkit does (background "
        "interpolation); unit-free ranking scores, not variances ('mean data' and 95CI mean nothing there): the "
        "LR-consistency |d_L − d_R(x − d_L)| (second SGBM run on the mirrored pair; predict time includes both "
        "runs), and the census matching cost's peak ratio at SGBM's disparity (bayesrisk.stereo.sgbm."
        "sgbm_cost_uncertainty, its defaults; predict time = one SGBM run + the cost volume).",
        "AURC and sparsification area (AUSE without the division by the row's EPE): px, of the total uncertainty "
        "(the data part where there is no model part), on the same valid pixels for every row.",
        "AUSE per image, pixel-weighted over images; 95CI from the PMF (mixture PMF for BS; Laplace for SEDNet).",
    ]
    return rows, notes, evals


def tsud_table(ctx):
    rows = []
    for q in ctx.profile.tsud_quantiles:
        pipe, s = ctx.ours(q)
        hist = pipe.history_
        kept = [h["pixels_used"] / max(h["pixels_valid"], 1) for h in hist if h["tsud"]]
        rows.append(ctx.row(f"q = {100 * q:g} %", pipe.evaluate(ctx.eval), s,
                            kept=float(np.mean(kept)) if kept else float("nan")))
    notes = ["TSUD from epoch ceil(tsud_start · epochs) on (tsud_start 0.5); q = 100 % trains on all pixels "
             "(TSUD on but keeping every pixel); 'kept' = fraction of valid pixels trained on in the TSUD epochs."]
    return rows, notes, None


def fraction_table(ctx):
    rows = []
    for f in ctx.profile.fractions:
        if f >= 1.0:  # all the data: the main table's network
            train, pipe_s = ctx.train, ctx.ours(None)
        else:
            train, distinct, _ = build_stereo_data(ctx.profile, fraction=f)
            pipe_s = ctx.ours(None, key=f"ours_fraction{f}", train=train, distinct=distinct)
        pipe, s = pipe_s
        rows.append(ctx.row(f"{100 * f:g} % of training data", pipe.evaluate(ctx.eval), s,
                            n_train=len(train), n_nuq=int(len(pipe.nuq_train_targets_))))
    notes = ["Same recipe (ours, no TSUD) on a seeded subset of the distinct training images; the model uncertainty "
             "(mean U_m) should fall as the data grows."]
    return rows, notes, None


def kernels_table(ctx):
    """NUQ kernels x bandwidths on the embeddings of the trained ordinal network, plus GridSearchCV."""
    from sklearn.model_selection import GridSearchCV

    from ..metrics.scorers import make_ause_scorer

    ours, _ = ctx.ours(None)
    X, y = ours.nuq_train_embeddings_, ours.nuq_train_targets_
    scott = NUQKernelRegressor(bandwidth="scott").fit(X, y).bandwidth_
    h0 = float(np.median(scott))
    view = copy.copy(ours)  # shares the network and its stored embeddings; only NUQ is refitted
    rows = []
    configs = []
    for kernel in ("rbf", "epanechnikov"):
        for m in ctx.profile.bandwidths:
            configs.append((f"{kernel}, h = {m:g} × Scott ({m * h0:.3g})", {"kernel": kernel, "bandwidth": m * h0}))
    for degree, coef0 in ((2, 1.0), (3, 1.0)):
        configs.append((f"poly, degree {degree}, coef0 {coef0:g}", {"kernel": "poly", "degree": degree, "coef0": coef0}))
    bw = np.atleast_1d(ours.nuq_.bandwidth_)
    rows.append(ctx.row(f"as trained ({ours.nuq_.kernel}, h = {float(np.median(bw)):.3g}; the main table's NUQ)",
                        ours.evaluate(ctx.eval), ours.nuq_seconds_))
    for name, params in configs:
        view.refit_nuq(NUQKernelRegressor(**params))
        rows.append(ctx.row(name, view.evaluate(ctx.eval), view.nuq_seconds_))
    grid = {"kernel": ["rbf", "epanechnikov"], "bandwidth": [m * h0 for m in ctx.profile.bandwidths]}
    view.refit_nuq(GridSearchCV(NUQKernelRegressor(), grid, scoring=make_ause_scorer(kind="model"), cv=3))
    best = view.nuq_search_.best_params_
    rows.append(ctx.row(f"GridSearchCV(-AUSE model, cv=3) → {best['kernel']}, h = {best['bandwidth']:.3g}",
                        view.evaluate(ctx.eval), view.nuq_seconds_,
                        cv_ause_model=float(-view.nuq_search_.best_score_)))
    notes = [f"One trained OR network; only NUQ is refitted on its {len(y)} training embeddings "
             f"(dimension {X.shape[1]}). Scott bandwidth median {h0:.3g}. 'fit (s)' is the NUQ fit (or the grid "
             "search). The polynomial kernel is not integrable; its constant is 1 (see bayesrisk.kernels).",
             "GridSearchCV scores NUQ's own AUSE of its model uncertainty against its own kernel prediction on the "
             "embedding targets (3 folds); the table then evaluates the chosen NUQ inside the stereo pipeline."]
    return rows, notes, None


def cost_table(ctx):
    """Cost (time) and AUSE of NUQ vs wild/multiplier bootstrap vs MC dropout on the OR network."""
    p = ctx.profile
    rows = []
    ours, s = ctx.ours(None)
    base_train = ours.train_seconds_
    ev = ours.evaluate(ctx.eval)
    rows.append(ctx.row("NUQ", ev, s, extra_fit_seconds=ours.nuq_seconds_))
    base_ord = clone(ours).set_params(model_uncertainty=None)
    base_ord.model_, base_ord.model_config_, base_ord.bin_edges_ = ours.model_, ours.model_config_, ours.bin_edges_
    base_ord.history_ = ours.history_
    for kind in ("wild", "multiplier"):
        ens, es = ctx.bootstrap(kind, base_recipe="ours", base=base_ord)
        rows.append(ctx.row(f"{kind} bootstrap (M={p.n_members}, {p.finetune_epochs} ep.)", ens.evaluate(ctx.eval),
                            base_train + es, extra_fit_seconds=es))
    params = dict(ctx.params, model_params={"dropout": p.mc_dropout}, mc_samples=p.mc_samples)
    mc, ms = ctx.get("mc_dropout", lambda: make_recipe("ours", **params).set_params(model_uncertainty="mc_dropout")
                     .fit(ctx.train))
    rows.append(ctx.row(f"MC dropout (p={p.mc_dropout:g}, T={p.mc_samples})", mc.evaluate(ctx.eval), ms,
                        extra_fit_seconds=0.0))
    notes = ["All on the ordinal (OR) network; bootstrap members fine-tuned from the same OR weights as NUQ; MC dropout "
             "needs its own training with dropout after each hourglass. 'extra fit' = time beyond training the base "
             "network; 'predict' includes the model-uncertainty passes."]
    return rows, notes, None


def bins_table(ctx):
    """The ordinal head with K = max_disp/2 and max_disp bins, uniform or log spaced over [0, max_disp]."""
    max_disp = int(ctx.profile.max_disp)
    rows = []
    for spacing in ("uniform", "log"):
        for k in (max_disp // 2, max_disp):
            if spacing == "uniform" and k == max_disp:
                pipe, s = ctx.ours(None)  # the default head: K = max_disp one-pixel bins
            else:
                pipe, s = ctx.ours(None, key=f"ours_bins{k}_{spacing}", n_bins=k, bin_spacing=spacing)
            widths = np.diff(pipe.bin_edges_)
            rows.append(ctx.row(f"K = {k}, {spacing}", pipe.evaluate(ctx.eval), s, n_bins=k, spacing=spacing,
                                min_width=float(widths.min()), max_width=float(widths.max())))
    notes = [f"Recipe 'ours' (OR + NUQ, no TSUD); bins cover [0, {max_disp}] px; log bins are uniform in "
             "log(d + 1). K = max_disp uniform is the default one-pixel head (the same network as the main table's "
             "'ours'); other heads read the aggregated cost volume's interpolant at the bin centres plus log(bin "
             "width), so exp(cost) acts as a density over disparity (docs/stereo_model.md)."]
    return rows, notes, None


STEREO_EXTRA_COLUMNS = {
    "main": tuple(c for c in RANKING_COLUMNS if c[0] in ("aurc_total", "area_total")) + (("data_unit", "data unit", "{}"),),
    "bins": (("n_bins", "K", "{:d}"), ("spacing", "spacing", "{}"), ("min_width", "min width (px)", "{:.3g}"),
             ("max_width", "max width (px)", "{:.3g}")),
    "tsud": (("kept", "kept (%)", "{:.1f}"),),
    "fraction": (("n_train", "train items", "{:d}"), ("n_nuq", "NUQ points", "{:d}")),
    "kernels": (("cv_ause_model", "CV AUSE model", "{:.4f}"),),
    "cost": (("extra_fit_seconds", "extra fit (s)", "{:.1f}"),),
}


def columns_for(table):
    extra = STEREO_EXTRA_COLUMNS.get(table, ())
    cols = list(STEREO_COLUMNS) + list(extra)
    if table == "tsud":
        cols = [c if c[0] != "kept" else ("kept", "kept (%)", "{:.1f}") for c in cols]
    return tuple(cols)


def plot_main(path, evals):
    return plot_sparsification(path, evals, kind="total", title="sparsification of the total uncertainty")
