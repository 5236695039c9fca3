"""``fsi2p eval --checkpoint CKPT --data DIR [--split test] --out DIR [--pnp opencv|poselib|usac] [--repeats N]
[--seed S] [--max-pairs N] [--device auto|cpu|cuda] [eval.*=value | data.*=value | model.matching.*=value |
model.patches.stride=N ...]``: the 2D3D-MATR evaluation protocol (:mod:`fsi2p.engine.evaluate`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Callable

from torch import nn

from fsi2p.cli.train import accept_overrides_anywhere
from fsi2p.engine.evaluate import evaluate
from fsi2p.engine.sources import DataSource
from fsi2p.errors import FsI2PError
from fsi2p.geometry.pnp import PNP_BACKENDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint folder, its model.safetensors, or a run folder (uses checkpoints/last)")
    parser.add_argument("--data", required=True, help="prepared dataset folder (metadata/ + data/)")
    parser.add_argument("--split", default=None, help="split to evaluate (default: the config's data.test_split)")
    parser.add_argument("--out", required=True, help="output folder: metrics.json, metrics.md, pairs/")
    parser.add_argument("--pnp", default=None,
                        help=f"PnP backend: {' | '.join(PNP_BACKENDS)} (default: eval.pnp_backend)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="PnP runs per pair with seeds S..S+N-1; reports RR mean and std (default: eval.repeats)")
    parser.add_argument("--seed", type=int, default=None, help="first PnP seed S (default: eval.seed)")
    parser.add_argument("--max-pairs", type=int, default=None, help="evaluate only the first N pairs")
    parser.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="eval.* / data.* / model.matching.* / model.patches.stride overrides, e.g. "
                        "eval.num_correspondences=500 model.matching.fine_topk=2 data.num_workers=0")
    accept_overrides_anywhere(parser)


def check_arguments(args: argparse.Namespace) -> None:
    """The command line's own checks (one-line errors before anything is loaded)."""
    out = Path(os.path.abspath(args.out))
    if out.exists() and not out.is_dir():
        raise FsI2PError(f"--out {out}: exists and is not a folder")
    if args.max_pairs is not None and args.max_pairs < 1:
        raise FsI2PError(f"--max-pairs must be >= 1, got {args.max_pairs}")
    if not Path(args.data).is_dir():
        raise FsI2PError(f"--data {args.data}: dataset folder not found")


def run(args: argparse.Namespace, *, data: DataSource | None = None,
        model_builder: Callable[[Any], nn.Module] | None = None) -> int:
    check_arguments(args)
    evaluate(args.checkpoint, args.data, args.out, split=args.split, pnp_backend=args.pnp, repeats=args.repeats,
             seed=args.seed, max_pairs=args.max_pairs, overrides=list(args.overrides), device=args.device,
             data=data, model_builder=model_builder)
    return 0


def main(argv: list[str] | None = None, *, data: DataSource | None = None,
         model_builder: Callable[[Any], nn.Module] | None = None) -> int:
    """``fsi2p eval`` with injectable data/model (tests run their stand-ins through the real CLI code)."""
    from fsi2p.cli import run_subcommand

    return run_subcommand("fsi2p eval", add_arguments, run, argv, data=data, model_builder=model_builder)
