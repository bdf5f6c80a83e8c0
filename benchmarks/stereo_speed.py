"""Speed and memory of the GwcNet presets (bayesrisk.stereo.models).

Every measurement runs in a fresh subprocess so that peak memory is that run's alone:

- CPU: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` after the timed passes minus its value after
  building the model and the inputs (the peak resident memory the forward pass adds);
- CUDA: ``torch.cuda.max_memory_allocated`` over the timed passes.

Usage::

    python benchmarks/stereo_speed.py                       # KITTI 384x1248, small:64 paper:64 paper:192
    python benchmarks/stereo_speed.py --configs small:64 --height 128 --width 160 --train-step --batch 2
    python benchmarks/stereo_speed.py --device cuda --repeats 10
    python benchmarks/stereo_speed.py --with-uncertainty     # + data and model uncertainty overhead

``--model pretrained|PATH`` times a fitted pipeline end to end instead (the shipped model by
default): on a ``--height`` x ``--width`` pair (``--left``/``--right`` image files, or a synthetic
scene), ``predict`` and, inside that same call (wrappers on the pipeline instance), its network
part (inference-scale pass + forward, what any disparity network pays), its data uncertainty (the
data strategy of ``bayesrisk.stereo.uncertainty``: PMF mean and variance) and its model uncertainty
(``NUQMaps.tau2``: NUQ tau**2 on the query grid, upsampled); the softmax-based moments of before are
timed on the same logits as a reference. It prints the overhead of the uncertainty (predict - network) as a percentage of the
network part, in wall time and in process CPU time (the steadier figure on a shared machine, exact
with ``--threads 1``), and, timed in the same loop, ``predict_disparity`` (the network and the
disparity's point estimate, no uncertainty: what a user of the disparity alone pays) with the
overhead of ``predict`` over it. With ``--nuq-algorithm a,b,...`` the NUQ is refitted with each search and
every variant is timed in the same run, interleaved (medians of ``--repeats``); a calibrated
pipeline keeps its calibration for the refitted NUQ (``refit_nuq`` drops it; its cost does not
depend on the fitted scales)::

    python benchmarks/stereo_speed.py --model pretrained --height 375 --width 1242 --repeats 3
    python benchmarks/stereo_speed.py --model pretrained --left L.png --right R.png --nuq-algorithm torch,torch-ivf
    python benchmarks/stereo_speed.py --model pretrained --left L.png --right R.png --nuq-algorithm torch-ivf \
        --with-before          # + the variant of before (exact search, softmax moments), same run

``--with-uncertainty`` times, after the final-head forward, ``pmf_moments`` + ``pmf_interval`` on the
logits (data uncertainty) and ``NUQKernelRegressor.predict_uncertainty`` on the 1/4-grid embedding
(model uncertainty, NUQ fitted on ``--nuq-train`` random embeddings), and prints their overhead as a
percentage of the forward pass.  Parts whose modules are missing are reported as skipped.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux: KiB


def _sync(device):
    import torch
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device, repeats):
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        result = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return result, times


def _uncertainty(args, model, out, device):
    """Time data (PMF) and model (NUQ) uncertainty on one forward output; returns a dict."""
    import numpy as np
    import torch
    res = {}
    logits = out["logits"][-1]
    try:
        from bayesrisk.bins import bin_centers, make_bin_edges
        from bayesrisk.pmf import pmf_interval, pmf_moments
    except ImportError as exc:
        res["data_skipped"] = str(exc)
    else:
        edges_np = make_bin_edges(model.max_disp, 0, model.max_disp)
        edges = torch.as_tensor(edges_np, dtype=logits.dtype, device=device)
        centers = torch.as_tensor(bin_centers(edges_np), dtype=logits.dtype, device=device)

        def data():
            with torch.no_grad():
                return pmf_moments(logits, centers, dim=1), pmf_interval(logits, edges, 0.95, dim=1)
        data()
        _, t = _timed(data, device, args.repeats)
        res["data_s"] = min(t)
    try:
        from bayesrisk.nuq import NUQKernelRegressor
    except ImportError as exc:
        res["model_skipped"] = str(exc)
        return res
    emb = out["embedding"][0]                                    # (E, h, w)
    queries = emb.permute(1, 2, 0).reshape(-1, emb.shape[0]).float().cpu().numpy()
    rng = np.random.default_rng(0)
    scale = queries.std(axis=0, keepdims=True) + 1e-6
    train = (queries.mean(axis=0, keepdims=True)
             + scale * rng.standard_normal((args.nuq_train, queries.shape[1]))).astype(np.float32)
    target = rng.uniform(0, model.max_disp, args.nuq_train)
    import inspect
    kwargs = {"algorithm": args.nuq_algorithm or "auto"}
    if "device" in inspect.signature(NUQKernelRegressor).parameters:
        kwargs["device"] = args.device                            # NUQ's own torch backend
    nuq = NUQKernelRegressor(**kwargs).fit(train, target)
    nuq.predict_uncertainty(queries[:64])
    _, t = _timed(lambda: nuq.predict_uncertainty(queries), device, max(1, args.repeats // 2))
    res["model_s"] = min(t)
    res["nuq_queries"] = int(queries.shape[0])
    return res


def child(args):
    """One measurement in this process; prints a JSON line."""
    import torch
    from bayesrisk.stereo.models import GwcNet, GwcNetConfig

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    preset, max_disp = args.child.split(":")
    torch.manual_seed(0)
    model = GwcNet(GwcNetConfig.preset(preset, max_disp=int(max_disp))).to(device)
    left = torch.rand(args.batch, 3, args.height, args.width, device=device)
    right = torch.rand_like(left)
    n_params = sum(p.numel() for p in model.parameters())
    base = _maxrss_mib()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base_cuda = torch.cuda.memory_allocated(device)
    if args.train_step:
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)

        def step():
            out = model(left, right)
            loss = sum(w * lg.mean() for w, lg in zip(model.heads_weights, out["logits"]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            return out
        fn = step
    else:
        model.eval()

        def fn():
            with torch.no_grad():
                return model(left, right)
    fn()                                                        # warm-up
    out, times = _timed(fn, device, args.repeats)
    res = dict(config=args.child, mode="train_step" if args.train_step else "forward",
               device=str(device), threads=args.threads, input=list(left.shape),
               params=n_params, embedding=list(out["embedding"].shape),
               time_s=min(times), time_median_s=sorted(times)[len(times) // 2],
               peak_mib=(_maxrss_mib() - base))
    if device.type == "cuda":
        res["peak_mib"] = (torch.cuda.max_memory_allocated(device) - base_cuda) / 2 ** 20
    if args.with_uncertainty and not args.train_step:
        res.update(_uncertainty(args, model, out, device))
    print(json.dumps(res))


def _softmax_moments(logits, centers, dim=1, widths=None):
    """``pmf_moments`` as computed before its tiled path (softmax, then two passes): the reference."""
    import torch

    p = torch.softmax(logits, dim=dim)
    shape = [1] * logits.ndim
    shape[dim] = -1
    c = torch.as_tensor(centers, dtype=logits.dtype).reshape(shape)
    mean = (p * c).sum(dim)
    var = (p * (c - mean.unsqueeze(dim)).square()).sum(dim)
    if widths is not None:
        var = var + (p * torch.as_tensor(widths, dtype=logits.dtype).reshape(shape).square() / 12.0).sum(dim)
    return mean, var


BEFORE = "before: torch, softmax moments, PMF mean"


def pipeline_speed(args):
    """Network part vs data uncertainty, model uncertainty and the full predict of a fitted
    pipeline, for each ``--nuq-algorithm`` (NUQ refitted with it; default: as loaded), all in
    one run and interleaved; prints one line per algorithm and returns the rows."""
    import numpy as np
    import torch

    import bayesrisk.stereo.pipeline as pipe_mod
    from bayesrisk.nuq import NUQKernelRegressor
    from bayesrisk.stereo import StereoUncertaintyPipeline
    from bayesrisk.stereo.prediction import to_image_tensor

    torch.set_num_threads(args.threads)
    pipe = (StereoUncertaintyPipeline.pretrained() if args.model == "pretrained"
            else StereoUncertaintyPipeline.load(args.model))
    pipe.verbose = 0
    if args.left:
        from bayesrisk.stereo.io import read_image
        left, right = read_image(args.left), read_image(args.right)
    else:
        from bayesrisk.stereo.synthetic import SyntheticStereo
        s = SyntheticStereo(1, height=args.height, width=args.width, max_disp=pipe.max_disp, seed=0,
                            ground_prob=1.0)[0]
        left, right = s["left"].permute(1, 2, 0).numpy(), s["right"].permute(1, 2, 0).numpy()
    lt, _ = to_image_tensor(left, "left"), to_image_tensor(right, "right")  # both checked
    edges = torch.as_tensor(pipe.bin_edges_, dtype=torch.float32)
    centers = 0.5 * (edges[1:] + edges[:-1])

    # one NUQ per algorithm, refitted on the stored embeddings (None: the pipeline's own)
    names = args.nuq_algorithm.split(",") if args.nuq_algorithm else [None]
    if args.with_before:
        names = [BEFORE] + names
    variants = {}
    calibration = getattr(pipe, "calibration_", None)  # refit_nuq drops it; kept for timing (same work)
    loaded = pipe.nuq_
    for name in names:
        if name is None or loaded is None:
            variants[name or "as loaded"] = (loaded, float("nan"))
            continue
        t0 = time.perf_counter()
        algorithm = "torch" if name == BEFORE else name
        pipe.refit_nuq(NUQKernelRegressor(**dict(pipe.nuq_.get_params(deep=False), algorithm=algorithm)))
        variants[name] = (pipe.nuq_, time.perf_counter() - t0)
        pipe.calibration_ = calibration
    # the modules that call pmf_moments on the predict path (imported there by name; the data
    # strategy calls it through distribution.pmf_point_estimate)
    import bayesrisk.distribution as dist_mod
    import bayesrisk.stereo.inference_scale as scale_mod
    import bayesrisk.stereo.uncertainty as unc_mod
    moment_users = [m for m in (pipe_mod, scale_mod, unc_mod, dist_mod) if hasattr(m, "pmf_moments")]
    tiled_moments = dist_mod.pmf_moments

    point = {k: pipe.get_params()[k] for k in ("point_estimate", "mode_radius")}

    def use(key, nuq):
        """Select a variant: its NUQ, and for BEFORE the softmax moments wherever predict calls
        them and the PMF mean as the disparity (the code before the speed work; its calibration
        is the loaded one relabelled, which costs the same)."""
        pipe.nuq_ = nuq
        for m in moment_users:
            m.pmf_moments = _softmax_moments if key == BEFORE else tiled_moments
        pipe.set_params(**({"point_estimate": "mean"} if key == BEFORE else point))
        if calibration is not None:
            pipe.calibration_ = dict(calibration, **({"point_estimate": "mean"} if key == BEFORE else point))

    # the parts are timed inside predict, by wrappers on this pipeline instance: the network
    # (the inference-scale pass, which runs its own forward, + the forward), the data-uncertainty
    # strategy's call and the NUQ strategy's tau2 (bayesrisk.stereo.uncertainty)
    state = {"acc": None, "in_scale": False, "logits": None}

    def timer(part, fn, name=""):
        def timed_step(*a, **k):
            if state["acc"] is None or (name == "_forward" and state["in_scale"]):
                return fn(*a, **k)
            state["in_scale"] = name == "_resolve_scale"
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                out = fn(*a, **k)
            finally:
                state["in_scale"] = False
            state["acc"][part][0] += time.perf_counter() - t0
            state["acc"][part][1] += time.process_time() - c0
            if part == "data":
                state["logits"] = a[0]
            return out
        return timed_step

    class TimedData:
        """The data-uncertainty strategy, its call timed."""

        def __init__(self, inner):
            self.inner, self.call = inner, timer("data", inner.__call__)

        def __call__(self, *a, **k):
            return self.call(*a, **k)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    strategies = pipe._strategies

    def timed_strategies(*a, **k):
        data, model = strategies(*a, **k)
        if hasattr(model, "tau2"):
            model.tau2 = timer("model", model.tau2)
        return TimedData(data), model

    pipe._resolve_scale = timer("network", pipe._resolve_scale, "_resolve_scale")
    pipe._forward = timer("network", pipe._forward, "_forward")
    pipe._strategies = timed_strategies
    for key, (nuq, _) in variants.items():  # warm-up (allocations, search structures)
        use(key, nuq)
        pipe.predict(left, right)
    parts = ("network", "data", "model", "predict", "data_softmax", "disparity")
    times = {key: {p: [] for p in parts} for key in variants}
    cpu = {key: {p: [] for p in parts} for key in variants}  # process CPU time (all threads)
    for _ in range(args.repeats):
        for key, (nuq, _) in variants.items():
            use(key, nuq)
            state["acc"] = {p: [0.0, 0.0] for p in ("network", "data", "model")}
            t0, c0 = time.perf_counter(), time.process_time()
            pred = pipe.predict(left, right)
            times[key]["predict"].append(time.perf_counter() - t0)
            cpu[key]["predict"].append(time.process_time() - c0)
            for p, (w, c) in state["acc"].items():
                times[key][p].append(w)
                cpu[key][p].append(c)
            state["acc"] = None
            logits, state["logits"] = state["logits"], None
            if logits is not None:  # the softmax-based moments on the same logits, for reference
                with torch.no_grad():
                    t0, c0 = time.perf_counter(), time.process_time()
                    _softmax_moments(logits, centers)
                    times[key]["data_softmax"].append(time.perf_counter() - t0)
                    cpu[key]["data_softmax"].append(time.process_time() - c0)
            del logits
            # the disparity alone (network + point estimate, no uncertainty): predict_disparity
            t0, c0 = time.perf_counter(), time.process_time()
            pipe.predict_disparity(left, right)
            times[key]["disparity"].append(time.perf_counter() - t0)
            cpu[key]["disparity"].append(time.process_time() - c0)
    for name in ("_resolve_scale", "_forward", "_strategies"):
        pipe.__dict__.pop(name, None)
    use(None, pipe.nuq_)
    scale = pred.inference_scale
    grid = ((lt.shape[-2] * scale + 3) // 4, (lt.shape[-1] * scale + 3) // 4)
    rows = []
    for key, (nuq, fit_s) in variants.items():
        med = {k: (float(np.median(v)) if v else 0.0) for k, v in times[key].items()}
        med_cpu = {k: (float(np.median(v)) if v else 0.0) for k, v in cpu[key].items()}
        net, full = med["network"], med["predict"]
        row = {"model": args.model, "nuq_algorithm": key, "input": list(lt.shape[-2:]), "threads": args.threads,
               "inference_scale": scale, "repeats": args.repeats, "network_s": net, "data_s": med["data"],
               "data_softmax_s": med["data_softmax"], "model_s": med["model"], "predict_s": full,
               "uncertainty_overhead": (full - net) / net, "nuq_fit_s": fit_s, "disparity_s": med["disparity"],
               "overhead_vs_disparity": (full - med["disparity"]) / med["disparity"],
               "cpu_overhead_vs_disparity": (med_cpu["predict"] - med_cpu["disparity"]) / med_cpu["disparity"],
               "cpu_s": med_cpu, "cpu_overhead": (med_cpu["predict"] - med_cpu["network"]) / med_cpu["network"],
               "nuq_queries": int(np.prod(grid) // max(1, int(pipe.nuq_query_stride)) ** 2),
               "nuq_points": int(len(pipe.nuq_train_targets_)) if nuq is not None else 0,
               "nuq_dim": int(pipe.nuq_train_embeddings_.shape[1]) if nuq is not None else 0,
               "calibrated": getattr(pipe, "calibration_", None) is not None,
               "mean_disparity": float(pred.disparity.mean())}
        rows.append(row)
        print(f"{args.model} [NUQ {key}]: input {tuple(row['input'])} x{args.threads} threads, inference scale "
              f"{scale:.3g}, median of {args.repeats}, inside predict: network {net:.3f} s | data uncertainty "
              f"{med['data']:.3f} s "
              f"({100 * med['data'] / net:.1f} %; softmax reference {med['data_softmax']:.3f} s) | model "
              f"uncertainty {med['model']:.3f} s ({100 * med['model'] / net:.1f} %; ~{row['nuq_queries']} queries "
              f"against {row['nuq_points']} points in {row['nuq_dim']} dims) | predict {full:.3f} s -> "
              f"uncertainty adds {100 * row['uncertainty_overhead']:.1f} % (CPU time: network "
              f"{med_cpu['network']:.3f} s, data {med_cpu['data']:.3f} s, model {med_cpu['model']:.3f} s, predict "
              f"{med_cpu['predict']:.3f} s -> {100 * row['cpu_overhead']:.1f} %) | predict_disparity (network + "
              f"point estimate, no uncertainty) {med['disparity']:.3f} s -> predict adds "
              f"{100 * row['overhead_vs_disparity']:.1f} % to it (CPU {med_cpu['disparity']:.3f} s -> "
              f"{100 * row['cpu_overhead_vs_disparity']:.1f} %)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows if len(rows) > 1 else rows[0]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--configs", nargs="+", default=["small:64", "paper:64", "paper:192"],
                   help="preset:max_disp entries")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--width", type=int, default=1248)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--train-step", action="store_true",
                   help="time forward + backward + Adam step in train mode (all heads)")
    p.add_argument("--with-uncertainty", action="store_true")
    p.add_argument("--nuq-train", type=int, default=50_000)
    p.add_argument("--nuq-algorithm", default=None,
                   help="NUQ neighbour search: auto, torch, torch-ivf, faiss-ivf, faiss-hnsw, ... (see "
                        "bayesrisk.neighbors; default auto). With --model: comma-separated, NUQ refitted with "
                        "each and timed in the same run (default: the pipeline's own)")
    p.add_argument("--json", default=None, help="with --model: write the rows as JSON here")
    p.add_argument("--with-before", action="store_true",
                   help="with --model: add the variant of before the speed work (exact torch search and the "
                        "softmax-based PMF moments), timed in the same run")
    p.add_argument("--model", default=None, help="'pretrained' or a model file: time that pipeline end to end")
    p.add_argument("--left", default=None, help="with --model: left image file (default: a synthetic scene)")
    p.add_argument("--right", default=None, help="with --model: right image file")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.model:
        return pipeline_speed(args)
    if args.child:
        return child(args)
    passthrough = [a for a in (argv if argv is not None else sys.argv[1:])]
    rows = []
    for cfg in args.configs:
        cmd = [sys.executable, __file__, *passthrough, "--child", cfg]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{cfg}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append(row)
        line = (f"{row['config']:>10} {row['mode']:>10} {row['device']} x{row['threads']} "
                f"input {tuple(row['input'])} params {row['params'] / 1e6:.2f}M "
                f"E {row['embedding'][1]}: {row['time_s']:.3f} s (median {row['time_median_s']:.3f}), "
                f"peak +{row['peak_mib']:.0f} MiB")
        if "data_s" in row:
            line += f" | data unc {row['data_s']:.3f} s ({100 * row['data_s'] / row['time_s']:.1f} %)"
        if "model_s" in row:
            line += (f" | model unc (NUQ, {row['nuq_queries']} queries) {row['model_s']:.3f} s "
                     f"({100 * row['model_s'] / row['time_s']:.1f} %)")
        for key in ("data_skipped", "model_skipped"):
            if key in row:
                line += f" | {key}: {row[key]}"
        print(line, flush=True)
    return rows


if __name__ == "__main__":
    main()
