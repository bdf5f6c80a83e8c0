"""The uncertainty tools on a small stereo pipeline (docs/uncertainty_tools.md).

One small pipeline is trained a few epochs on low-resolution synthetic scenes
(:class:`~bayesrisk.stereo.SyntheticStereo`) in which one rectangular patch of every
training image has its ground truth shifted by 4-8 px (wrong labels). Then:

1. Selective prediction: per-image AURC (mean |error| px) of rejecting pixels by total,
   data and model uncertainty vs random and the oracle, on held-out synthetic scenes and
   on the bundled real Middlebury scenes (downscaled 4x).
2. Curation: precision of the top of the per-pixel ranking of the training pixels at the
   corrupted share, by |r|/sqrt(U_d) vs plain |r| (in-sample: the network was trained on
   these labels).
3. Domain shift: AUROC of the per-pair shift score for out-of-domain (Middlebury) vs
   in-domain (held-out synthetic) pairs, with the reference from the stored NUQ
   embeddings (what ``bayesrisk predict --shift-report`` uses) and from a held-out
   synthetic validation set.

Stereo acquisition (choosing pairs to label and fine-tuning) has its own script,
``benchmarks/acquisition_stereo.py``.

``--model pretrained --data-root ../shared/data`` measures the domain-shift report of the
shipped model instead (no training; :func:`shift_pretrained`): in-domain = the 9 indoor
Middlebury scenes it never trained on, out-of-domain = the KITTI 2012 street frame and the
ETH3D playground (each with non-overlapping crops), procedural scenes with noise textures,
random-dot pairs; AUROC and flag rates per kind, for ``quantity="tau2"``, ``"distance"``,
``"data"``, ``"model"`` and their combinations (``"any"``) (~3-4 min on one core).

    python benchmarks/uncertainty_tools_stereo.py --quick   # ~1-2 min on one core
    python benchmarks/uncertainty_tools_stereo.py           # more scenes and epochs
    python benchmarks/uncertainty_tools_stereo.py --quick --bandwidth scott --no-plots
    python benchmarks/uncertainty_tools_stereo.py --model pretrained --data-root ../shared/data

NUQ is the library's default (``bandwidth="knn"``, ``tau^2 = sigma^2/(S + p_N)``,
docs/algorithms.md) unless ``--bandwidth`` names another rule.
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score

ROOT = Path(__file__).resolve().parents[1]


class Corrupted:
    """A stereo dataset with one ground-truth patch per image shifted by 4-8 px."""

    def __init__(self, base, seed=0, patch=(12, 16)):
        self.base, self.seed, self.patch = base, seed, patch

    def __len__(self):
        return len(self.base)

    def corrupted_mask(self, i, shape):
        rng = np.random.default_rng([self.seed, i])
        ph, pw = self.patch
        top, left = rng.integers(0, shape[0] - ph), rng.integers(0, shape[1] - pw)
        m = np.zeros(shape, bool)
        m[top:top + ph, left:left + pw] = True
        return m, float(rng.uniform(4, 8)) * rng.choice([-1.0, 1.0])

    def __getitem__(self, i):
        import torch

        s = dict(self.base[i])
        d = s["disparity"].clone()
        m, shift = self.corrupted_mask(i, tuple(d.shape))
        d[torch.from_numpy(m)] = (d[torch.from_numpy(m)] + shift).clamp(0.5, 30.0)
        s["disparity"] = d
        return s


def auroc(scores_in, scores_out):
    """AUROC of telling out-of-domain (positives) from in-domain by a score: scikit-learn's
    ``roc_auc_score`` on the labels 0 (in) and 1 (out)."""
    scores_in, scores_out = np.ravel(scores_in), np.ravel(scores_out)
    return float(roc_auc_score(np.r_[np.zeros(scores_in.size), np.ones(scores_out.size)],
                               np.r_[scores_in, scores_out]))


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def random_dot_pair(i, height=256, width=384, margin=64):
    """A seeded random-dot stereogram: 2x2-px binary dots, background disparity 8 + 24 i px and
    a centred rectangle 30 px nearer (right view = left dots shifted by the disparity)."""
    import torch

    rng = np.random.default_rng([99, i])
    dots = np.kron((rng.random((height // 2, (width + 2 * margin) // 2)) < 0.5).astype(np.float32),
                   np.ones((2, 2), np.float32))
    d = np.full((height, width), 8.0 + 24 * i)
    d[height // 4: height // 4 + height // 2, width // 3: width // 3 + width // 3] += 30
    cols = np.arange(width)[None, :] + margin
    left = dots[:, margin: margin + width]
    right = dots[np.arange(height)[:, None], np.clip(cols - np.round(d).astype(int), 0, dots.shape[1] - 1)]
    as_rgb = lambda a: torch.from_numpy(np.repeat(a[None], 3, 0).copy())  # noqa: E731
    return {"left": as_rgb(left), "right": as_rgb(right), "name": f"random-dot {i}"}


def shift_images(data_root):
    """(kind, name, sample) of the in-domain and out-of-domain images of :func:`shift_pretrained`."""
    from bayesrisk.experiments.pretrain import CALIBRATION_SCENES, TEST_SCENES, VAL_SCENES
    from bayesrisk.stereo.datasets import BundledMiddlebury, RealScenes
    from bayesrisk.stereo.synthetic import SyntheticStereo

    real = Path(data_root) / "real"
    indoor = [s for s in VAL_SCENES if s.startswith("Middlebury")] + list(CALIBRATION_SCENES)
    for ds in (RealScenes(real, scenes=indoor, max_disp=128), BundledMiddlebury(TEST_SCENES, max_disp=128)):
        for i in range(len(ds)):
            yield "in-domain", ds[i]["name"], ds[i]
    for scene, kind, n_crops in (("KITTI2012/000070_10", "KITTI street", 3), ("ETH3D/playground_1l", "ETH3D outdoor", 2)):
        s = RealScenes(real, scenes=[scene], max_disp=128)[0]
        yield kind, scene, s
        step = s["left"].shape[-1] // n_crops  # non-overlapping full-height crops
        for c in range(n_crops):
            yield kind, f"{scene} crop {c}", {k: s[k][:, :, c * step:(c + 1) * step] for k in ("left", "right")}
    syn = SyntheticStereo(4, height=192, width=384, max_disp=128, seed=77, textures="noise", with_occluded=False)
    for i in range(len(syn)):
        yield "synthetic, noise textures", f"noise-textured {i}", syn[i]
    for i in range(3):
        yield "random-dot", f"random-dot {i}", random_dot_pair(i)


def shift_pretrained(data_root, features_out=None, values_path=None):
    """Domain-shift AUROC of the shipped model (see the module docstring). ``values_path``: a
    pickle of the per-image values, read if it exists (no network pass), else written."""
    import pickle

    import torch

    torch.set_num_threads(1)
    from bayesrisk.tools.shift import CombinedShiftReference, ShiftReference
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
    from bayesrisk.stereo.tools import SHIFT_QUANTITIES, query_features, shift_reference_from_embeddings, shift_values

    t0 = time.perf_counter()
    pipe = StereoUncertaintyPipeline.pretrained()
    nuq = pipe.nuq_
    ceiling = float(np.exp(nuq.log_variance_constant_) * nuq.y_var_ / nuq.prior_count)
    # the library's quantities; "data" (the network's own uncalibrated data uncertainty, a
    # confidence score in the manner of Hendrycks & Gimpel 2017) has no embeddings reference
    quantities = dict(SHIFT_QUANTITIES)
    kinds, names, values, diag, feats = [], [], {q: [] for q in quantities}, [], {}
    stored = values_path is not None and Path(values_path).exists()
    if stored:
        with open(values_path, "rb") as f:
            kinds, names, values, diag = pickle.load(f)
        print(f"per-image values read from {values_path}")
    for kind, name, sample in ([] if stored else shift_images(data_root)):
        t = time.perf_counter()
        Z = query_features(pipe, sample["left"], sample["right"])  # what tools.shift_values computes
        dec = nuq.predict_uncertainty(Z)
        dist = nuq.neighbor_distance(Z)
        log_mass = nuq.kernel_mass(Z)
        kinds.append(kind)
        names.append(name)
        values["tau2"].append(np.asarray(dec.model, np.float64))
        values["distance"].append(dist)
        maps = shift_values(pipe, sample["left"], sample["right"], quantity=("data", "model"))
        values["data"].append(maps["data"])
        values["model"].append(maps["model"])
        diag.append([kind, name, f"{np.mean(dist):.2f}", f"{np.percentile(dist, 99):.2f}",
                     f"{np.mean(dec.model):.3g}", f"{np.percentile(dec.model, 99):.3g}",
                     f"{np.mean(dec.data):.0f}", f"{100 * np.mean(log_mass < np.log(nuq.prior_count)):.1f}"])
        if features_out:
            feats[f"{kind}|{name}"] = Z
        print(f"  {kind}: {name} {tuple(sample['left'].shape[1:])} {time.perf_counter() - t:.1f} s", flush=True)
    if features_out:
        np.savez_compressed(features_out, **feats)
    if values_path is not None and not stored:
        with open(values_path, "wb") as f:
            pickle.dump((kinds, names, values, diag), f)
    kinds = np.array(kinds)
    ind = np.flatnonzero(kinds == "in-domain")
    groups = [k for k in dict.fromkeys(kinds) if k != "in-domain"]
    groups = [(g, np.flatnonzero(kinds == g)) for g in groups] + [("all out-of-domain", np.flatnonzero(kinds != "in-domain"))]

    def parts(rep):
        return [rep.score, *(rep.statistics[:, j] for j in range(rep.statistics.shape[1])), rep.exceed_fraction]

    head = ["quantity", "out-of-domain (n)", "AUROC score", "AUROC mean", "AUROC p90", "AUROC p99",
            "AUROC share above ref q99", "in-domain flagged", "out-of-domain flagged"]
    tables = {}
    # held-out reference: leave one in-domain image out, reference = the other 8
    # (ShiftReference(...).fit(their values) is what shift_reference_from_dataset computes)
    def shift_rows(ref_label, alt):
        """Table rows of one reference and one ``alternative`` of ShiftReference."""
        rows, two = [], " (two-sided)" if alt == "two-sided" else ""
        for q, label in quantities.items():
            if q in ("data", "model") and ref_label.startswith("stored"):
                continue  # the stored embeddings give no reference of the prediction's maps
            v = values[q]
            for g, idx in groups:
                if ref_label.startswith("stored"):
                    ref = shift_reference_from_embeddings(pipe, quantity=q, random_state=0, alternative=alt)
                    r_in, r_out = ref.score([v[i] for i in ind]), ref.score([v[i] for i in idx])
                    auc = [auroc(a, b) for a, b in zip(parts(r_in), parts(r_out))]
                    f_in, f_out = r_in.flagged.mean(), r_out.flagged.mean()
                else:
                    aucs, f_in, f_out = [], [], []
                    for i in ind:
                        ref = ShiftReference(quantity=label, random_state=0, alternative=alt).fit(
                            [v[j] for j in ind if j != i])
                        r_in, r_out = ref.score([v[i]]), ref.score([v[j] for j in idx])
                        aucs.append([auroc(a, b) for a, b in zip(parts(r_in), parts(r_out))])
                        f_in.append(r_in.flagged[0])
                        f_out.append(r_out.flagged.mean())
                    auc, f_in, f_out = np.mean(aucs, axis=0), np.mean(f_in), np.mean(f_out)
                rows.append([q + two, f"{g} ({len(idx)})", *(f"{a:.2f}" for a in auc), f"{f_in:.0%}", f"{f_out:.0%}"])
        if not ref_label.startswith("stored"):
            # the two complementary signals together: the mean of their shift scores
            for g, idx in groups:
                aucs = []
                for i in ind:
                    refs = {q: ShiftReference(quantity=quantities[q], random_state=0, alternative=alt).fit(
                        [values[q][j] for j in ind if j != i]) for q in ("data", "distance")}
                    s_in = np.mean([refs[q].score([values[q][i]]).score for q in refs], axis=0)
                    s_out = np.mean([refs[q].score([values[q][j] for j in idx]).score for q in refs], axis=0)
                    aucs.append(auroc(s_in, s_out))
                rows.append(["data + distance (mean score)" + two, f"{g} ({len(idx)})", f"{np.mean(aucs):.2f}",
                             *["–"] * (len(head) - 3)])
            # what shift_reference_from_dataset(quantity="any") fits: a pair is as shifted as its most
            # extreme quantity (largest standardized score; flagged when its Bonferroni tail is <= 0.05)
            combos = (("any (max of tau2, distance, data, model)", tuple(quantities)),
                      ("any (max of distance, data)", ("distance", "data")),
                      ("any (max of data, model)", ("data", "model")))
            for combo, qs in combos:
                for g, idx in groups:
                    aucs, f_in, f_out = [], [], []
                    for i in ind:
                        ref = CombinedShiftReference(quantities=qs, reference_params={"random_state": 0, "alternative": alt}
                                                     ).fit({q: [values[q][j] for j in ind if j != i] for q in qs})
                        r_in = ref.score({q: [values[q][i]] for q in qs})
                        r_out = ref.score({q: [values[q][j] for j in idx] for q in qs})
                        aucs.append(auroc(r_in.score, r_out.score))
                        f_in.append(r_in.flagged[0])
                        f_out.append(r_out.flagged.mean())
                    rows.append([combo + two, f"{g} ({len(idx)})", f"{np.mean(aucs):.2f}", *["–"] * (len(head) - 5),
                                 f"{np.mean(f_in):.0%}", f"{np.mean(f_out):.0%}"])
        return rows

    for ref_label in ("held-out indoor Middlebury, leave one out", "stored NUQ embeddings"):
        tables[ref_label] = shift_rows(ref_label, "greater") + shift_rows(ref_label, "two-sided")
    print(f"\nshipped model; in-domain = {len(ind)} indoor Middlebury scenes never trained on; "
          f"{time.perf_counter() - t0:.0f} s so far")
    for ref_label, rows in tables.items():
        print(f"\n## Domain shift, shipped model, reference = {ref_label}\n")
        print(table(head, rows))
    print("\n## Domain shift, shipped model: per image (NUQ query cells; distance in bandwidths)\n")
    print(table(["kind", "image", "mean NN distance", "p99 NN distance", "mean tau^2", "p99 tau^2",
                 "mean sigma^2", "cells with S < p_N (%)"], diag))
    print(f"\ntau^2 ceiling c v / p_N = {ceiling:.3g} px^2 (reached where S << p_N)")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s wall, {time.process_time():.0f} s CPU (pretrained shift)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--bandwidth", default=None,
                        help="NUQ bandwidth rule (default: the library's default, 'knn'); e.g. scott")
    parser.add_argument("--model", choices=("small", "pretrained"), default="small",
                        help="small: train the small pipeline and run every tool (default); pretrained: the "
                             "domain-shift measurement of the shipped model only (needs --data-root)")
    parser.add_argument("--data-root", default=None, help="the shared data folder (holds real/), for --model pretrained")
    parser.add_argument("--save-features", default=None, help="--model pretrained: also write the NUQ query "
                        "features of every image to this .npz")
    parser.add_argument("--values", default=None, help="--model pretrained: a pickle of the per-image values, "
                        "read if it exists (no network pass), else written")
    args = parser.parse_args(argv)
    if args.model == "pretrained":
        if args.data_root is None:
            parser.error("--model pretrained needs --data-root (the folder that holds real/)")
        if args.save_features and args.values and Path(args.values).exists():
            parser.error(f"--save-features needs the network pass that --values {args.values} (an existing file) "
                         "skips: drop one of them")
        warnings.filterwarnings("ignore")
        shift_pretrained(args.data_root, args.save_features, args.values)
        return
    print(f"NUQ bandwidth: {args.bandwidth or 'library default (knn)'}")
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    from bayesrisk.metrics import risk_coverage_curve
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.stereo.datasets import BundledMiddlebury
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
    from bayesrisk.stereo.synthetic import SyntheticStereo
    from bayesrisk.stereo.tools import (predict_dataset, rank_noisy_pixels, shift_reference_from_dataset,
                                        shift_reference_from_embeddings, shift_report)

    n_train, epochs, size = (12, 3, (48, 96)) if args.quick else (24, 4, (64, 128))
    max_disp = 32
    t0 = time.perf_counter()
    clean = SyntheticStereo(n_train, height=size[0], width=size[1], max_disp=max_disp, seed=0,
                            with_occluded=False)
    train = Corrupted(clean)
    pipe = StereoUncertaintyPipeline(max_disp=max_disp, epochs=epochs, batch_size=4, crop_size=None,
                                     nuq_pixels_per_image=100, random_state=0, verbose=0,
                                     nuq=None if args.bandwidth is None else NUQKernelRegressor(bandwidth=args.bandwidth))
    pipe.fit(train)
    print(f"trained {n_train} synthetic {size[0]}x{size[1]} scenes, {epochs} epochs: "
          f"{time.perf_counter() - t0:.0f} s")
    synth_val = SyntheticStereo(8, height=size[0], width=size[1], max_disp=max_disp, seed=1, with_occluded=False)
    synth_test = SyntheticStereo(8, height=size[0], width=size[1], max_disp=max_disp, seed=2, with_occluded=False)
    real = BundledMiddlebury(max_disp=max_disp, downscale=4.0)

    # ------------------------------------------------------------- 1. selection
    kinds = ("total", "data", "model")
    rows, curves = [], {}
    for label, ds in (("synthetic (held out)", synth_test), ("Middlebury (real, /4)", real)):
        acc = {k: [] for k in (*kinds, "random", "oracle")}
        for i, name, sample, pred in predict_dataset(pipe, ds):
            gt = sample["disparity"].numpy()
            valid = sample["valid"].numpy().astype(bool) & (gt < max_disp)
            res = pred.decomposition
            for k in kinds:
                c = risk_coverage_curve(gt, pred.disparity, res.get(k), mask=valid)
                acc[k].append(c.aurc)
                if i == 0:
                    curves.setdefault(label, {})[k] = c
            acc["random"].append(c.risk[-1])
            acc["oracle"].append(float(np.mean(c.oracle)))
        best = min(kinds, key=lambda k: np.mean(acc[k]))
        rows.append([label] + [f"{np.mean(acc[k]):.3f}" + (" **best**" if k == best else "")
                               for k in (*kinds, "random", "oracle")])
    print("\n## Stereo selective prediction: per-image AURC (mean |error| px over coverage), "
          "mean over images\n")
    print(table(["images", "total", "data", "model (tau^2)", "random", "oracle"], rows))

    # ------------------------------------------------------------- 2. curation
    truth = [train.corrupted_mask(i, size)[0] for i in range(n_train)]
    share = float(np.mean(truth))
    cur_rows = []
    for normalize, label in (("data", "|r| / sqrt(U_d)"), ("total", "|r| / sqrt(U_d + tau^2)"),
                             ("none", "|r| (plain)")):
        report = rank_noisy_pixels(pipe, train, normalize=normalize)
        flagged = report.pixel_ranking_mask(share)
        hits = sum(int((f & t).sum()) for f, t in zip(flagged, truth))
        n_flag = sum(int(f.sum()) for f in flagged)
        cur_rows.append([label, f"{hits / max(n_flag, 1):.3f}", f"{hits / sum(int(t.sum()) for t in truth):.3f}"])
    print(f"\n## Stereo curation: per-pixel precision/recall at the corrupted share ({share:.1%} of the "
          "training pixels), in-sample\n")
    print(table(["ranking", "precision", "recall"], cur_rows))

    # ------------------------------------------------------------- 3. shift
    shift_rows = []
    for label, ref in (("stored NUQ embeddings", shift_reference_from_embeddings(pipe, random_state=0)),
                       ("held-out synthetic (8 pairs)", shift_reference_from_dataset(pipe, synth_val))):
        rep_in, rep_out = shift_report(pipe, ref, synth_test), shift_report(pipe, ref, real)
        shift_rows.append([label, f"{auroc(rep_in.score, rep_out.score):.3f}",
                           f"{auroc(rep_in.exceed_fraction, rep_out.exceed_fraction):.3f}",
                           f"{auroc(rep_in.statistics[:, 0], rep_out.statistics[:, 0]):.3f}",
                           f"{rep_in.flagged.mean():.0%}", f"{rep_out.flagged.mean():.0%}"])
    print(f"\n## Domain shift: AUROC, out-of-domain = {len(real)} Middlebury pairs vs in-domain = "
          f"{len(synth_test)} held-out synthetic pairs\n")
    print(table(["reference", "AUROC score (mean log-z)", "AUROC share above ref q99", "AUROC mean tau^2",
                 "in-domain flagged", "out-of-domain flagged"], shift_rows))
    print("\nexample lines (embeddings reference):")
    ref = shift_reference_from_embeddings(pipe, random_state=0)
    print(shift_report(pipe, ref, synth_test).summary_line(0))
    print(shift_report(pipe, ref, real).summary_line(0))

    if not args.no_plots:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(8, 3.3))
        for ax, (label, cs) in zip(axes, curves.items()):
            for k, c in cs.items():
                ax.plot(c.coverage, c.risk, label=k)
            ax.plot(c.coverage, c.oracle, "k:", label="oracle")
            ax.axhline(c.risk[-1], color="grey", ls="--", lw=1, label="random")
            ax.set_title(f"{label}: first image")
            ax.set_xlabel("density (coverage)")
        axes[0].set_ylabel("EPE of accepted pixels (px)")
        axes[0].legend(fontsize=8)
        out = ROOT / "docs" / "figures"
        out.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(out / "risk_coverage_stereo.png", dpi=110)
        print("\nwrote docs/figures/risk_coverage_stereo.png")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s wall, {time.process_time():.0f} s CPU ({'quick' if args.quick else 'full'})")


if __name__ == "__main__":
    main()
