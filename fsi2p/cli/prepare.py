"""``fsi2p prepare``: raw downloads -> 2D3D-MATR pairs (:mod:`fsi2p.data.prepare`)."""

from __future__ import annotations

import argparse

from fsi2p.data.prepare import FORMATS, prepare
from fsi2p.data.raw import parse_scene_filter
from fsi2p.reference import DEPTH_LIMIT, MATCH_RADIUS_3D


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", required=True, choices=FORMATS, help="raw dataset layout")
    parser.add_argument("--raw", required=True, help="raw download (7-Scenes: a scene folder or a folder of scenes; "
                                                     "RGB-D V2: the folder holding imgs/ and pc/; TUM: a recording "
                                                     "folder or a folder of recordings)")
    parser.add_argument("--out", required=True, help="output folder (gets data/, metadata/, prepare.json)")
    parser.add_argument("--frames-per-fragment", type=int, default=25, help="depth frames fused per fragment")
    parser.add_argument("--min-overlap", type=float, default=None,
                        help="keep pairs with at least this overlap (default 0.5 for 7scenes, 0.3 for rgbdv2)")
    parser.add_argument("--voxel-size", type=float, default=0.025, help="fragment voxel size in metres")
    parser.add_argument("--depth-scale", type=float, default=None,
                        help="raw depth units per metre (default 1000, TUM 5000)")
    parser.add_argument("--max-depth", type=float, default=DEPTH_LIMIT, help="ignore depth beyond this (metres)")
    parser.add_argument("--reference", choices=("middle", "first"), default="middle",
                        help="which frame of a fragment gives its coordinate frame and its image")
    parser.add_argument("--overlap-radius", type=float, default=MATCH_RADIUS_3D, help="overlap distance (metres)")
    parser.add_argument("--overlap-stride", type=int, default=4, help="pixel grid step for the overlap")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    parser.add_argument("--splits", default=None,
                        help="rgbdv2: scene numbers per split, e.g. 'train=1-8;val=9,10;test=11-14'; tum: the held-out "
                             "fractions of each recording, contiguous at its end (default 'val=0.15;test=0.15')")
    parser.add_argument("--workers", type=int, default=1, help="processes for fusion and overlaps")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace what --out holds when it is not an earlier preparation of this --raw")


def run(args: argparse.Namespace) -> int:
    prepare(args.format, args.raw, args.out, frames_per_fragment=args.frames_per_fragment,
            min_overlap=args.min_overlap, voxel_size=args.voxel_size, depth_scale=args.depth_scale,
            max_depth=args.max_depth, reference=args.reference, overlap_radius=args.overlap_radius,
            overlap_stride=args.overlap_stride, scenes=parse_scene_filter(args.scenes), splits=args.splits,
            workers=args.workers, overwrite=args.overwrite)
    return 0
