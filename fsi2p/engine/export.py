"""``fsi2p export``: one self-contained weights file from a checkpoint or run folder, for sharing.

The output is ``model.safetensors`` alone (weights + the config JSON in its metadata, neighbour limits included),
without optimizer/scheduler/RNG state. ``--half`` stores floating-point tensors as fp16 (half the size); they are
cast back to the model's dtype on load, so ``fsi2p eval`` / ``register`` take the file as it is. This is how
``fsi2p/assets/demo.safetensors`` was made.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from fsi2p.errors import FsI2PError


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, half: bool = False) -> Path:
    """Write ``src``'s weights and config to ``dst`` (floating tensors as fp16 when ``half``); returns ``dst``."""
    from fsi2p.engine import checkpoint as ckpt
    from fsi2p.engine.checkpoint import find_weights

    weights = find_weights(src)
    state, cfg = ckpt.load_weights(weights)
    if half:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    meta = {"exported_from": str(weights), "dtype": "float16" if half else "as trained"}
    return ckpt.save_weights(dst, state, cfg, extra=meta)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="model.safetensors, checkpoint folder or run folder")
    parser.add_argument("--out", required=True, help="output .safetensors file")
    parser.add_argument("--half", action="store_true", help="store floating-point weights as fp16")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".safetensors":
        raise FsI2PError(f"--out {out}: must end in .safetensors")
    if out.is_dir():
        raise FsI2PError(f"--out {out}: is a folder")
    path = export_weights(args.checkpoint, out, half=args.half)
    size = path.stat().st_size / 2**20
    print(f"wrote {path} ({size:.1f} MiB{', fp16' if args.half else ''})")
    return 0
