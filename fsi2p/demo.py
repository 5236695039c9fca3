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

import math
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
SEEN_ROOMS_PREPARE = {"frames_per_fragment": 25, "min_overlap": 0.3}  # as docs/data.md prepares the benchmark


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


def demo_checkpoint(checkpoint: str | None) -> Path:
    """The model the demo registers with: ``checkpoint``, else the shipped seen-rooms model (whose card picks the
    frames; ``fsi2p register``'s own default is the real-desk model)."""
    from fsi2p.api import default_checkpoint

    return Path(checkpoint) if checkpoint is not None else default_checkpoint("demo")


def render_seen_rooms_test(raw: Path, rooms: int = DEMO_ROOMS) -> None:
    """Test sequence of the first ``rooms`` rooms of the seen-rooms preset, byte-identical to the preset's."""
    from fsi2p.data.synth import SEEN_ROOMS as P
    from fsi2p.data.synth import generate

    (test_sequence,) = P["test_sequences"]
    generate(raw, fmt=P["format"], scenes=rooms, frames=P["frames_per_sequence"], seed=P["seed"],
             height=P["height"], width=P["width"], sequences=1, first_sequence=test_sequence, noise=P["noise"],
             trajectories=P["trajectories"], progress=False)


def splits_with_pairs(prepared: Path, split: str = "all") -> list[str]:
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

    reg = Registrator.from_checkpoint(demo_checkpoint(checkpoint), device=device, warn=False)
    datasets = [PairDataset(prepared, s) for s in splits_with_pairs(prepared, split)]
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
                               "score": res.score, "success": res.success, "accepted": res.registered,
                               "decision": res.reason, "seconds": res.timings["total"]}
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


def fmt(x: float, digits: int) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


def table(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'pair (scene/sequence/image -> cloud)':<52} {'overlap':>7} {'corr':>5} {'inl':>4} {'RRE deg':>8} "
             f"{'RTE m':>7} {'RMSE m':>7}  ok  accepted"]
    for r in rows:
        img = Path(r["image"])
        name = f"{img.parent.parent.name}/{img.parent.name}/{img.name.split('.')[0]} -> {Path(r['cloud']).stem}"
        lines.append(f"{name[:52]:<52} {r['overlap']:>7.2f} {r['correspondences']:>5} {r['inliers']:>4} "
                     f"{fmt(r['rre_deg'], 2):>8} {fmt(r['rte_m'], 3):>7} {fmt(r['rmse_m'], 3):>7}  "
                     f"{'yes' if r['registered'] else 'no':<3} {'yes' if r['accepted'] else 'no'}")
    return "\n".join(lines)


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["registered"]]
    accepted = [r for r in rows if r["accepted"]]
    return {"pairs": len(rows), "registered": len(ok), "accepted": len(accepted),
            "accepted_right": sum(r["registered"] for r in accepted),
            "registration_recall": len(ok) / len(rows) if rows else 0.0,
            "median_rre_deg_registered": float(np.median([r["rre_deg"] for r in ok])) if ok else math.nan,
            "median_rte_m_registered": float(np.median([r["rte_m"] for r in ok])) if ok else math.nan,
            "median_seconds": float(np.median([r["seconds"] for r in rows])) if rows else math.nan}
