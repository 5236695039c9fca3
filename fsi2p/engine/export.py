"""``fsi2p export``: one self-contained weights file from a checkpoint or run folder, for sharing.

The output is ``model.safetensors`` alone (weights + the config JSON in its metadata, neighbour limits included),
without optimizer/scheduler/RNG state. ``--half`` stores floating-point tensors as fp16 (half the size); they are
cast back to the model's dtype on load, so ``fsi2p eval`` / ``register`` take the file as it is. This is how
``fsi2p/assets/demo.safetensors`` was made. Paths of the training machine are not kept (``data.root`` and
``train.init_checkpoint`` become null; the source is recorded by its last three path parts), and ``eval.*`` /
``model.matching.*`` overrides (for example a RANSAC threshold or a number of patch correspondences chosen on the
validation split) become the file's inference settings.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from fsi2p.errors import FsI2PError


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, half: bool = False,
                   overrides: list[str] | tuple[str, ...] = ()) -> Path:
    """Write ``src``'s weights and config to ``dst`` (floating tensors as fp16 when ``half``; ``eval.*`` /
    ``model.matching.*`` overrides applied); returns ``dst``."""
    from fsi2p.config import INFERENCE_PREFIXES, apply_overrides
    from fsi2p.engine import checkpoint as ckpt
    from fsi2p.engine.checkpoint import find_weights

    bad = [o for o in overrides if not o.startswith(INFERENCE_PREFIXES)]
    if bad:
        raise FsI2PError(f"export takes eval.* and model.matching.* overrides only, got {', '.join(bad)}")
    weights = find_weights(src)
    state, cfg = ckpt.load_weights(weights)
    cfg = apply_overrides(cfg, ["data.root=null", "train.init_checkpoint=null", *overrides])
    if half:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    meta = {"exported_from": "/".join(Path(weights).resolve().parts[-3:]),
            "dtype": "float16" if half else "as trained"}
    return ckpt.save_weights(dst, state, cfg, extra=meta)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="model.safetensors, checkpoint folder or run folder")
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
    print(f"wrote {path} ({size:.1f} MiB{', fp16' if args.half else ''})")
    return 0
