"""``fsi2p register``: your own image + intrinsics + point cloud (:class:`fsi2p.api.Registrator`)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from fsi2p.api import (
    MIN_POINTS,
    NOT_REGISTERED,
    OUTPUT_FILES,
    Registrator,
    check_depth,
    check_seed,
    default_checkpoint,
)
from fsi2p.cli.output import check_output_folder, json_text, png_bytes, write_outputs
from fsi2p.errors import FsI2PError
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.viz import figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--image", required=True, help="colour or grey image (PNG / JPG)")
    parser.add_argument("--cloud", required=True, help="point cloud in metres: .ply, .pcd, .npy, .xyz, .txt, .csv")
    parser.add_argument("--intrinsics", required=True,
                        help="3x3 K of the image: text (9 numbers) or JSON with fx, fy, cx, cy (or K)")
    parser.add_argument("--depth", default=None, help="optional depth PNG aligned with the image (16-bit)")
    parser.add_argument("--depth-scale", type=float, default=1000.0,
                        help="depth PNG units per metre (default 1000: millimetres)")
    parser.add_argument("--checkpoint", default=None,
                        help="model.safetensors, checkpoint folder or run folder (default: the shipped real-desk "
                             "model, fsi2p/assets/tum-desk.safetensors)")
    parser.add_argument("--pnp", choices=PNP_BACKENDS, default="poselib", help="PnP-RANSAC backend")
    parser.add_argument("--no-refine", dest="refine", action="store_false",
                        help="keep the PnP pose: no refinement of it on --depth (by default, with --depth, the pose "
                             "is refined by ICP of the cloud on the depth when that puts no less of it on the depth)")
    parser.add_argument("--gt-pose", default=None, help="4x4 cloud -> camera ground truth: also print RRE / RTE")
    parser.add_argument("--out", default="out/register", help="output folder (default out/register)")
    parser.add_argument("--overwrite", action="store_true", help="replace the results in a non-empty --out")
    parser.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC / subsampling seed")


def _read_inputs(args: argparse.Namespace) -> tuple:
    """(image, K, cloud, depth or None, ground truth or None) from the files, each checked (one-line errors)."""
    from fsi2p.data.clouds import read_cloud
    from fsi2p.data.io import read_depth, read_image, read_intrinsics, read_pose

    image = read_image(args.image)
    K = read_intrinsics(args.intrinsics)
    cloud = read_cloud(args.cloud)
    if len(cloud) < MIN_POINTS:  # the API says the same without the file name
        raise FsI2PError(f"{args.cloud}: {len(cloud)} points; registration needs at least {MIN_POINTS}")
    depth = None
    if args.depth is not None:
        depth = read_depth(args.depth, depth_scale=args.depth_scale)
        depth = check_depth(depth, image.shape[:2], name=str(args.depth), scale_name="--depth-scale")
    T_gt = read_pose(args.gt_pose) if args.gt_pose is not None else None
    return image, K, cloud, depth, T_gt


def _report(result, reg: Registrator, T_gt) -> tuple[list[str], dict | None]:
    """The printed lines and, with a ground truth and a pose, its errors."""
    from fsi2p.geometry import metrics as M

    n = len(result.inliers)
    lines = []
    if result.registered:
        lines += ["pose (cloud -> camera, p_cam = R p + t):"]
        lines += ["  " + " ".join(f"{x: .6f}" for x in row) for row in result.transform]
    if result.refined:
        lines.append("refined on the depth (the PnP pose is in result.json, pnp_transform)")
    lines.append(f"inliers: {result.num_inliers} / {n} correspondences, inlier ratio {result.score:.3f}, "
                 f"mean inlier match score {result.match_score:.3f}")
    t = result.timings
    refine = f"refine {t['refine']:.3f} s, " if "refine" in t else ""
    lines.append(f"timings: preprocess {t['preprocess']:.3f} s, model {t['model']:.3f} s, pnp {t['pnp']:.3f} s, "
                 f"{refine}total {t['total']:.3f} s ({reg.device})")
    if T_gt is None or not result.success:
        return lines, None
    rre = M.relative_rotation_error(result.transform[:3, :3], T_gt[:3, :3])
    rte = M.relative_translation_error(result.transform[:3, 3], T_gt[:3, 3])
    what = "" if result.registered else " (the rejected estimate)"
    lines.append(f"vs --gt-pose{what}: RRE {rre:.3f} deg, RTE {rte:.4f} m")
    return lines, {"transform": T_gt.tolist(), "rre_deg": rre, "rte_m": rte}


def run(args: argparse.Namespace) -> int:
    out = Path(os.path.abspath(args.out))
    check_output_folder(out, overwrite=args.overwrite, names=OUTPUT_FILES,
                        inputs=(args.image, args.cloud, args.intrinsics, args.depth, args.gt_pose))
    if not (args.depth_scale > 0 and math.isfinite(args.depth_scale)):
        raise FsI2PError(f"--depth-scale must be > 0, got {args.depth_scale}")
    seed = check_seed(args.seed)
    checkpoint = args.checkpoint if args.checkpoint is not None else default_checkpoint("register")
    image, K, cloud, depth, T_gt = _read_inputs(args)

    reg = Registrator.from_checkpoint(checkpoint, device=args.device)
    result = reg(image, cloud, K, depth, pnp=args.pnp, seed=seed, refine=args.refine)
    payload = result.to_dict()
    payload.update(inputs={"image": str(args.image), "cloud": str(args.cloud), "intrinsics": str(args.intrinsics),
                           "depth": args.depth, "depth_scale": args.depth_scale, "gt_pose": args.gt_pose},
                   K=K.tolist(), checkpoint=str(checkpoint), config=reg.cfg.name, device=str(reg.device),
                   pnp=args.pnp, seed=seed, refine=args.refine)
    lines, gt = _report(result, reg, T_gt)
    if gt is not None:
        payload["gt"] = gt
    figs = figures(image, cloud, K, result, T_gt)
    files = {"result.json": json_text(payload).encode(), "matches.png": png_bytes(figs["matches.png"])}
    if result.registered:  # a pose only when it can be trusted: never one presented as a result that is not
        files["pose.txt"] = ("\n".join(" ".join(f"{x:.9g}" for x in row) for row in result.transform) + "\n").encode()
        files["overlay.png"] = png_bytes(figs["overlay.png"])
    write_outputs(out, files, stale=OUTPUT_FILES)
    print("\n".join(lines))
    print(f"wrote {', '.join(sorted(files))} to {out}")
    if not result.registered:
        sys.stderr.write(f"not registered: {result.reason} (no pose.txt written; exit code 3)\n")
        return NOT_REGISTERED
    return 0
