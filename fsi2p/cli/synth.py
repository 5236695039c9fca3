"""``fsi2p synth``: procedural indoor RGB-D scenes in a raw dataset layout (:mod:`fsi2p.data.synth`)."""

from __future__ import annotations

import argparse
from typing import Any

from fsi2p.data.synth import TRAJECTORIES, generate, generate_benchmark, preset_spec
from fsi2p.errors import FsI2PError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    parser.add_argument("--format", default=None, help="raw layout: 7scenes (default) or rgbdv2")
    parser.add_argument("--scenes", type=int, default=None, help="number of rooms (default 2)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per scene (7scenes: split over --sequences sequences; default 100)")
    parser.add_argument("--sequences", type=int, default=None, help="7scenes: sequences per scene (default 2)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    parser.add_argument("--height", type=int, default=None, help="image height (default 480)")
    parser.add_argument("--width", type=int, default=None, help="image width (default 640)")
    parser.add_argument("--no-noise", action="store_true", help="ideal sensor: exact depth, no colour noise")
    parser.add_argument("--trajectories", default=None, choices=TRAJECTORIES,
                        help="walk (default: free walks through each room) or focus (every sequence of a room in one "
                             "viewing region, looking at one part of it)")
    parser.add_argument("--workers", type=int, default=1, help="render processes (default 1)")
    parser.add_argument("--preset", default=None,
                        help="a fixed synthetic benchmark (fixes all else): 'benchmark' (unseen test rooms), "
                             "'seen-rooms' (held-out sequences of the training rooms, the 7-Scenes protocol) or "
                             "'hard-room' (three large plain rooms seen from 3-4 m, each the last 30 %% of one walk "
                             "held out)")
    parser.add_argument("--extra-train-sequences", type=int, default=0,
                        help="with --preset seen-rooms: that many more training sequences per room (numbered 6, 7, "
                             "...); the preset's validation and test sequences stay byte-identical (default 0)")
    parser.add_argument("--extra-train-rooms", type=int, default=0,
                        help="with --preset benchmark: that many more training rooms (synth_60, ...); the preset's "
                             "rooms, its validation and test rooms included, stay byte-identical (default 0)")


def run(args: argparse.Namespace) -> int:
    fixed = ("format", "scenes", "frames", "sequences", "seed", "height", "width", "trajectories")
    if args.preset is not None:
        preset_spec(args.preset)
        given = [f"--{k}" for k in fixed if getattr(args, k) is not None] + (["--no-noise"] if args.no_noise else [])
        if given:
            raise FsI2PError(f"--preset {args.preset} fixes {', '.join(given)}; leave them out")
        desc = generate_benchmark(args.out, workers=args.workers, preset=args.preset,
                                  extra_train_sequences=args.extra_train_sequences,
                                  extra_train_rooms=args.extra_train_rooms)
    else:
        if args.extra_train_sequences:
            raise FsI2PError("--extra-train-sequences needs --preset seen-rooms")
        if args.extra_train_rooms:
            raise FsI2PError("--extra-train-rooms needs --preset benchmark")
        def val(name: str, default: Any) -> Any:
            v = getattr(args, name)
            return default if v is None else v

        desc = generate(args.out, fmt=val("format", "7scenes"), scenes=val("scenes", 2), frames=val("frames", 100),
                        seed=val("seed", 0), height=val("height", 480), width=val("width", 640),
                        sequences=val("sequences", 2), noise=not args.no_noise, workers=args.workers,
                        trajectories=val("trajectories", "walk"))
    n = desc["scenes"] * desc["frames_per_scene"]
    print(f"wrote {desc['scenes']} scenes, {n} frames at {desc['width']}x{desc['height']} ({desc['format']}) to "
          f"{args.out} in {desc['seconds']:.1f} s")
    return 0
