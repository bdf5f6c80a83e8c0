"""Build ``benchmarks/data/stereo_embeddings.npz``: real stereo embeddings for the calibration benchmark.

A small ``StereoUncertaintyPipeline`` is trained briefly on synthetic scenes only; its 1/4-grid
embeddings and target disparities are then extracted on the seven *real* bundled Middlebury
scenes (downscaled by 2 so every scene fits ``max_disp``). The table holds per row the
embedding ``X`` (float32), the disparity ``y`` (px) and the scene index ``scene`` (names in
``scenes``). It is the input of ``benchmarks/calibration.py`` (problem "stereo").

Run (minutes on a CPU)::

    OMP_NUM_THREADS=1 nice -n 19 python3 benchmarks/make_stereo_embeddings.py
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "data" / "stereo_embeddings.npz"))
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--n-scenes", type=int, default=24, help="synthetic training scenes")
    p.add_argument("--pixels-per-image", type=int, default=400)
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from bayesrisk.stereo.datasets import BUNDLED_SCENES, BundledMiddlebury
    from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline
    from bayesrisk.stereo.synthetic import SyntheticStereo

    t0 = time.time()
    train = SyntheticStereo(args.n_scenes, height=96, width=128, max_disp=48, seed=0)
    pipe = StereoUncertaintyPipeline(max_disp=64, epochs=args.epochs, batch_size=2, crop_size=None,
                                     nuq_pixels_per_image=50, random_state=0, verbose=0)
    pipe.fit(train)
    scenes = list(BUNDLED_SCENES)
    X, y, idx = [], [], []
    for i, scene in enumerate(scenes):
        ds = BundledMiddlebury([scene], max_disp=64, downscale=2)
        emb, disp = pipe.extract_embeddings(ds, pixels_per_image=args.pixels_per_image)
        X.append(emb)
        y.append(disp)
        idx.append(np.full(len(disp), i))
    X, y, idx = np.concatenate(X), np.concatenate(y).astype(np.float32), np.concatenate(idx)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, X=X, y=y, scene=idx.astype(np.int16), scenes=np.array(scenes),
                        info=np.array(f"StereoUncertaintyPipeline(small, max_disp=64), {args.epochs} "
                                      f"epochs on {args.n_scenes} synthetic scenes; embeddings of "
                                      "the bundled Middlebury scenes at downscale 2"))
    print(f"{out}: X {X.shape}, y {y.shape}, {out.stat().st_size / 1e6:.2f} MB, {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
