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

Stereo acquisition (choosing pairs to label and fine-tuning) is not benchmarked: one
round of retraining costs as much as this whole script.

    python benchmarks/uncertainty_tools_stereo.py --quick   # ~1-2 min on one core
    python benchmarks/uncertainty_tools_stereo.py           # more scenes and epochs
    python benchmarks/uncertainty_tools_stereo.py --quick --bandwidth scott --no-plots

NUQ is the library's default (``bandwidth="knn"``, ``tau^2 = sigma^2/(S + p_N)``,
docs/algorithms.md) unless ``--bandwidth`` names another rule.
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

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


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--bandwidth", default=None,
                        help="NUQ bandwidth rule (default: the library's default, 'knn'); e.g. scott")
    args = parser.parse_args(argv)
    print(f"NUQ bandwidth: {args.bandwidth or 'library default (knn)'}")
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    from bayesrisk.selection import risk_coverage_curve
    from bayesrisk.shift import roc_auc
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
    for label, ref in (("stored NUQ embeddings", shift_reference_from_embeddings(pipe)),
                       ("held-out synthetic (8 pairs)", shift_reference_from_dataset(pipe, synth_val))):
        rep_in, rep_out = shift_report(pipe, ref, synth_test), shift_report(pipe, ref, real)
        shift_rows.append([label, f"{roc_auc(rep_in.score, rep_out.score):.3f}",
                           f"{roc_auc(rep_in.exceed_fraction, rep_out.exceed_fraction):.3f}",
                           f"{roc_auc(rep_in.statistics[:, 0], rep_out.statistics[:, 0]):.3f}",
                           f"{rep_in.flagged.mean():.0%}", f"{rep_out.flagged.mean():.0%}"])
    print(f"\n## Domain shift: AUROC, out-of-domain = {len(real)} Middlebury pairs vs in-domain = "
          f"{len(synth_test)} held-out synthetic pairs\n")
    print(table(["reference", "AUROC score (mean log-z)", "AUROC share above ref q99", "AUROC mean tau^2",
                 "in-domain flagged", "out-of-domain flagged"], shift_rows))
    print("\nexample lines (embeddings reference):")
    ref = shift_reference_from_embeddings(pipe)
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
