"""``fsi2p localize`` on held-out views of an adapted scene: the share of images whose camera pose in the scene's
frame is within 5 cm / 5° and 10 cm / 10° of the ground truth, how many the decision accepted, and the time per
image.

    python benchmarks/localize.py --scene RUN --split test --out benchmarks/results/localize/NAME

The views are the reference images of the ``--split`` fragments of ``RUN/data`` (with their depth); the map is
the scene's ``--fragments`` (default train, what the model was adapted on), so a view is never registered against
the fragment built from its own frames. Ground truth: the view's camera pose, ``cloud_to_world`` of its fragment.
An image the decision did not accept counts as not localized.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

THRESHOLDS = ((0.05, 5.0), (0.10, 10.0))  # (metres, degrees)


def views(dataset: Path, split: str) -> list[tuple[Path, Path, np.ndarray]]:
    """(image, depth, camera_to_world) of every ``split`` fragment's reference view."""
    from fsi2p.localize import read_fragments

    out = []
    for frag in read_fragments(dataset, split):
        record = next(r for r in json.loads((dataset / "metadata" / "fragments.json").read_text())
                      if r["cloud_file"] == frag.name)
        out.append((dataset / "data" / record["image_file"], dataset / "data" / record["depth_file"],
                    frag.cloud_to_world))
    return out


def errors(world_to_camera: np.ndarray | None, camera_to_world: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of an estimated world -> camera against the true pose."""
    from fsi2p.geometry import metrics as M
    from fsi2p.geometry.se3 import inverse

    if world_to_camera is None:
        return float("inf"), float("inf")
    est = inverse(world_to_camera)  # camera -> world: the camera centre in the scene
    return (float(np.linalg.norm(est[:3, 3] - camera_to_world[:3, 3])),
            M.relative_rotation_error(est[:3, :3], camera_to_world[:3, :3]))


def run(args: argparse.Namespace) -> dict:
    from fsi2p.data.io import read_depth, read_image
    from fsi2p.localize import Localizer

    loc = Localizer.from_scene(args.scene, args.checkpoint, fragments=args.fragments, device="cpu")
    dataset = Path(args.scene) / "data"
    rows = []
    for image, depth, c2w in views(dataset, args.split):
        res = loc(read_image(image), depth=read_depth(depth), name=str(image.relative_to(dataset)))
        dt, dr = errors(res.world_to_camera, c2w)
        rows.append({**res.row(), "translation_error_m": dt, "rotation_error_deg": dr})
        print(f"{rows[-1]['image']}: {'accepted' if res.registered else 'not accepted'}, "
              f"{dt:.3f} m / {dr:.2f} deg, {res.seconds:.1f} s", file=sys.stderr)
    n = len(rows)
    summary = {"images": n, "accepted": sum(r["registered"] for r in rows), "fragments": len(loc.fragments),
               "seconds_per_image": float(np.mean([r["seconds"] for r in rows])) if rows else None}
    for m, deg in THRESHOLDS:
        ok = sum(r["translation_error_m"] <= m and r["rotation_error_deg"] <= deg for r in rows)
        summary[f"within_{int(m * 100)}cm_{int(deg)}deg_percent"] = round(100.0 * ok / max(n, 1), 1)
    return {"command": " ".join(["python", "benchmarks/localize.py", *sys.argv[1:]]), "scene": args.scene,
            "split": args.split, "map": args.fragments, "summary": summary, "rows": rows}


def markdown(payload: dict) -> str:
    s = payload["summary"]
    lines = [f"# fsi2p localize: {payload['split']} views of {payload['scene']}", "", f"`{payload['command']}`", "",
             "| views | map fragments | accepted | within 5 cm / 5° | within 10 cm / 10° | s / image |",
             "|---:|---:|---:|---:|---:|---:|",
             f"| {s['images']} | {s['fragments']} | {s['accepted']} | {s['within_5cm_5deg_percent']} % | "
             f"{s['within_10cm_10deg_percent']} % | {s['seconds_per_image']:.1f} |", ""]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", required=True, help="an fsi2p adapt folder")
    p.add_argument("--checkpoint", default=None, help="another model than the scene's")
    p.add_argument("--split", default="test", help="whose fragments' views to localize")
    p.add_argument("--fragments", default="train", help="the map: train, val, test or all")
    p.add_argument("--out", required=True, help="output path without suffix (.json and .md are written)")
    args = p.parse_args()
    payload = run(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(payload, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(payload))
    print(markdown(payload))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
