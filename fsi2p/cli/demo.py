"""``fsi2p demo``: render (or read) frames, prepare pairs, register them with the shipped model (:mod:`fsi2p.demo`)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from fsi2p import demo
from fsi2p.cli.output import json_text, png_bytes, write_outputs
from fsi2p.demo import (
    DEMO_FRAMES,
    DEMO_ROOMS,
    FRAMES_PER_FRAGMENT,
    PROTOCOLS,
    SPLITS,
    card_demo,
    fmt,
    register_pairs,
    render_seen_rooms_test,
    splits_with_pairs,
    summary,
    table,
)
from fsi2p.errors import FsI2PError
from fsi2p.viz import figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fsi2p.geometry.pnp import PNP_BACKENDS

    parser.add_argument("--out", default="out/demo", help="output folder (replaced if it holds an earlier demo)")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scene seed (also the RANSAC seed)")
    parser.add_argument("--pnp", choices=PNP_BACKENDS, default="poselib", help="PnP backend")
    parser.add_argument("--checkpoint", default=None, help="model to register with (default: the shipped one)")
    parser.add_argument("--data", default=None,
                        help="raw 7-Scenes-style folder (e.g. ../shared/data/sun3d-office) instead of synthetic rooms")
    parser.add_argument("--pairs", type=int, default=8, help="pairs to register (default 8)")
    parser.add_argument("--split", choices=("all",) + tuple(SPLITS), default="all",
                        help="register pairs of this split only (default: spread over all; with --data, pass "
                             "test when the model was trained on that folder's other splits)")
    parser.add_argument("--check", action="store_true", help="only check the ground truth (no model)")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, auto")
    parser.add_argument("--protocol", choices=tuple(PROTOCOLS), default=None,
                        help="which synthetic frames to register (default: the shipped model's card)")


def _out_folder(out: Path) -> None:
    if out.exists():
        if not (out / "demo.marker").exists():
            raise FsI2PError(f"{out}: exists and is not an earlier demo folder; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / "demo.marker").write_text("fsi2p demo output\n")


def _prepare(args: argparse.Namespace, out: Path) -> Path:
    """Raw frames (rendered, or ``--data``) -> prepared pairs in OUT/prepared."""
    from fsi2p.data.prepare import prepare
    from fsi2p.data.synth import generate

    raw = out / "raw"
    options = {"frames_per_fragment": FRAMES_PER_FRAGMENT, "min_overlap": 0.3}
    if args.data is not None:
        raw = Path(args.data)
        if not raw.is_dir():
            raise FsI2PError(f"--data {raw}: not a folder")
    elif args.protocol == "seen-rooms":
        rooms = ", ".join(f"synth_{i:02d}" for i in range(args.rooms))
        print(f"[demo] protocol: {PROTOCOLS['seen-rooms'].format(rooms=rooms)}; rendering them into {raw}")
        render_seen_rooms_test(raw, rooms=args.rooms)
        options = dict(demo.SEEN_ROOMS_PREPARE)
    else:
        print(f"[demo] protocol: {PROTOCOLS['unseen-rooms']}; rendering them (240x320, seed {args.seed}) into {raw}")
        generate(raw, fmt="7scenes", scenes=DEMO_ROOMS, frames=DEMO_FRAMES, seed=args.seed, height=240, width=320,
                 sequences=1, progress=False)
    print(f"[demo] preparing fragments and pairs from {raw} ({options['frames_per_fragment']} frames per fragment)")
    prepare("7scenes", raw, out / "prepared", **options)
    return out / "prepared"


def run(args: argparse.Namespace) -> int:
    from fsi2p.api import DEMO_CHECKPOINT
    from fsi2p.viz import draw_overlay, panel

    if args.pairs < 1:
        raise FsI2PError(f"--pairs must be >= 1, got {args.pairs}")
    have_model = args.checkpoint is not None or DEMO_CHECKPOINT.is_file()
    if args.checkpoint is not None and not Path(args.checkpoint).exists():
        raise FsI2PError(f"--checkpoint {args.checkpoint}: no such file or folder")
    protocol, args.rooms = card_demo(args.checkpoint)
    if args.protocol is None:
        args.protocol = protocol
    out = Path(args.out)
    _out_folder(out)
    prepared = _prepare(args, out)
    if args.check or not have_model:
        return _check_only(args, out, prepared, have_model)

    rows, reg, best = register_pairs(prepared, args.checkpoint, args.pairs, args.pnp, args.seed, args.device,
                                     args.split)
    print(f"[demo] registered {len(rows)} pair(s) with {reg.source} ({reg.cfg.name}), PnP {args.pnp}:")
    print(table(rows))
    s = summary(rows)
    print(f"[demo] registration recall {s['registered']}/{s['pairs']} (RMSE < 0.1 m); median over registered "
          f"pairs: RRE {fmt(s['median_rre_deg_registered'], 2)} deg, RTE {fmt(s['median_rte_m_registered'], 3)} m; "
          f"{s['median_seconds']:.2f} s per pair")
    print(f"[demo] the registration decision accepted {s['accepted']} of {s['pairs']} pair(s) "
          f"({s['accepted_right']} of them right); a pose it does not accept is not written by fsi2p register")
    files = {"demo.json": json_text({"checkpoint": reg.source, "config": reg.cfg.name, "pnp": args.pnp,
                                     "data": args.data or "synthetic", "split": args.split, "seed": args.seed,
                                     "protocol": None if args.data else args.protocol, "summary": s,
                                     "pairs": rows}).encode()}
    if best is not None:
        pair, res = best["pair"], best["result"]
        figs = figures(pair.image, pair.cloud, pair.K, res, pair.transform)
        gt_view = draw_overlay(pair.image, pair.cloud, pair.transform, pair.K, label="GT pose")
        figs["demo.png"] = panel([figs["matches.png"], figs["overlay.png"], gt_view])
        files.update({name: png_bytes(rgb) for name, rgb in figs.items()})
        print(f"[demo] figures of the most confident pair ({best['row']['image']}, score {res.score:.2f}): "
              f"matches.png (green: < 60 px from the ground-truth projection), overlay.png (cloud at the estimate); "
              f"demo.png: both beside the cloud at the ground-truth pose")
    write_outputs(out, files)  # all at once, as `fsi2p register` writes its outputs
    print(f"[demo] wrote {', '.join(sorted(files))} to {out}")
    return 0


def _check_only(args: argparse.Namespace, out: Path, prepared: Path, have_model: bool) -> int:
    from fsi2p.data.check import check

    if not have_model:
        print("[demo] no checkpoint in this install: checking the ground truth only")
    split = splits_with_pairs(prepared, args.split)
    if not split:
        where = "" if args.split == "all" else f" in split {args.split!r}"
        raise FsI2PError(f"{prepared}: no image/cloud pairs{where}")
    print(f"[demo] ground-truth check: cloud vs depth, PnP ({args.pnp}) on GT correspondences")
    report = check(prepared, split=split[0], max_pairs=args.pairs, backend=args.pnp, output=out / "check.json")
    print(f"[demo] wrote {out / 'check.json'}")
    return 0 if report.get("ok", True) else 1
