"""Memory flatness of StereoUncertaintyPipeline.predict over many KITTI-sized pairs.

A tiny pipeline is fitted on a few synthetic scenes, then ``--pairs`` random-texture pairs of
``--height`` x ``--width`` (KITTI: 375 x 1242) are predicted in a loop. Peak (VmHWM) and current
(VmRSS) resident memory are read from /proc/self/status after pair 10 and at the end; a leak
shows as a growing peak. Target: end / pair-10 peak within 5 %.

    python benchmarks/memory_flat.py               # 200 pairs
    python benchmarks/memory_flat.py --pairs 30    # quick run
"""
from __future__ import annotations

import argparse
import gc
import resource
import sys
import time


def rss_mib() -> tuple[float, float]:
    """(peak VmHWM, current VmRSS) in MiB; falls back to getrusage's peak."""
    vals = {}
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    key, value = line.split(":", 1)
                    vals[key] = int(value.split()[0]) / 1024
    except OSError:
        pass
    peak = vals.get("VmHWM", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return peak, vals.get("VmRSS", float("nan"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--height", type=int, default=375)
    ap.add_argument("--width", type=int, default=1242)
    ap.add_argument("--max-disp", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tolerance", type=float, default=0.05, help="allowed relative peak growth")
    args = ap.parse_args(argv)
    if args.pairs < 11:
        ap.error("--pairs must be > 10 (the reference is taken after pair 10)")

    import numpy as np
    import torch

    from bayesrisk.stereo import StereoUncertaintyPipeline, SyntheticStereo

    torch.set_num_threads(args.threads)
    train = SyntheticStereo(2, height=32, width=64, max_disp=args.max_disp, seed=0)
    pipe = StereoUncertaintyPipeline(max_disp=args.max_disp, epochs=1, crop_size=None, nuq_pixels_per_image=50,
                                     verbose=0, random_state=0).fit(train)
    rng = np.random.default_rng(0)
    shift = args.max_disp // 2
    ref = None
    t0 = time.perf_counter()
    for i in range(1, args.pairs + 1):
        right = rng.integers(0, 256, (args.height, args.width + shift, 3), dtype=np.uint8)
        left = right[:, shift:]  # constant disparity `shift`, a new texture every pair
        pred = pipe.predict(left, right[:, : args.width])
        assert np.isfinite(pred.total_uncertainty).all()
        del pred, left, right
        if i == 10:
            gc.collect()
            ref = rss_mib()
            print(f"pair {i:4d}: peak {ref[0]:8.1f} MiB, current {ref[1]:8.1f} MiB "
                  f"({(time.perf_counter() - t0) / i:.2f} s/pair)", flush=True)
    gc.collect()
    end = rss_mib()
    ratio = end[0] / ref[0]
    print(f"pair {args.pairs:4d}: peak {end[0]:8.1f} MiB, current {end[1]:8.1f} MiB "
          f"({(time.perf_counter() - t0) / args.pairs:.2f} s/pair)")
    print(f"peak ratio end / pair 10 = {ratio:.4f} (current {end[1] / ref[1]:.4f}); target <= {1 + args.tolerance:.2f}: "
          + ("OK" if ratio <= 1 + args.tolerance else "GROWING"))
    return 0 if ratio <= 1 + args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
