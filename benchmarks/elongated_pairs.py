"""Time of the shipped model on a very wide and a very tall pair of the same size (issue 24).

    python benchmarks/elongated_pairs.py [--width 2000]

Prints, for H x W = 64 x WIDTH and WIDTH x 64 (a random texture shifted 3 px), the seconds of one
``predict`` at scale 1 and with ``inference_scale="auto"`` (and the factor "auto" chose).
"""
import argparse
import time
import warnings

import numpy as np
import torch

from bayesrisk.stereo.pipeline import StereoUncertaintyPipeline


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=2000)
    args = parser.parse_args()
    torch.set_num_threads(2)
    pipe = StereoUncertaintyPipeline.pretrained()
    rng = np.random.default_rng(0)
    for h, w in ((64, args.width), (args.width, 64)):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        right = np.roll(img, -3, axis=1)
        for scale in (1.0, "auto"):
            pipe.set_params(inference_scale=scale)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                pred = pipe.predict(img, right)
            print(f"{h}x{w} inference_scale={scale!r}: factor {pred.inference_scale:g}, "
                  f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
