"""``fsi2p localize --scene RUN --image IMG [IMG ...] [--depth D ...]``: camera poses of new images in a recorded
scene (:class:`fsi2p.localize.Localizer`). Writes ``localize.csv`` and ``localize.json`` (one row per image: pose in
the scene's frame when localized, inliers, score, decision, seconds); exit 0 when every image is localized,
3 when some are not (their rows say why; no pose is given for them), 2 on bad input."""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
from pathlib import Path

from fsi2p.api import NOT_REGISTERED, check_depth, check_seed
from fsi2p.cli.output import check_output_folder, json_text, write_outputs
from fsi2p.errors import FsI2PError
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.localize import FRAGMENT_SPLITS, Localizer

OUTPUT_FILES = ("localize.csv", "localize.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", required=True,
                        help="an fsi2p adapt folder (its model and fragments), or a prepared dataset with --checkpoint")
    parser.add_argument("--image", required=True, nargs="+", help="one or more colour images (PNG / JPG)")
    parser.add_argument("--depth", nargs="+", default=None, help="depth PNGs aligned with the images, one per image")
    parser.add_argument("--depth-scale", type=float, default=1000.0, help="depth PNG units per metre (default 1000)")
    parser.add_argument("--intrinsics", default=None, help="3x3 K of the images (default: the scene's camera)")
    parser.add_argument("--checkpoint", default=None, help="the model (default: the scene's model.safetensors)")
    parser.add_argument("--fragments", choices=FRAGMENT_SPLITS, default="train",
                        help="which of the scene's fragments to register against (default: train, the map the "
                             "model was adapted on)")
    parser.add_argument("--pnp", choices=PNP_BACKENDS, default="poselib", help="PnP-RANSAC backend")
    parser.add_argument("--no-refine", dest="refine", action="store_false",
                        help="keep the PnP pose: no refinement of it on --depth (by default, with --depth, the pose "
                             "is refined by ICP of the cloud on the depth when that puts no less of it on the depth)")
    parser.add_argument("--out", default="out/localize", help="output folder (default out/localize)")
    parser.add_argument("--overwrite", action="store_true", help="replace the results in a non-empty --out")
    parser.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC / subsampling seed")


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    fields = [k for k in rows[0] if k != "world_to_camera"] + [f"T{i}{j}" for i in range(3) for j in range(4)]
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        pose = r["world_to_camera"]
        cells = {f"T{i}{j}": (f"{pose[4 * i + j]:.9g}" if pose else "") for i in range(3) for j in range(4)}
        writer.writerow({**{k: v for k, v in r.items() if k != "world_to_camera"}, **cells})
    return buf.getvalue()


def run(args: argparse.Namespace) -> int:
    from fsi2p.data.io import read_depth, read_image, read_intrinsics

    out = Path(os.path.abspath(args.out))
    depths = args.depth or [None] * len(args.image)
    if len(depths) != len(args.image):
        raise FsI2PError(f"--depth: {len(depths)} file(s) for {len(args.image)} image(s); give one per image")
    check_output_folder(out, overwrite=args.overwrite, names=OUTPUT_FILES,
                        inputs=(*args.image, *(d for d in depths if d), args.intrinsics))
    if not (args.depth_scale > 0 and math.isfinite(args.depth_scale)):
        raise FsI2PError(f"--depth-scale must be > 0, got {args.depth_scale}")
    seed = check_seed(args.seed)
    K = read_intrinsics(args.intrinsics) if args.intrinsics else None
    loc = Localizer.from_scene(args.scene, args.checkpoint, fragments=args.fragments, device=args.device)
    rows = []
    for path, dpath in zip(args.image, depths):
        image = read_image(path)
        depth = None
        if dpath is not None:
            depth = check_depth(read_depth(dpath, depth_scale=args.depth_scale), image.shape[:2], name=str(dpath),
                                scale_name="--depth-scale")
        res = loc(image, K, depth, name=str(path), pnp=args.pnp, seed=seed, refine=args.refine)
        rows.append(res.row())
        what = (f"localized against {res.fragment}" if res.registered else f"not localized ({res.reason})")
        print(f"{path}: {what}; {res.num_inliers} inliers, ratio {res.score:.3f}, {res.seconds:.2f} s "
              f"({res.candidates} fragments)")
    payload = {"scene": str(args.scene), "fragments": args.fragments, "pnp": args.pnp, "refine": args.refine,
               "seed": seed,
               "images": rows}
    write_outputs(out, {"localize.json": json_text(payload).encode(), "localize.csv": _csv(rows).encode()})
    found = sum(r["registered"] for r in rows)
    print(f"{found} of {len(rows)} image(s) localized; wrote {', '.join(OUTPUT_FILES)} to {out}")
    if found < len(rows):
        sys.stderr.write(f"{len(rows) - found} image(s) not localized (no pose given for them; exit code 3)\n")
        return NOT_REGISTERED
    return 0
