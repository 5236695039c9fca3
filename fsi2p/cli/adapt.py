"""``fsi2p adapt --raw DIR --out RUN [--from MODEL] [--minutes M]``: a recording -> a model of its scene
(:mod:`fsi2p.engine.adapt`)."""

from __future__ import annotations

import argparse

from fsi2p.api import REGISTER_CHECKPOINT
from fsi2p.cli.train import accept_overrides_anywhere
from fsi2p.engine.adapt import AdaptOptions, adapt


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--raw", required=True,
                        help="the recording: a TUM RGB-D recording (rgb.txt, depth.txt, groundtruth.txt) or a "
                             "7-Scenes-layout scene (seq-XX/frame-*.color.png, .depth.png, .pose.txt)")
    parser.add_argument("--out", required=True,
                        help="new run folder: data/, train/, val/, model.safetensors and its card model.json")
    parser.add_argument("--from", dest="source", default=str(REGISTER_CHECKPOINT), metavar="MODEL",
                        help="the model to start from (default: the shipped real-desk model)")
    parser.add_argument("--minutes", type=float, default=60.0,
                        help="time budget of training and validation, summed over --resume (default 60)")
    parser.add_argument("--eval-every", type=int, default=250, help="optimizer steps between validations")
    parser.add_argument("--patience", type=int, default=4,
                        help="stop after this many validations without improvement (default 4)")
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    parser.add_argument("--format", dest="fmt", choices=("auto", "tum", "7scenes"), default="auto",
                        help="recording layout (default: tum when rgb.txt is there, else 7scenes)")
    parser.add_argument("--holdout", default="val=0.15;test=0",
                        help="TUM: contiguous blocks held out at the recording's end (default 'val=0.15;test=0'; a "
                             "test block is never trained or selected on)")
    parser.add_argument("--frames-per-fragment", type=int, default=25, help="depth frames fused per fragment")
    parser.add_argument("--min-overlap", type=float, default=None, help="keep pairs with at least this overlap")
    parser.add_argument("--val-pairs", type=int, default=None, help="validate on the first N validation pairs")
    parser.add_argument("--workers", type=int, default=1, help="processes for preparing the recording")
    parser.add_argument("--resume", action="store_true", help="continue the adaptation in --out")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="training overrides on top of the recipe, e.g. train.lr=5e-5 data.train_max_points=16000")
    accept_overrides_anywhere(parser)


def run(args: argparse.Namespace) -> int:
    opts = AdaptOptions(raw=args.raw, out=args.out, source=args.source, minutes=args.minutes,
                        eval_every=args.eval_every, patience=args.patience, max_steps=args.max_steps, fmt=args.fmt,
                        holdout=args.holdout, val_pairs=args.val_pairs, frames_per_fragment=args.frames_per_fragment,
                        min_overlap=args.min_overlap, workers=args.workers,
                        overrides=tuple(args.overrides))
    adapt(opts, resume=args.resume)
    return 0
