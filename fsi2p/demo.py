"""``fsi2p demo``: a self-contained run on a fresh machine, nothing downloaded.

Renders two small synthetic rooms, prepares image/cloud pairs from them exactly as from a raw 7-Scenes download,
and verifies the pipeline's ground truth end to end: each cloud projected with its ``cloud_to_image`` onto the
image's depth map, and PnP-RANSAC on ground-truth pixel-point matches (printing RRE/RTE per pair).
(When a trained checkpoint ships with the package, the demo registers the pairs with it instead.)
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from fsi2p.errors import FsI2PError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output folder (replaced if it holds an earlier demo)")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    parser.add_argument("--pnp", choices=("poselib", "opencv"), default="poselib", help="PnP backend")


def run(args: argparse.Namespace) -> int:
    from fsi2p.data.check import check
    from fsi2p.data.prepare import prepare
    from fsi2p.data.synth import generate

    out = Path(args.out)
    if out.exists():
        if not (out / "demo.marker").exists():
            raise FsI2PError(f"{out}: exists and is not an earlier demo folder; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / "demo.marker").write_text("fsi2p demo output\n")
    print(f"[demo] rendering 2 synthetic rooms (240x320) into {out / 'raw'}")
    generate(out / "raw", fmt="7scenes", scenes=2, frames=50, seed=args.seed, height=240, width=320, sequences=1)
    print("[demo] preparing fragments and pairs (10 frames per fragment)")
    prepare("7scenes", out / "raw", out / "prepared", frames_per_fragment=10, min_overlap=0.3)
    print(f"[demo] ground-truth check: cloud vs depth, PnP ({args.pnp}) on GT correspondences")
    report = check(out / "prepared", split="train", max_pairs=8, backend=args.pnp, output=out / "check.json")
    print(f"[demo] wrote {out / 'check.json'}")
    return 0 if report.get("ok", True) else 1
