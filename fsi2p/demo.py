"""``fsi2p demo``: a self-contained run on a fresh machine, nothing downloaded.

Renders synthetic frames that match the protocol the shipped checkpoint was trained for, prepares image/cloud pairs
from them exactly as from a raw 7-Scenes download, and registers each pair with the shipped checkpoint
(``fsi2p/assets/demo.safetensors``; how it was trained, on what and its test metrics: ``fsi2p/assets/demo.json``,
whose ``protocol`` picks the frames):

- ``seen-rooms`` (the 7-Scenes protocol): the test sequence (5) of the first rooms (the card's ``demo_rooms``) of the
  seen-rooms benchmark (``fsi2p synth --preset seen-rooms``): rooms the model was trained in, views it never saw. The
  pairs are exactly that benchmark's test pairs of those rooms.
- ``unseen-rooms`` (RGB-D V2-like): two rooms no model was trained in (seed ``--seed``).

``--protocol`` overrides the card. Prints RRE / RTE / RMSE per pair, writes ``demo.json`` and, for the
pair the model is most confident about (its own inlier ratio, not the ground truth), ``matches.png`` (green: within
60 px of the ground-truth projection), ``overlay.png`` (the cloud projected with the estimate) and ``demo.png``
(both, beside the cloud projected with the ground-truth pose).

``--data RAW`` runs the same on a raw 7-Scenes-style folder instead (for example ``../shared/data/sun3d-office``:
real Kinect frames). ``--check`` (and any install without a checkpoint) only verifies the pipeline's ground truth:
clouds against depth, PnP-RANSAC on ground-truth matches.
"""

from __future__ import annotations

import argparse
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.errors import FsI2PError

DEMO_ROOMS = 2
DEMO_FRAMES = 50  # per room, one sequence (unseen-rooms protocol)
FRAMES_PER_FRAGMENT = 10  # unseen rooms; the seen-rooms protocol uses the benchmark's own preparation
SPLITS = ("train", "val", "test")
PROTOCOLS = {
    "seen-rooms": "seen rooms, unseen sequences (7-Scenes protocol): test sequence 5 of seen-rooms benchmark "
                  "room(s) {rooms}, views the model never saw of rooms it was trained in",
    "unseen-rooms": "unseen rooms (RGB-D V2-like): two rooms no model was trained in",
}
SEEN_ROOMS_PREPARE = {"frames_per_fragment": 25, "min_overlap": 0.3}  # as docs/results.md prepares the benchmark


def card_demo(checkpoint: str | None) -> tuple[str, int]:
    """(protocol, seen rooms to render) of the shipped model's card; another checkpoint or an old card:
    (``unseen-rooms``, 2)."""
    from fsi2p.api import DEMO_CHECKPOINT

    card = DEMO_CHECKPOINT.with_suffix(".json")
    if checkpoint is not None or not card.is_file():
        return "unseen-rooms", DEMO_ROOMS
    import json

    data = json.loads(card.read_text())
    return str(data.get("protocol", "unseen-rooms")), int(data.get("demo_rooms", DEMO_ROOMS))


def render_seen_rooms_test(raw: Path, rooms: int = DEMO_ROOMS) -> None:
    """Test sequence of the first ``rooms`` rooms of the seen-rooms preset, byte-identical to the preset's."""
    from fsi2p.data.synth import SEEN_ROOMS as P
    from fsi2p.data.synth import generate

    (test_sequence,) = P["test_sequences"]
    generate(raw, fmt=P["format"], scenes=rooms, frames=P["frames_per_sequence"], seed=P["seed"],
             height=P["height"], width=P["width"], sequences=1, first_sequence=test_sequence, noise=P["noise"],
             trajectories=P["trajectories"], progress=False)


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
        options = dict(SEEN_ROOMS_PREPARE)
    else:
        print(f"[demo] protocol: {PROTOCOLS['unseen-rooms']}; rendering them (240x320, seed {args.seed}) into {raw}")
        generate(raw, fmt="7scenes", scenes=DEMO_ROOMS, frames=DEMO_FRAMES, seed=args.seed, height=240, width=320,
                 sequences=1, progress=False)
    print(f"[demo] preparing fragments and pairs from {raw} ({options['frames_per_fragment']} frames per fragment)")
    prepare("7scenes", raw, out / "prepared", **options)
    return out / "prepared"


def _splits_with_pairs(prepared: Path, split: str = "all") -> list[str]:
    """The prepared splits that hold pairs, restricted to ``split`` unless it is ``all``."""
    wanted = SPLITS if split == "all" else (split,)
    return [s for s in wanted if (prepared / "metadata" / f"{s}.pkl").is_file()]


def _pick(n_total: int, n: int) -> list[int]:
    """n indices spread evenly over [0, n_total) (deterministic)."""
    if n >= n_total:
        return list(range(n_total))
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, n)})


