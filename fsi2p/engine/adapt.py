"""``fsi2p adapt``: one RGB-D recording -> a model of its scene, fine-tuned from a trained model within a time budget.

    RUN/data/              the recording prepared (:func:`fsi2p.data.prepare.prepare`; reused when unchanged)
    RUN/train/             the fine-tuning run (``fsi2p train``'s folder: config.yaml, metrics.csv, checkpoints/)
    RUN/val/step-N/        the registration evaluation of step N on the held-out validation block (``fsi2p eval``)
    RUN/model.safetensors  the best model by validation (self-contained: weights and config)
    RUN/model.json         its card: recording, start model, steps, minutes, validation RR / IR, the history
    RUN/adapt.json         the state ``--resume`` continues from

The loop: validate the start model, then train ``eval_every`` optimizer steps at a time (the trainer resumes
exactly between rounds, so the steps are those of one uninterrupted run), validate each round's weights by
registration (RR, then IR, under the model's own protocol, one RANSAC seed) and export them when they beat the
best so far. It stops at the first validation after ``minutes`` (training and validation time, summed over
``--resume``), after ``patience`` validations without improvement, or at ``max_steps``.

Held-out views must be new views: validation is a contiguous block of the recording (a TUM recording's end
block, ``holdout``; a 7-Scenes-layout scene's validation sequence, else its last training sequence), and a test
block or sequence, when there is one, is prepared but never trained or selected on.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from torch import nn

from fsi2p.atomic import write_text
from fsi2p.config import Config, apply_overrides
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.evaluate import evaluate
from fsi2p.engine.export import export_weights
from fsi2p.engine.sources import DataSource
from fsi2p.engine.trainer import train
from fsi2p.errors import FsI2PError

STATE_FILE = "adapt.json"
MODEL_FILE = "model.safetensors"
CARD_FILE = "model.json"
# the fine-tuning recipe on top of the start model's stored config (docs/training.md, "Your own scene"); the
# trainer's loss validation is off: the rounds validate by registration instead
RECIPE = ("train.lr=1e-4", "train.lr_schedule=iteration", "train.lr_step=1000", "train.lr_gamma=0.95",
          "train.warmup_iterations=0", "train.keep_epoch_checkpoints=false", "train.log_every=25",
          "train.checkpoint_minutes=10", "data.val_split=null")


@dataclass
class AdaptOptions:
    """What ``fsi2p adapt`` was asked for (``minutes`` is the total budget, over every ``--resume``)."""

    raw: str
    out: str
    source: str
    minutes: float = 60.0
    eval_every: int = 250  # optimizer steps per round
    patience: int = 4  # validations without improvement before stopping
    max_steps: int | None = None
    fmt: str = "auto"
    holdout: str = "val=0.15;test=0"  # a TUM recording's contiguous end blocks
    val_pairs: int | None = None  # validate on the first N validation pairs only
    frames_per_fragment: int = 25
    min_overlap: float | None = None  # prepare's default of the format
    workers: int = 1
    overrides: tuple[str, ...] = ()


@dataclass
class AdaptState:
    """The loop's record, written after every round (``adapt.json``)."""

    options: dict[str, Any]
    minutes: float = 0.0  # training + validation wall time so far
    step: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)  # one row per validation
    best: dict[str, Any] | None = None
    stopped: str | None = None  # why the loop ended (None while it may continue)


def detect_format(raw: Path) -> str:
    """``tum`` when ``raw`` (or a sub-folder) holds a TUM recording's ``rgb.txt``, else ``7scenes``."""
    from fsi2p.data.tum import LISTS

    def is_tum(p: Path) -> bool:
        return all((p / name).is_file() for name in LISTS)

    if is_tum(raw) or any(is_tum(p) for p in raw.iterdir() if p.is_dir()):
        return "tum"
    return "7scenes"


def claim_run(out: Path, resume: bool) -> AdaptState | None:
    """The state of an earlier adaptation in ``out`` (with ``resume``), or None for a new one; anything else that
    ``out`` holds is refused, never overwritten."""
    state_file = out / STATE_FILE
    if state_file.is_file():
        if not resume:
            raise FsI2PError(f"--out {out}: holds an adaptation; pass --resume to continue it or choose another "
                             "--out")
        try:
            return AdaptState(**json.loads(state_file.read_text()))
        except (ValueError, TypeError) as exc:
            raise FsI2PError(f"{state_file}: not a readable adaptation state ({exc})") from None
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FsI2PError(f"--out {out}: exists and is not an adaptation folder; choose a new --out")
    return None


