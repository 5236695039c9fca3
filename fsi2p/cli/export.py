"""``fsi2p export``: one self-contained weights file for sharing (:mod:`fsi2p.engine.export`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fsi2p.engine.export import export_weights
from fsi2p.errors import FsI2PError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, nargs="+",
                        help="model.safetensors, checkpoint folder or run folder; several of one model are averaged")
    parser.add_argument("--out", required=True, help="output .safetensors file")
    parser.add_argument("--half", action="store_true", help="store floating-point weights as fp16")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="inference settings stored with the weights (eval.* / model.matching.*), e.g. "
                             "eval.reprojection_error=20 model.matching.num_correspondences=256")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".safetensors":
        raise FsI2PError(f"--out {out}: must end in .safetensors")
    if out.is_dir():
        raise FsI2PError(f"--out {out}: is a folder")
    path = export_weights(args.checkpoint, out, half=args.half, overrides=list(args.overrides))
    size = path.stat().st_size / 2**20
    what = f", the average of {len(args.checkpoint)}" if len(args.checkpoint) > 1 else ""
    print(f"wrote {path} ({size:.1f} MiB{', fp16' if args.half else ''}{what})")
    return 0
