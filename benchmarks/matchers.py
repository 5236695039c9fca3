"""The matcher benchmark: interaction variants trained on frozen, cached backbone features, side by side.

    python benchmarks/matchers.py --init fsi2p/assets/demo.safetensors --data data/seen12 --variants m1,m7 \
        --seeds 0,1,2 --steps 3000 --runs ../runs/matchers-seen --cache ../cache/seen12 \
        --out benchmarks/results/matchers/seen-rooms

How each arm is trained (the way feature matchers are compared on one fixed detector): the image and point
backbones come from ``--init`` and stay frozen (``train.freeze``), their outputs are stored once per pair and draw
(``train.feature_cache``, shared by every arm), and every module after them starts from a fresh initialisation
seeded by the arm's seed, so no arm starts with a trained head. Same seed = same initialisation of the shared
modules and the same data order in every variant; every arm trains ``--steps`` optimizer steps with one recipe
(:data:`RECIPE`). Then ``fsi2p eval`` of the arm's final weight average on the test split under the reference
protocol (OpenCV P3P RANSAC, 8 px at 640 scaled to the image, 5 RANSAC seeds), and one table
(``ablation_report.py``: variants, seeds, paired differences to M1 with 95 % intervals, the paper beside).

Resumable: run the same command again; finished trainings and evaluations are skipped, stopped ones go on
(``fsi2p train --resume``). ``--jobs 2`` runs two arms at a time, one thread each. The cache is filled first, by
``--jobs`` processes, so no arm spends its time on the backbones.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from fsi2p.config import Config, apply_overrides, config_to_dict, load_config, save_config
from fsi2p.engine import checkpoint as ckpt

BACKBONE_PREFIXES = ("image_backbone.", "point_backbone.")
# One recipe for every arm. Fresh heads at the reference's lr with a short warm-up; per-step decay so that runs of
# any dataset size see the same schedule; the weight average is what is evaluated.
RECIPE = ["train.lr=1e-4", "train.lr_schedule=iteration", "train.lr_step=1000", "train.lr_gamma=0.9",
          "train.warmup_iterations=100", "train.ema_decay=0.998", "train.epochs=100000", "train.log_every=25",
          "train.checkpoint_every=250", "train.max_val_pairs=24", "train.val_every=1", "train.grad_clip_norm=null",
          "train.init_strict=false",
          "train.freeze=[image_backbone,point_backbone]", "data.num_workers=1"]
REFERENCE_EVAL = ["--repeats", "5", "--pnp", "opencv", "eval.reprojection_error=8.0", "eval.pnp_iterations=50000",
                  "eval.confidence=0.99", "eval.num_correspondences=null"]
_INTERACTION_KEYS = ("enabled", "focus", "sweep", "hts", "depth", "layer_type", "token_order")


def variant_overrides(name: str) -> list[str]:
    """Config overrides of a variant: ``m1`` … ``m7`` (Table 2), ``depth0`` … ``depth3`` (M4's modules at that fixed
    depth), ``transformer`` / ``swin`` (M4 with that layer type), ``raster`` / ``reverse`` / ``column`` /
    ``bidirectional`` (M7 with that Sweep token order)."""
    if name.startswith("depth") and name[5:].isdigit():
        return _sections("ablation-m4") + [f"model.interaction.depth={int(name[5:])}"]
    if name in ("transformer", "swin"):
        return _sections("ablation-m4") + [f"model.interaction.layer_type={name}"]
    if name in ("raster", "reverse", "column", "bidirectional"):
        return _sections("ablation-m7") + [f"model.interaction.token_order={name}"]
    if len(name) == 2 and name[0] == "m" and name[1] in "1234567":
        return _sections(f"ablation-{name}")
    raise SystemExit(f"error: unknown variant {name!r} (m1..m7, depth0..depth3, transformer, swin, raster, "
                     f"reverse, column, bidirectional)")


def _sections(config_name: str) -> list[str]:
    """Every model.interaction / model.policy key of a named config, and its find_unused_parameters."""
    cfg = load_config(config_name)
    out = []
    for section in ("interaction", "policy"):
        for key, value in config_to_dict(getattr(cfg.model, section)).items():
            out.append(f"model.{section}.{key}={json.dumps(value)}")
    return out + [f"train.find_unused_parameters={str(cfg.train.find_unused_parameters).lower()}"]


def write_backbone_init(init: Path, runs: Path) -> tuple[Path, Config]:
    """``runs/init-backbones.safetensors``: only the backbone tensors of ``init``, with its config (neighbour
    limits included), so that an arm loads its backbones and nothing else. Returns (path, init's config)."""
    state, cfg = ckpt.load_weights(ckpt.find_weights(init))
    path = runs / "init-backbones.safetensors"
    if not path.is_file():
        backbones = {k: v.float() for k, v in state.items() if k.startswith(BACKBONE_PREFIXES)}
        ckpt.save_weights(path, backbones, cfg, extra={"fsi2p.source": init.name})
    return path, cfg


def arm_overrides(args: argparse.Namespace, init_file: Path, init_cfg: Config, variant: str, seed: int) -> list[str]:
    limits = list(init_cfg.data.neighbor_limits or [])
    if not limits:
        raise SystemExit(f"error: {args.init} stores no neighbour limits")
    return [*RECIPE, *variant_overrides(variant), f"train.init_checkpoint={init_file}", f"train.seed={seed}",
            f"train.max_iterations={args.steps}", f"train.feature_cache={args.cache}",
            f"train.cache_draws={args.draws}", f"data.neighbor_limits={json.dumps(limits)}", *args.set]


def launch(cmd: list[str], log: Path, threads: int = 1) -> dict[str, Any]:
    """Run ``cmd`` with ``threads`` compute threads, output appended to ``log``; its exit code, wall seconds and
    peak resident memory (MiB, the process and the children it waited for)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1")
    t0 = time.time()
    with log.open("a") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
    return {"rc": os.waitstatus_to_exitcode(status), "wall_s": round(time.time() - t0, 1),
            "max_rss_mib": round(usage.ru_maxrss / 1024.0, 1)}


def _record(run: Path, name: str, result: dict[str, Any]) -> None:
    path = run / "runner.json"
    data = json.loads(path.read_text()) if path.is_file() else {}
    data.setdefault(name, []).append(result)
    path.write_text(json.dumps(data, indent=1) + "\n")


def train_arm(args: argparse.Namespace, base_yaml: Path, overrides: list[str], run: Path) -> bool:
    last = ckpt.find_last_checkpoint(run)
    if last is not None and int(ckpt.read_state(last)["progress"]["step"]) >= args.steps:
        return True
    run.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "fsi2p.cli", "train", "--config", str(base_yaml), "--data", str(args.data),
           "--out", str(run), "--resume", *overrides]
    result = launch(cmd, run / "train.log")
    _record(run, "train", result)
    return result["rc"] == 0


def eval_arm(args: argparse.Namespace, run: Path) -> bool:
    out = run / args.eval_name
    if (out / "metrics.json").is_file():
        return True
    weights = run / "checkpoints" / "last" / "ema.safetensors"
    cmd = [sys.executable, "-m", "fsi2p.cli", "eval", "--checkpoint", str(weights), "--data", str(args.data),
           "--split", args.split, "--out", str(out), *REFERENCE_EVAL]
    result = launch(cmd, run / "eval.log")
    _record(run, "eval", result)
    return result["rc"] == 0


def fill_cache(args: argparse.Namespace, base_yaml: Path, overrides: list[str], shard: int, shards: int) -> int:
    """Store every training draw and validation pair of the arms' cache (pairs ``shard``, ``shard + shards``, …)."""
    from tqdm import tqdm

    from fsi2p.engine.feature_cache import CachedPairs, FeatureCache, collate_settings, fill_features
    from fsi2p.engine.sources import default_collate, default_dataset
    from fsi2p.models.model import build_model

    torch.set_num_threads(1)
    cfg = apply_overrides(load_config(base_yaml), [*overrides, f"data.root={args.data}"])
    model = build_model(cfg.model)
    state, _ = ckpt.load_weights(cfg.train.init_checkpoint)
    ckpt.load_model_state(model, state, str(cfg.train.init_checkpoint), allow_missing=True)
    model.freeze(cfg.train.freeze)
    model.eval()
    splits = [(cfg.data.train_split, args.draws)] + ([(cfg.data.val_split, 1)] if cfg.data.val_split else [])
    for split, draws in splits:
        collate = default_collate(cfg, split)
        cache = FeatureCache(cfg.train.feature_cache, model, collate_settings(collate))
        pairs = CachedPairs(default_dataset(cfg, split), collate, cache, draws)
        if split == cfg.data.val_split and cfg.train.max_val_pairs is not None:
            pairs.indices = pairs.indices[:cfg.train.max_val_pairs]
        jobs = [(d, i) for d in range(draws) for i in range(shard, len(pairs), shards)]
        for draw, i in tqdm(jobs, desc=f"cache {split} {shard + 1}/{shards}", mininterval=10):
            pairs.set_epoch(draw)
            if not pairs.path(i).is_file():
                fill_features(model, pairs[i])
    return 0


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--init", type=Path, required=True, help="weights whose backbones every arm uses (frozen)")
    p.add_argument("--data", type=Path, required=True, help="prepared dataset (train, val and test splits)")
    p.add_argument("--variants", default="m1,m7", help="comma-separated (see variant_overrides)")
    p.add_argument("--seeds", default="0,1,2", help="training seeds, comma-separated")
    p.add_argument("--steps", type=int, default=3000, help="optimizer steps of every arm")
    p.add_argument("--draws", type=int, default=1, help="augmentation draws cached per training pair")
    p.add_argument("--runs", type=Path, required=True, help="folder of the arms' run folders (outside the repo)")
    p.add_argument("--cache", type=Path, required=True, help="feature cache folder (outside the repository)")
    p.add_argument("--out", type=Path, default=None, help="table (JSON + Markdown) written when every arm is done")
    p.add_argument("--split", default="test", help="split the arms are evaluated on")
    p.add_argument("--eval-name", default="eval-test", help="evaluation folder inside each run")
    p.add_argument("--jobs", type=int, default=2, help="arms at a time (one thread each)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config override for every arm, after the recipe and the variant (repeatable)")
    p.add_argument("--fill-shard", default=None, help=argparse.SUPPRESS)  # internal: "i/n"
    p.add_argument("--no-eval", action="store_true", help="train only")
    return p.parse_args(argv)


def arm_dir(runs: Path, variant: str, seed: int) -> Path:
    return runs / f"{variant}-s{seed}"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.runs.mkdir(parents=True, exist_ok=True)
    init_file, init_cfg = write_backbone_init(args.init, args.runs)
    base_yaml = args.runs / "init-config.yaml"
    save_config(init_cfg, base_yaml)
    variants = [v for v in args.variants.split(",") if v]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    arms = [(v, s) for s in seeds for v in variants]  # seed-major: every variant of a seed finishes together
    overrides = {arm: arm_overrides(args, init_file, init_cfg, *arm) for arm in arms}
    if args.fill_shard is not None:
        shard, shards = (int(x) for x in args.fill_shard.split("/"))
        return fill_cache(args, base_yaml, overrides[arms[0]], shard, shards)
    given = argv if argv is not None else sys.argv[1:]
    fill = [[sys.executable, __file__, *given, "--fill-shard", f"{k}/{args.jobs}"] for k in range(args.jobs)]
    with ThreadPoolExecutor(args.jobs) as pool:
        codes = [r["rc"] for r in pool.map(lambda c: launch(c, args.runs / "fill.log"), fill)]
    if any(codes):
        print(f"error: filling the feature cache failed (see {args.runs / 'fill.log'})", file=sys.stderr)
        return 1

    def one(arm: tuple[str, int]) -> bool:
        run = arm_dir(args.runs, *arm)
        ok = train_arm(args, base_yaml, overrides[arm], run)
        return ok and (args.no_eval or eval_arm(args, run))

    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(one, arms))
    failed = [f"{v}-s{s}" for (v, s), ok in zip(arms, done) if not ok]
    if failed:
        print(f"error: arms failed: {', '.join(failed)} (their train.log / eval.log)", file=sys.stderr)
        return 1
    if args.out is not None and not args.no_eval:
        from ablation_report import main as report

        report(["--runs", *(str(arm_dir(args.runs, *a)) for a in arms), "--eval", args.eval_name,
                "--out", str(args.out)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