def prepare_recording(opts: AdaptOptions, out: Path) -> dict[str, Any]:
    """Prepare (or reuse) the recording under ``out/data``; the validation split must have pairs."""
    from fsi2p.data.prepare import prepare

    raw = Path(opts.raw)
    if not raw.is_dir():
        raise FsI2PError(f"--raw {raw}: not a folder")
    fmt = detect_format(raw) if opts.fmt == "auto" else opts.fmt
    splits = opts.holdout if fmt == "tum" else None
    summary = prepare(fmt, raw, out / "data", frames_per_fragment=opts.frames_per_fragment,
                      min_overlap=opts.min_overlap, splits=splits, workers=opts.workers, verbose=False,
                      hold_out_val=fmt == "7scenes")
    counts = summary["counts"]
    if not counts.get("train"):
        raise FsI2PError(f"--raw {raw}: no training pairs after preparation ({counts})")
    if not counts.get("val"):
        hint = ("raise the val= fraction of --holdout" if fmt == "tum" else
                "a 7-Scenes-layout scene needs two training sequences (the last is held out) or a "
                "ValSplit.txt")
        raise FsI2PError(f"--raw {raw}: no validation pairs to select on ({counts}); {hint}")
    return {"format": fmt, "counts": counts}


def adapt_config(opts: AdaptOptions, out: Path) -> Config:
    """The start model's stored config + :data:`RECIPE` + the user's overrides (the data and start pinned)."""
    source = ckpt.find_weights(opts.source)
    cfg = ckpt.read_config(source)
    pinned = [f"data.root={out / 'data'}", f"train.init_checkpoint={source}", "train.init_strict=true",
              f"train.checkpoint_every={opts.eval_every}"]
    return apply_overrides(cfg, [*RECIPE, *opts.overrides, *pinned])


def _better(row: dict[str, Any], best: dict[str, Any] | None) -> bool:
    """Registration recall first, inlier ratio on a tie."""
    return best is None or (row["rr"], row["ir"]) > (best["rr"], best["ir"])


