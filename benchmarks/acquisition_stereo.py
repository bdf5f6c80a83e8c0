"""Stereo acquisition: which pairs to label next, by tau^2 vs total uncertainty vs random.

A small pipeline is trained on a few synthetic scenes (the labelled set). The unlabelled pool
holds more synthetic scenes of the same generator and the three bundled real Middlebury scenes
that are not evaluated (Cloth3, Reindeer, Wood2, 4x downscaled); the test set is the four
bundled evaluation scenes (cones, teddy, tsukuba, venus, 4x downscaled), real like the rare
part of the pool. Each round, ``rank_pairs_for_labeling`` picks ``--batch`` pool pairs by the
mean raw tau^2 of their map ("model"), by the mean calibrated-or-raw total ("total") or at random;
they join the labelled set and the network is fine-tuned from its current weights for
``--finetune-epochs`` epochs (NUQ refitted on the labelled set), then evaluated. Everything is
seeded per seed (initial training, synthetic scenes, random picks); the same initial network is
shared by the three strategies of a seed. Prints the test EPE after each round (mean +- s.e. over
seeds) and how many real pool pairs each strategy picked.

    python benchmarks/acquisition_stereo.py --quick          # 1 seed, 2 rounds (~3 min on one core)
    python benchmarks/acquisition_stereo.py                  # 5 seeds, 3 rounds of 2 pairs
"""
from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

STRATEGIES = ("model", "total", "random")
REAL_POOL = ("Cloth3", "Reindeer", "Wood2")
TEST_SCENES = ("cones", "teddy", "tsukuba", "venus")


def _fine_tuned(pipe, labelled, epochs, seed):
    """A copy of ``pipe`` trained ``epochs`` more epochs on ``labelled`` from its current weights."""
    from sklearn.base import clone

    new = clone(pipe).set_params(epochs=epochs, random_state=seed, lr_decay_epochs=())
    return new.fit(labelled, initial_state_dict=pipe.model_.state_dict())


def run_seed(seed, args):
    """Test EPE per round (list per strategy) and the real pool pairs each strategy picked."""
    import torch
    from torch.utils.data import ConcatDataset, Subset

    from bayesrisk.stereo.datasets import BundledMiddlebury
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
    from bayesrisk.stereo.synthetic import SyntheticStereo
    from bayesrisk.stereo.tools import rank_pairs_for_labeling
    from bayesrisk.stereo.training import CachedDataset

    size, max_disp = (64, 128), 32
    start = CachedDataset(SyntheticStereo(args.n_start, height=size[0], width=size[1], max_disp=max_disp,
                                          seed=100 + seed, with_occluded=False))
    synthetic_pool = CachedDataset(SyntheticStereo(args.n_pool, height=size[0], width=size[1], max_disp=max_disp,
                                                   seed=200 + seed, with_occluded=False))
    real_pool = CachedDataset(BundledMiddlebury(list(REAL_POOL), max_disp=max_disp, downscale=4.0))
    pool = ConcatDataset([synthetic_pool, real_pool])
    is_real = np.r_[np.zeros(len(synthetic_pool), bool), np.ones(len(real_pool), bool)]
    test = BundledMiddlebury(list(TEST_SCENES), max_disp=max_disp, downscale=4.0)

    torch.manual_seed(seed)
    base = StereoUncertaintyPipeline(max_disp=max_disp, epochs=args.epochs, batch_size=4, crop_size=(48, 96),
                                     nuq_pixels_per_image=100, random_state=seed, verbose=0).fit(start)
    epe0 = base.evaluate(test, calibrated=False).summary()["epe"]
    rng = np.random.default_rng(seed)
    curves, real_picked = {}, {}
    for strategy in STRATEGIES:
        pipe, chosen, epe = base, [], [epe0]
        for r in range(args.rounds):
            left = np.array([i for i in range(len(pool)) if i not in chosen])
            if strategy == "random":
                picks = rng.choice(left, size=args.batch, replace=False).tolist()
            else:
                order, _ = rank_pairs_for_labeling(pipe, Subset(pool, left.tolist()), by=strategy, n=args.batch)
                picks = left[order].tolist()
            chosen += picks
            labelled = ConcatDataset([start, Subset(pool, chosen)])
            pipe = _fine_tuned(pipe, labelled, args.finetune_epochs, seed * 100 + r)
            epe.append(pipe.evaluate(test, calibrated=False).summary()["epe"])
        curves[strategy], real_picked[strategy] = epe, int(is_real[chosen].sum())
        print(f"  seed {seed} {strategy:>6}: EPE {' -> '.join(f'{e:.3f}' for e in epe)} px, "
              f"real pairs picked {real_picked[strategy]} of {len(chosen)}", flush=True)
    return curves, real_picked


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 seed, 2 rounds, fewer epochs")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=2, help="pairs labelled per round")
    parser.add_argument("--n-start", type=int, default=8, help="synthetic pairs labelled at the start")
    parser.add_argument("--n-pool", type=int, default=12, help="synthetic pairs in the pool (plus 3 real)")
    parser.add_argument("--epochs", type=int, default=4, help="epochs of the initial training")
    parser.add_argument("--finetune-epochs", type=int, default=2)
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.rounds, args.epochs, args.finetune_epochs = 1, 2, 3, 1
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    print(f"{args.seeds} seeds, {args.rounds} rounds of {args.batch} pairs; start {args.n_start} synthetic pairs, "
          f"pool {args.n_pool} synthetic + {len(REAL_POOL)} real; test {', '.join(TEST_SCENES)} (/4); "
          f"initial {args.epochs} epochs, fine-tune {args.finetune_epochs} per round", flush=True)
    results = [run_seed(s, args) for s in range(args.seeds)]
    print(f"\n## Stereo acquisition: test EPE (px) after each round, mean ± s.e. over {args.seeds} seeds\n")
    head = ["strategy"] + [f"{args.n_start + r * args.batch} labelled" for r in range(args.rounds + 1)] + [
        "mean over rounds 1+", "real pairs picked (mean)"]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for strategy in STRATEGIES:
        E = np.array([c[strategy] for c, _ in results])  # (seeds, rounds + 1)
        se = E.std(0, ddof=1) / np.sqrt(len(E)) if len(E) > 1 else np.zeros(E.shape[1])
        cells = [f"{m:.3f} ± {s:.3f}" for m, s in zip(E.mean(0), se)]
        later = E[:, 1:].mean(1)
        cells.append(f"{later.mean():.3f}")
        cells.append(f"{np.mean([p[strategy] for _, p in results]):.1f} of {args.rounds * args.batch}")
        print(f"| {strategy} | " + " | ".join(cells) + " |")
    wins = {s: int(sum(np.mean(c[s][1:]) < np.mean(c["random"][1:]) for c, _ in results)) for s in ("model", "total")}
    print(f"\nseeds where the strategy's mean EPE over rounds 1+ is below random's: model {wins['model']} of "
          f"{args.seeds}, total {wins['total']} of {args.seeds}; wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