def register_pairs(prepared: Path, checkpoint: str | None, n_pairs: int, pnp: str, seed: int, device: str,
                   split: str = "all") -> tuple[list[dict[str, Any]], Any, dict[str, Any] | None]:
    """Register up to ``n_pairs`` prepared pairs (spread over the splits, or of ``split`` only) with the checkpoint.

    Returns (rows, registrator, best) where best holds the inputs and result of the most confident pair."""
    from fsi2p.api import Registrator
    from fsi2p.data.dataset import PairDataset
    from fsi2p.geometry import metrics as M

    reg = Registrator.from_checkpoint(checkpoint, device=device, warn=False)
    datasets = [PairDataset(prepared, s) for s in _splits_with_pairs(prepared, split)]
    items = [(ds, i) for ds in datasets for i in range(len(ds))]
    if not items:
        where = "" if split == "all" else f" in split {split!r}"
        raise FsI2PError(f"{prepared}: no image/cloud pairs to register{where}")
    rows, best = [], None
    for k in _pick(len(items), n_pairs):
        ds, i = items[k]
        pair = ds[i]
        res = reg(pair.image, pair.cloud, pair.K, pair.depth, pnp=pnp, seed=seed)
        T_gt = pair.transform
        row: dict[str, Any] = {"split": ds.split, "scene": pair.scene, "image": pair.meta["files"]["image_file"],
                               "cloud": pair.meta["files"]["cloud_file"], "overlap": pair.overlap,
                               "correspondences": len(res.inliers), "inliers": int(res.num_inliers),
                               "score": res.score, "success": res.success, "seconds": res.timings["total"]}
        if res.success:
            rmse = M.registration_rmse(res.transform, T_gt, pair.cloud)
            row.update(rre_deg=M.relative_rotation_error(res.transform[:3, :3], T_gt[:3, :3]),
                       rte_m=M.relative_translation_error(res.transform[:3, 3], T_gt[:3, 3]), rmse_m=rmse,
                       registered=bool(rmse < M.RR_THRESHOLD))
        else:
            row.update(rre_deg=math.nan, rte_m=math.nan, rmse_m=math.nan, registered=False)
        rows.append(row)
        if best is None or res.score > best["result"].score:
            best = {"pair": pair, "result": res, "row": row}
    return rows, reg, best


def _fmt(x: float, digits: int) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


def table(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'pair (scene/sequence/image -> cloud)':<52} {'overlap':>7} {'corr':>5} {'inl':>4} {'RRE deg':>8} "
             f"{'RTE m':>7} {'RMSE m':>7}  ok"]
    for r in rows:
        img = Path(r["image"])
        name = f"{img.parent.parent.name}/{img.parent.name}/{img.name.split('.')[0]} -> {Path(r['cloud']).stem}"
        lines.append(f"{name[:52]:<52} {r['overlap']:>7.2f} {r['correspondences']:>5} {r['inliers']:>4} "
                     f"{_fmt(r['rre_deg'], 2):>8} {_fmt(r['rte_m'], 3):>7} {_fmt(r['rmse_m'], 3):>7}  "
                     f"{'yes' if r['registered'] else 'no'}")
    return "\n".join(lines)


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["registered"]]
    return {"pairs": len(rows), "registered": len(ok),
            "registration_recall": len(ok) / len(rows) if rows else 0.0,
            "median_rre_deg_registered": float(np.median([r["rre_deg"] for r in ok])) if ok else math.nan,
            "median_rte_m_registered": float(np.median([r["rte_m"] for r in ok])) if ok else math.nan,
            "median_seconds": float(np.median([r["seconds"] for r in rows])) if rows else math.nan}


def run(args: argparse.Namespace) -> int:
    from fsi2p.api import DEMO_CHECKPOINT, _png, figures, json_text, write_outputs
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
          f"pairs: RRE {_fmt(s['median_rre_deg_registered'], 2)} deg, RTE {_fmt(s['median_rte_m_registered'], 3)} m; "
          f"{s['median_seconds']:.2f} s per pair")
    files = {"demo.json": json_text({"checkpoint": reg.source, "config": reg.cfg.name, "pnp": args.pnp,
                                     "data": args.data or "synthetic", "split": args.split, "seed": args.seed,
                                     "protocol": None if args.data else args.protocol, "summary": s,
                                     "pairs": rows}).encode()}
    if best is not None:
        pair, res = best["pair"], best["result"]
        figs = figures(pair.image, pair.cloud, pair.K, res, pair.transform)
        gt_view = draw_overlay(pair.image, pair.cloud, pair.transform, pair.K, label="GT pose")
        figs["demo.png"] = panel([figs["matches.png"], figs["overlay.png"], gt_view])
        files.update({name: _png(rgb) for name, rgb in figs.items()})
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
    split = _splits_with_pairs(prepared, args.split)
    if not split:
        where = "" if args.split == "all" else f" in split {args.split!r}"
        raise FsI2PError(f"{prepared}: no image/cloud pairs{where}")
    print(f"[demo] ground-truth check: cloud vs depth, PnP ({args.pnp}) on GT correspondences")
    report = check(prepared, split=split[0], max_pairs=args.pairs, backend=args.pnp, output=out / "check.json")
    print(f"[demo] wrote {out / 'check.json'}")
    return 0 if report.get("ok", True) else 1
