"""``fsi2p train --config CFG --data DIR --out RUN [key=value ...] [--resume] [--fork CKPT] [--max-iterations N]``
(or ``torchrun --nproc_per_node N -m fsi2p.train ...`` for DDP): :mod:`fsi2p.engine.trainer`."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any, Callable

from torch import nn

from fsi2p.config import Config, apply_overrides, load_config
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.resume import fork_run, fork_source
from fsi2p.engine.sources import DataSource
from fsi2p.engine.trainer import train
from fsi2p.errors import FsI2PError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help="config name (fsi2p/configs/<name>.yaml) or YAML path (default: base; on --resume: "
                             "the run's own config)")
    parser.add_argument("--data", default=None, help="prepared dataset folder (sets data.root)")
    parser.add_argument("--format", default=None, help="dataset layout (sets data.format)")
    parser.add_argument("--out", required=True, help="run folder: config.yaml, metrics.csv, curves.png, checkpoints/")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoints/last exactly where it stopped (starts fresh if none)")
    parser.add_argument("--fork", default=None, metavar="CKPT",
                        help="start OUT as an exact continuation of the full checkpoint CKPT (a checkpoint or run "
                             "folder: weights, Adam state, RNG, data position) under CKPT's config plus the given "
                             "overrides: a side-by-side variant of a run from the same state")
    parser.add_argument("--init", default=None, metavar="MODEL",
                        help="fine-tune: start from these weights (a .safetensors file, checkpoint or run folder) "
                             "under the config stored in them, with the overrides on top (a new run)")
    parser.add_argument("--max-iterations", type=int, default=None,
                        help="stop after N optimizer steps in total (sets train.max_iterations)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. train.lr=3e-4 data.image_size=[240,320] (anywhere on the line)")
    accept_overrides_anywhere(parser)


_OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)+=")


def accept_overrides_anywhere(parser: argparse.ArgumentParser) -> None:
    """Let ``key.sub=value`` tokens sit between options (argparse alone takes one contiguous run of positionals).

    The parser's ``parse_known_args`` (which the top-level CLI's sub-command dispatch calls) first pulls out every
    token that looks like an override and is not the value of an option, then parses the rest.
    """
    original = parser.parse_known_args

    def parse_known_args(args: list[str] | None = None, namespace: argparse.Namespace | None = None):
        args = list(sys.argv[1:] if args is None else args)
        takes_value = {s for a in parser._actions if a.option_strings and a.nargs != 0 for s in a.option_strings}
        overrides: list[str] = []
        rest: list[str] = []
        i = 0
        while i < len(args):
            token = args[i]
            if token == "--":
                rest.extend(args[i:])
                break
            if token in takes_value and i + 1 < len(args):
                rest.extend(args[i:i + 2])
                i += 2
                continue
            (overrides if _OVERRIDE.match(token) else rest).append(token)
            i += 1
        ns, extras = original(rest, namespace)
        ns.overrides = list(getattr(ns, "overrides", None) or []) + overrides
        return ns, extras

    parser.parse_known_args = parse_known_args  # type: ignore[method-assign]


def build_config(args: argparse.Namespace) -> Config:
    """Config from --config (or the run's saved config on --resume) + overrides + --data/--format/--max-iterations."""
    out = Path(args.out)
    cfg: Config | None = None
    if getattr(args, "fork", None):
        if args.resume:
            raise FsI2PError("--fork starts a new run from another run's checkpoint; it does not go with --resume")
        if ckpt.find_last_checkpoint(out) is not None:
            raise FsI2PError(f"{out}: already holds a run (checkpoints/last); --fork needs a new run folder")
        if args.config:
            sys.stderr.write(f"[fsi2p train] --fork: using the config stored in {args.fork}; --config ignored\n")
        cfg = ckpt.read_config(fork_source(args.fork))
    elif args.resume:
        last = ckpt.find_last_checkpoint(out)
        if last is not None:
            cfg = ckpt.read_config(last)
            if args.config:
                sys.stderr.write(f"[fsi2p train] --resume: using the config stored in {last}; --config ignored\n")
    extra = list(args.overrides)
    if cfg is None and getattr(args, "init", None):
        if args.config:
            raise FsI2PError("--init takes the config stored in its weights; give overrides, not --config")
        cfg = ckpt.read_config(ckpt.find_weights(args.init))
        extra = [f"train.init_checkpoint={args.init}", *extra]
    if cfg is None:
        cfg = load_config(args.config or "base")
    if args.data is not None:
        extra.append(f"data.root={args.data}")
    if args.format is not None:
        extra.append(f"data.format={args.format}")
    if args.max_iterations is not None:
        if args.max_iterations < 1:
            raise FsI2PError(f"--max-iterations must be >= 1, got {args.max_iterations}")
        extra.append(f"train.max_iterations={args.max_iterations}")
    return apply_overrides(cfg, extra)


def run(args: argparse.Namespace, *, data: DataSource | None = None,
        model_builder: Callable[[Any], nn.Module] | None = None,
        step_callbacks: list[Callable[[int], None]] | None = None) -> int:
    cfg = build_config(args)
    resume = args.resume
    if getattr(args, "fork", None):
        fork_run(args.fork, args.out, cfg, model_builder)
        resume = True
    train(cfg, args.out, resume=resume, data=data, model_builder=model_builder, step_callbacks=step_callbacks)
    return 0


def main(argv: list[str] | None = None, *, data: DataSource | None = None,
         model_builder: Callable[[Any], nn.Module] | None = None,
         step_callbacks: list[Callable[[int], None]] | None = None) -> int:
    """``fsi2p train`` with injectable data/model/step callbacks (tests run stand-ins through the real CLI code)."""
    from fsi2p.cli import run_subcommand

    return run_subcommand("fsi2p train", add_arguments, run, argv, data=data, model_builder=model_builder,
                          step_callbacks=step_callbacks)
