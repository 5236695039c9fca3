"""The ``fsi2p`` command line: the only place that parses arguments; it calls the engine, data or API modules.

Every sub-command lives in its own module here (``fsi2p/cli/<command>.py``) exposing ``add_arguments(parser)`` and
``run(args) -> int``. User errors
(:class:`fsi2p.errors.FsI2PError`, bad arguments) print one line ``error: ...`` and exit with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any, Callable

from fsi2p.errors import FsI2PError

# name -> (module, help). Modules are imported lazily so `fsi2p --help` stays fast.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("fsi2p.cli.synth", "render procedural indoor RGB-D scenes in a raw dataset layout"),
    "prepare": ("fsi2p.cli.prepare", "build 2D3D-MATR-style pairs from raw 7-Scenes / RGB-D V2 / synth frames"),
    "check": ("fsi2p.cli.check", "verify prepared pairs: cloud projected with the GT pose vs depth, GT-PnP"),
    "train": ("fsi2p.cli.train", "train a model (single process, or under torchrun for DDP)"),
    "adapt": ("fsi2p.cli.adapt", "fine-tune a model on your own RGB-D recording within a time budget"),
    "eval": ("fsi2p.cli.eval", "evaluate a checkpoint with the 2D3D-MATR protocol"),
    "register": ("fsi2p.cli.register", "register your own image + intrinsics + point cloud"),
    "localize": ("fsi2p.cli.localize", "camera poses of new images in a scene adapted with fsi2p adapt"),
    "demo": ("fsi2p.cli.demo", "register synthetic (or your raw) pairs with the shipped model, no download needed"),
    "export": ("fsi2p.cli.export", "slim a checkpoint to one weights file (optionally fp16) for sharing"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as a single ``error: ...`` line with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"error: {self.prog}: {message}\n")
        raise SystemExit(2)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser; with ``only`` set, import just that sub-command's module."""
    from fsi2p import __version__

    parser = _Parser(prog="fsi2p", description="FS-I2P image-to-point-cloud registration")
    parser.add_argument("--version", action="version", version=f"fsi2p {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            try:
                mod = importlib.import_module(module)
            except ModuleNotFoundError as exc:
                if exc.name and exc.name.startswith("fsi2p"):
                    p.set_defaults(_unavailable=f"'{name}' is not available in this build")
                    continue
                raise
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if getattr(args, "_unavailable", None):
            raise FsI2PError(args._unavailable)
        return int(args._run(args) or 0)
    except FsI2PError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130


def run_subcommand(prog: str, add_arguments: Callable[[argparse.ArgumentParser], None],
                   run: Callable[..., int], argv: list[str] | None = None, **run_kwargs: Any) -> int:
    """One sub-command outside ``fsi2p`` (``python -m fsi2p.train``, tests injecting stand-ins via ``run_kwargs``),
    with the same one-line error reporting as :func:`main`."""
    parser = _Parser(prog=prog)
    add_arguments(parser)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return int(run(args, **run_kwargs) or 0)
    except FsI2PError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
