"""How far an FS-I2P checkpoint's interaction (Focus + Sweep, the MLayers DLAS runs) has moved from the identity.

    OMP_NUM_THREADS=1 python benchmarks/interaction_change.py --checkpoint runs/fs-warm/snaps/step-750/ema.safetensors \
        --data data/seen --split val --pairs 8 --out benchmarks/results/interaction-change/fs-warm-750

For each pair the model runs once (eval mode, the policy's argmax depths); a hook on ``model.interaction`` compares
what it returns with what it received: per level, ``||out - in|| / ||in||`` of the image tokens and of the point
tokens. A model started with ``model.interaction.identity_init=true`` reads 0 at step 0; the ratio says how much of
the coarse features the interaction has learnt to change since. (The fine level matches on backbone features the
interaction never touches, so this is the whole of its effect on the matches.) Writes JSON + Markdown with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any, Iterable

import torch
from torch import Tensor, nn


def relative_change(before: Tensor, after: Tensor) -> float:
    """``||after - before|| / ||before||`` (Frobenius) of two same-shape tensors; 0 for the identity."""
    return float((after - before).norm() / before.norm().clamp_min(1e-12))


def interaction_change(model: nn.Module, batches: Iterable[Any]) -> list[dict[str, Any]]:
    """One record per batch: ``image`` and ``points`` (per level relative changes) and ``depths`` (layers run)."""
    if getattr(model, "interaction", None) is None:
        raise SystemExit("interaction_change: the model has no interaction (a baseline checkpoint?)")
    seen: dict[str, Any] = {}

    def hook(_module: nn.Module, args: tuple, output: tuple) -> None:
        level_maps, pcd_tokens = args
        new_maps, new_pcd, extra = output
        seen["image"] = [relative_change(a, b) for a, b in zip(level_maps, new_maps)]
        seen["points"] = [relative_change(pcd_tokens, b) for b in new_pcd]
        depths = extra.get("level_depths")
        seen["depths"] = None if depths is None else [int(d) for d in depths]

    handle = model.interaction.register_forward_hook(hook)
    records = []
    try:
        with torch.no_grad():
            for batch in batches:
                model(batch)
                records.append(dict(seen))
    finally:
        handle.remove()
    return records


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and max over the pairs of each level's relative change."""
    levels = len(records[0]["image"])
    out: dict[str, Any] = {"pairs": len(records), "levels": []}
    for k in range(levels):
        img = [r["image"][k] for r in records]
        pts = [r["points"][k] for r in records]
        out["levels"].append({"level": k + 1, "image_mean": statistics.fmean(img), "image_max": max(img),
                              "points_mean": statistics.fmean(pts), "points_max": max(pts)})
    depths = [r["depths"] for r in records if r["depths"] is not None]
    out["depths"] = depths[0] if depths and all(d == depths[0] for d in depths) else depths
    return out


def markdown(title: str, summary: dict[str, Any]) -> str:
    lines = [f"# {title}", "", f"{summary['pairs']} pair(s); ||out - in|| / ||in|| of the interaction's tokens.", "",
             "| level | image mean | image max | points mean | points max |", "|---|---:|---:|---:|---:|"]
    for lv in summary["levels"]:
        lines.append(f"| {lv['level']} | {lv['image_mean']:.4f} | {lv['image_max']:.4f} | {lv['points_mean']:.4f} "
                     f"| {lv['points_max']:.4f} |")
    lines += ["", f"Layers run per level (the policy's argmax, or the fixed depth): {summary['depths']}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from fsi2p.engine.evaluate import load_evaluation
    from fsi2p.errors import FsI2PError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--pairs", type=int, default=8, help="the first N pairs of the split")
    p.add_argument("--out", type=Path, help="writes OUT.json and OUT.md")
    args = p.parse_args(argv)
    try:
        run = load_evaluation(args.checkpoint, args.data, split=args.split, max_pairs=args.pairs, device="cpu")
    except FsI2PError as exc:
        print(f"interaction_change: {exc}", file=sys.stderr)
        return 2
    summary = summarise(interaction_change(run.model, (batch for batch, _extras in run.loader)))
    summary.update(checkpoint=args.checkpoint, split=run.split)
    text = markdown(f"Interaction change: {args.checkpoint} ({run.split})", summary)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
        args.out.with_suffix(".md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