class Adaptation:
    """One ``fsi2p adapt`` run; :meth:`run` is the loop of the module docstring."""

    def __init__(self, opts: AdaptOptions, *, resume: bool = False, data: DataSource | None = None,
                 model_builder: Callable[[Any], nn.Module] | None = None) -> None:
        self.opts, self.out = opts, Path(opts.out)
        self.data, self.model_builder = data, model_builder
        earlier = claim_run(self.out, resume)
        if earlier is not None:  # the budget and rules may change on --resume; the recording and start may not
            for key in ("raw", "source", "fmt", "holdout", "frames_per_fragment", "min_overlap", "overrides"):
                if earlier.options.get(key) != _jsonable(asdict(opts))[key]:
                    raise FsI2PError(f"--resume: {key} differs from the adaptation in {self.out} "
                                     f"({earlier.options.get(key)!r}); start a new --out for another")
            earlier.options = _jsonable(asdict(opts))
            earlier.stopped = None
        self.state = earlier or AdaptState(options=_jsonable(asdict(opts)))
        self.clock = time.monotonic
        self._work_start, self._validation_minutes = self.clock(), 0.0

    def info(self, message: str) -> None:
        sys.stderr.write(f"[fsi2p adapt] {message}\n")
        sys.stderr.flush()

    def run(self) -> AdaptState:
        self.out.mkdir(parents=True, exist_ok=True)
        started = self.clock()
        self.data_summary = prepare_recording(self.opts, self.out)
        self.info(f"{self.opts.raw} ({self.data_summary['format']}): {self.data_summary['counts']} pairs; "
                  f"start model {self.opts.source}; budget {self.opts.minutes:g} min")
        self.cfg = adapt_config(self.opts, self.out)
        self.state.minutes += (self.clock() - started) / 60.0
        self.bar = _MinutesBar(self.opts.minutes, self.state.minutes)
        try:
            if not self.state.history:
                self._timed(lambda: self._validate(0, ckpt.find_weights(self.opts.source)))
            while (reason := self._stop_reason()) is None:
                self._timed(self._round)
        finally:
            self.bar.close()
        self.state.stopped = reason
        self._save_state()
        best = self.state.best or {}
        self.info(f"stopped: {reason}. Best: step {best.get('step')}, validation RR {best.get('rr', 0) * 100:.1f} %, "
                  f"IR {best.get('ir', 0) * 100:.1f} % -> {self.out / MODEL_FILE}")
        return self.state

    def _timed(self, work: Callable[[], None]) -> None:
        t0 = self._work_start = self.clock()
        work()
        self.state.minutes += (self.clock() - t0) / 60.0
        self._save_state()
        best = self.state.best or {}
        self.bar.show(self.state.minutes, f"step {self.state.step}, best val RR {best.get('rr', 0) * 100:.1f} % "
                                          f"IR {best.get('ir', 0) * 100:.1f} %")

    def _stop_reason(self) -> str | None:
        s, o = self.state, self.opts
        if s.minutes >= o.minutes:
            return f"time budget of {o.minutes:g} min reached ({s.minutes:.1f} min)"
        if o.max_steps is not None and s.step >= o.max_steps:
            return f"max_steps {o.max_steps} reached"
        since = len(s.history) - 1 - next(i for i, r in enumerate(s.history) if r["step"] == s.best["step"])
        if since >= o.patience:
            return f"no improvement in {since} validations"
        return None

    def _round(self) -> None:
        """Train to the next multiple of ``eval_every`` (or until the budget), then validate."""
        target = (self.state.step // self.opts.eval_every + 1) * self.opts.eval_every
        if self.opts.max_steps is not None:
            target = min(target, self.opts.max_steps)
        # the round's training ends early enough for its validation (as long as the last one) to fit the budget
        left = max(self.opts.minutes - self.state.minutes - self._validation_minutes, 0.01)
        cfg = apply_overrides(self.cfg, [f"train.max_iterations={target}", f"train.max_minutes={left}"])
        run = self.out / "train"
        result = train(cfg, run, resume=ckpt.find_last_checkpoint(run) is not None, data=self.data,
                       model_builder=self.model_builder)
        self.state.step = result.step
        self._validate(result.step, self.out / "train" / "checkpoints" / "last")

    def _validate(self, step: int, weights: Path) -> None:
        t0 = self.clock()
        payload = evaluate(weights, self.out / "data", self.out / "val" / f"step-{step:06d}", split="val",
                           repeats=1, max_pairs=self.opts.val_pairs, verbose=False, data=self.data,
                           model_builder=self.model_builder)
        mean = payload["summary"]["mean"]
        now = self.clock()
        self._validation_minutes = (now - t0) / 60.0
        row = {"step": step, "minutes": round(self.state.minutes + (now - self._work_start) / 60.0, 3),
               "rr": float(mean["rr"]), "ir": float(mean["ir"]), "fmr": float(mean["fmr"]),
               "pairs": len(payload["summary"]["pairs"])}
        self.state.history.append(row)
        improved = _better(row, self.state.best)
        if improved:
            self.state.best = row
            export_weights(weights, self.out / MODEL_FILE)
            self._write_card()
        self.info(f"step {step}, {row['minutes']:.1f} of {self.opts.minutes:g} min: validation RR "
                  f"{row['rr'] * 100:.1f} %, IR {row['ir'] * 100:.1f} % over {row['pairs']} pairs"
                  + (" (best)" if improved else ""))

    def _write_card(self) -> None:
        best, model = self.state.best or {}, self.out / MODEL_FILE
        card = {"file": MODEL_FILE, "sha256": hashlib.sha256(model.read_bytes()).hexdigest(),
                "adapted_from": self.opts.source, "recording": self.opts.raw, "data": self.data_summary,
                "step": best.get("step"), "minutes_to_this_step": best.get("minutes"),
                "validation": {"split": "val", "pairs": best.get("pairs"), "RR_percent": round(best["rr"] * 100, 1),
                               "IR_percent": round(best["ir"] * 100, 1), "FMR_percent": round(best["fmr"] * 100, 1),
                               "protocol": "the model's eval settings, 1 RANSAC seed"},
                "recipe": list(RECIPE) + list(self.opts.overrides), "history": self.state.history,
                "use": f"fsi2p localize --scene {self.out} --image IMG [--depth D]"}
        write_text(self.out / CARD_FILE, json.dumps(card, indent=1) + "\n")

    def _save_state(self) -> None:
        write_text(self.out / STATE_FILE, json.dumps(asdict(self.state), indent=1) + "\n")
        if self.state.best is not None and (self.out / MODEL_FILE).is_file():
            self._write_card()  # the history and minutes of the card follow the state


class _MinutesBar:
    """A tqdm bar over the time budget (ETA = the budget left) when stderr is a terminal; otherwise nothing."""

    def __init__(self, total: float, done: float) -> None:
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=min(done, total), unit="min", desc="adapt", dynamic_ncols=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:g} min "
                                       "[ETA {remaining}] {postfix}")

    def show(self, done: float, status: str) -> None:
        if self.bar is not None:
            self.bar.n = min(done, self.bar.total)
            self.bar.set_postfix_str(status)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d))


def adapt(opts: AdaptOptions, *, resume: bool = False, data: DataSource | None = None,
          model_builder: Callable[[Any], nn.Module] | None = None) -> AdaptState:
    """Run (or with ``resume`` continue) the adaptation ``opts`` describes; see the module docstring."""
    if opts.minutes <= 0 or opts.eval_every < 1 or opts.patience < 1:
        raise FsI2PError("--minutes must be > 0, --eval-every and --patience >= 1")
    if opts.max_steps is not None and opts.max_steps < 1:
        raise FsI2PError(f"--max-steps must be >= 1, got {opts.max_steps}")
    os.makedirs(os.path.dirname(os.path.abspath(opts.out)) or ".", exist_ok=True)
    return Adaptation(opts, resume=resume, data=data, model_builder=model_builder).run()
