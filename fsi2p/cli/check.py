"""``fsi2p check``: the ground-truth self-check of a prepared dataset (:mod:`fsi2p.data.check`)."""

from __future__ import annotations

import argparse

from fsi2p.data.check import check
from fsi2p.errors import FsI2PError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fsi2p.geometry.pnp import PNP_BACKENDS

    parser.add_argument("--data", required=True, help="prepared dataset (holds data/ and metadata/)")
    parser.add_argument("--split", default="test", help="metadata split to check (train, val, test, ...)")
    parser.add_argument("--max-pairs", type=int, default=None, help="check at most this many (evenly spaced) pairs")
    parser.add_argument("--no-pnp", action="store_true", help="skip PnP on ground-truth correspondences")
    parser.add_argument("--pnp-backend", choices=PNP_BACKENDS, default="poselib",
                        help="poselib (default) refines non-linearly; opencv is the paper's evaluation, whose "
                             "EPnP refit degrades on near-planar views")
    parser.add_argument("--tolerance", type=float, default=0.1,
                        help="a pair whose median |dz| exceeds this (metres) counts as suspect")
    parser.add_argument("--stride", type=int, default=2, help="pixel step for ground-truth correspondences")
    parser.add_argument("--output", default=None, help="report path (default DATA/check.json)")


def run(args: argparse.Namespace) -> int:
    if args.stride < 1:
        raise FsI2PError(f"--stride must be >= 1, got {args.stride}")
    check(args.data, split=args.split, max_pairs=args.max_pairs, pnp=not args.no_pnp, backend=args.pnp_backend,
          tolerance=args.tolerance, stride=args.stride, output=args.output)
    return 0
