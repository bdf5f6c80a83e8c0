"""``python -m bayesrisk.experiments TABLE [TABLE ...] --profile laptop|paper [--quick] [--out DIR]``.

``python -m bayesrisk.experiments pretrain --data-root DIR`` runs the shipped model's recipe
(:mod:`bayesrisk.experiments.pretrain`).
"""
from __future__ import annotations

import argparse
import ast
import sys

from .profiles import PROFILES
from .runner import TABLES, run_tables


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["pretrain"]:
        from .pretrain import main as pretrain_main

        return pretrain_main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m bayesrisk.experiments", description=__doc__)
    parser.add_argument("tables", nargs="+", choices=list(TABLES) + ["all"], help="tables to generate")
    parser.add_argument("--profile", default="laptop", choices=tuple(PROFILES))
    parser.add_argument("--quick", action="store_true", help="tiny settings (code check, numbers meaningless)")
    parser.add_argument("--out", default="bayesrisk-experiments", help="output folder")
    parser.add_argument("--dataset", default=None, help="dataset name (e.g. kitti2015); default: profile's")
    parser.add_argument("--root", default=None, help="dataset root folder")
    parser.add_argument("--device", default=None, help="torch device (cpu, cuda)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override any Profile field (Python literal), e.g. --set n_members=2")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not save/reuse fitted pipelines in OUT/models (default: reuse same-profile models)")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in (("dataset", args.dataset), ("root", args.root), ("device", args.device),
                                   ("seed", args.seed), ("epochs", args.epochs)) if v is not None}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            overrides[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            overrides[key] = value
    if args.profile == "paper" and not args.quick and overrides.get("root") is None:
        parser.error("--profile paper needs --root (and --dataset, default kitti2015)")
    run_tables(args.tables, profile=args.profile, quick=args.quick, out=args.out, verbose=0 if args.quiet else 1,
               cache=not args.no_cache, **overrides)
    return 0


if __name__ == "__main__":
    sys.exit(main())
