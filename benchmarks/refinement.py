"""The PnP pose against the pose refined on the image's depth, side by side on the same matches.

    python benchmarks/refinement.py --evals NAME=EVAL ... --out benchmarks/results/refinement

Each EVAL is an ``fsi2p eval --out`` folder run with ``eval.depth_refinement=true``: every pair's file keeps the
PnP pose (``T_pnp``, present where the refinement replaced it) beside the answer (``T_est``), so both are scored
on the same matches and the same RANSAC draw. Per set: RR (RMSE < the run's threshold, pairs whose PnP found a
pose; pair-level share), pairs the refinement made right and made wrong, and the median RRE / RTE of the pairs that
are right either way.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.geometry import metrics as M


def pose_errors(T: np.ndarray, z: Any) -> tuple[float, float, float]:
    """(RMSE m over the cloud, RRE deg, RTE m) of pose ``T`` (4, 4) against the pair file's ground truth."""
    T_gt = np.asarray(z["T_gt"])
    rmse = M.rmse_from_moments(T, T_gt, np.asarray(z["cloud_mean"]), np.asarray(z["cloud_second_moment"]))
    return rmse, M.relative_rotation_error(T[:3, :3], T_gt[:3, :3]), M.relative_translation_error(T[:3, 3], T_gt[:3, 3])


def compare(folder: Path) -> dict[str, Any]:
    """The PnP pose and the answer of every pair of one evaluation folder, scored alike."""
    payload = json.loads((folder / "metrics.json").read_text())
    threshold = float(payload["settings"].get("rr_threshold", M.RR_THRESHOLD))
    rows = []
    for p in payload["summary"]["pairs"]:
        if p.get("rmse") is None:  # PnP found no pose: neither is right
            rows.append((False, False, None, None))
            continue
        with np.load(folder / p["file"]) as z:
            T_est = np.asarray(z["T_est"])
            T_pnp = np.asarray(z["T_pnp"]) if "T_pnp" in z.files else T_est
            rows.append((True, True, pose_errors(T_pnp, z), pose_errors(T_est, z)))
    right_pnp = np.array([r[2] is not None and r[2][0] < threshold for r in rows])
    right = np.array([r[3] is not None and r[3][0] < threshold for r in rows])
    both = [(r[2], r[3]) for r, a, b in zip(rows, right_pnp, right) if a and b]

    def median(i: int, k: int) -> float | None:
        return float(np.median([b[k][i] for b in both])) if both else None

    n = len(rows)
    return {"pairs": n, "rr_pnp": float(right_pnp.mean()) if n else None,
            "rr_refined": float(right.mean()) if n else None,
            "made_right": int((right & ~right_pnp).sum()), "made_wrong": int((right_pnp & ~right).sum()),
            "refined_pairs": int(sum(r[2] is not None and r[2] != r[3] for r in rows)),
            "right_both": len(both), "rre_deg": [median(1, 0), median(1, 1)], "rte_m": [median(2, 0), median(2, 1)]}


def markdown(command: str, sets: dict[str, dict[str, Any]]) -> str:
    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.1f}"

    def num(x: float | None, scale: float = 1.0, fmt: str = ".2f") -> str:
        return "–" if x is None else format(scale * x, fmt)

    lines = [f"`{command}`", "",
             "RR = pairs with RMSE < 0.1 m (pair-level share). Medians over the pairs right with both poses.", "",
             "| set | pairs | RR PnP % | RR refined % | made right | made wrong | median RRE deg PnP → refined "
             "| median RTE cm PnP → refined |", "|---|---:|---:|---:|---:|---:|---|---|"]
    for name, s in sets.items():
        lines.append(f"| {name} | {s['pairs']} | {pct(s['rr_pnp'])} | {pct(s['rr_refined'])} | {s['made_right']} | "
                     f"{s['made_wrong']} | {num(s['rre_deg'][0])} → {num(s['rre_deg'][1])} | "
                     f"{num(s['rte_m'][0], 100, '.1f')} → {num(s['rte_m'][1], 100, '.1f')} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--evals", nargs="+", required=True, metavar="NAME=EVAL")
    p.add_argument("--out", type=Path, required=True, help="writes OUT.json and OUT.md")
    args = p.parse_args(argv)
    sets = {}
    for item in args.evals:
        name, _, folder = item.partition("=")
        if not (Path(folder) / "metrics.json").is_file():
            raise SystemExit(f"error: {folder}: no metrics.json (an fsi2p eval --out folder)")
        sets[name] = compare(Path(folder))
    command = "python benchmarks/refinement.py --evals " + " ".join(args.evals) + f" --out {args.out}"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command, "sets": sets}, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(markdown(command, sets))
    print(markdown(command, sets))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
