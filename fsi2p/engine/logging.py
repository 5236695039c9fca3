"""Training logs: ``RUN/metrics.csv`` (always), TensorBoard scalars (when ``torch.utils.tensorboard`` imports) and
``RUN/curves.png`` (drawn with OpenCV, no matplotlib).

metrics.csv has one row per logged window: ``split`` (train / val), ``step`` (optimizer steps so far), ``epoch``
(1-based epoch the step belongs to), ``lr``, ``sec_per_iter`` (train only) and one column per loss/metric. Floats are
written with ``repr`` so they read back bit-exactly. Columns that appear later (a new loss key) rewrite the file with
the wider header.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.atomic import atomic_path, write_bytes

FIXED_COLUMNS = ["split", "step", "epoch", "lr", "sec_per_iter"]


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _parse(value: str) -> Any:
    if value == "":
        return None
    try:
        return int(value)
    except ValueError:
        pass
    try:
        return float(value)
    except ValueError:
        return value


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of a metrics.csv as dicts (numbers parsed, empty cells -> None)."""
    p = Path(path)
    if not p.is_file():
        return []
    with open(p, newline="") as f:
        return [{k: _parse(v) for k, v in row.items()} for row in csv.DictReader(f)]


class MetricsLogger:
    """Appends rows to ``run_dir/metrics.csv``, mirrors them to TensorBoard, redraws ``curves.png`` on demand.

    ``enabled=False`` (non-zero DDP ranks) makes every method a no-op. ``keep_until_step`` (resume) first drops the
    rows logged after the checkpoint that training continues from, so the file never holds a step twice.
    """

    def __init__(self, run_dir: str | os.PathLike, enabled: bool = True, tensorboard: bool = True,
                 keep_until_step: int | None = None) -> None:
        self.enabled = enabled
        self.run_dir = Path(run_dir)
        self.csv_path = self.run_dir / "metrics.csv"
        self.png_path = self.run_dir / "curves.png"
        self.rows: list[dict[str, Any]] = []
        self.columns: list[str] = list(FIXED_COLUMNS)
        self._writer = None
        if not enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if keep_until_step is not None:
            self.rows = [r for r in read_metrics(self.csv_path)
                         if isinstance(r.get("step"), int) and r["step"] <= keep_until_step]
            for r in self.rows:
                for k in r:
                    if k not in self.columns:
                        self.columns.append(k)
        self._rewrite()
        if tensorboard:
            self._writer = _open_tensorboard(self.run_dir / "tensorboard", purge_step=keep_until_step)

    def log(self, split: str, step: int, epoch: int, values: dict[str, float], lr: float | None = None,
            sec_per_iter: float | None = None) -> None:
        if not self.enabled:
            return
        row: dict[str, Any] = {"split": split, "step": int(step), "epoch": int(epoch),
                               "lr": None if lr is None else float(lr),
                               "sec_per_iter": None if sec_per_iter is None else float(sec_per_iter)}
        row.update({k: float(v) for k, v in values.items()})
        self.rows.append(row)
        new = [k for k in row if k not in self.columns]
        if new:
            self.columns.extend(new)
            self._rewrite()
        else:
            with open(self.csv_path, "a", newline="") as f:
                csv.writer(f).writerow([_fmt(row.get(c)) for c in self.columns])
        if self._writer is not None:
            for k, v in values.items():
                self._writer.add_scalar(f"{split}/{k}", float(v), int(step))
            if lr is not None and split == "train":
                self._writer.add_scalar("train/lr", float(lr), int(step))
            self._writer.flush()

    def _rewrite(self) -> None:
        with atomic_path(self.csv_path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            for r in self.rows:
                w.writerow([_fmt(r.get(c)) for c in self.columns])

    def plot(self) -> None:
        if self.enabled and self.rows:
            plot_curves(self.rows, self.png_path)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _open_tensorboard(log_dir: Path, purge_step: int | None):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed (optional extra): CSV + PNG only
        return None
    return SummaryWriter(log_dir=str(log_dir), purge_step=None if purge_step is None else purge_step + 1)


# --------------------------------------------------------------------------------------------------------------------
# curves.png

_TRAIN_COLOR = (180, 110, 30)  # BGR blue
_VAL_COLOR = (40, 40, 220)  # BGR red
_PANEL = (360, 240)  # (w, h) pixels per metric


def _series(rows: list[dict[str, Any]], split: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    pts = [(r["step"], r[key]) for r in rows if r.get("split") == split and isinstance(r.get(key), (int, float))
           and isinstance(r.get("step"), int) and math.isfinite(float(r[key]))]
    if not pts:
        return np.zeros(0), np.zeros(0)
    a = np.asarray(pts, dtype=np.float64)
    return a[:, 0], a[:, 1]


def _metric_keys(rows: list[dict[str, Any]]) -> list[str]:
    keys: list[str] = []
    for r in rows:
        for k, v in r.items():
            if k not in FIXED_COLUMNS and k not in keys and isinstance(v, (int, float)):
                keys.append(k)
    if "loss" in keys:
        keys.remove("loss")
        keys.insert(0, "loss")
    return keys + (["lr"] if any(isinstance(r.get("lr"), float) for r in rows) else [])


def draw_panel(title: str, series: list[tuple[np.ndarray, np.ndarray, tuple[int, int, int], bool]]) -> np.ndarray:
    """One curve panel (H, W, 3) uint8: ``series`` of (x, y, BGR colour, draw point markers); shared by ``curves.png`` and
    benchmarks/learning_curves.py."""
    import cv2

    w, h = _PANEL
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 58, 10, 24, 26
    cv2.putText(img, title, (left, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (160, 160, 160), 1)
    xs = np.concatenate([s[0] for s in series]) if series else np.zeros(0)
    ys = np.concatenate([s[1] for s in series]) if series else np.zeros(0)
    if xs.size == 0:
        return img
    x0, x1 = float(xs.min()), float(xs.max())
    y0, y1 = float(ys.min()), float(ys.max())
    if x1 <= x0:
        x0, x1 = x0 - 1, x1 + 1
    if y1 <= y0:
        pad = abs(y0) * 0.05 + 1e-6
        y0, y1 = y0 - pad, y1 + pad

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = left + (x - x0) / (x1 - x0) * (w - right - left)
        v = (h - bottom) - (y - y0) / (y1 - y0) * (h - bottom - top)
        return np.stack([u, v], axis=1).round().astype(np.int32)

    for x, y, color, markers in series:
        if x.size == 0:
            continue
        p = to_px(x, y)
        if p.shape[0] > 1:
            cv2.polylines(img, [p.reshape(-1, 1, 2)], False, color, 1, cv2.LINE_AA)
        if markers or p.shape[0] == 1:
            for q in p:
                cv2.circle(img, (int(q[0]), int(q[1])), 3, color, -1, cv2.LINE_AA)
    font, scale, grey = cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60)
    cv2.putText(img, f"{y1:.4g}", (2, top + 8), font, scale, grey, 1, cv2.LINE_AA)
    cv2.putText(img, f"{y0:.4g}", (2, h - bottom), font, scale, grey, 1, cv2.LINE_AA)
    cv2.putText(img, f"{x0:.0f}", (left, h - 8), font, scale, grey, 1, cv2.LINE_AA)
    label = f"{x1:.0f} steps"
    cv2.putText(img, label, (w - right - 7 * len(label), h - 8), font, scale, grey, 1, cv2.LINE_AA)
    return img


def plot_curves(rows: list[dict[str, Any]], path: str | os.PathLike, columns: int = 3) -> Path:
    """One panel per metric: train (blue line) and val (red dots) against the step; written atomically."""
    import cv2

    keys = _metric_keys(rows)
    panels = []
    for k in keys:
        tx, ty = _series(rows, "train", k)
        vx, vy = _series(rows, "val", k) if k != "lr" else (np.zeros(0), np.zeros(0))
        panels.append(draw_panel(k, [(tx, ty, _TRAIN_COLOR, False), (vx, vy, _VAL_COLOR, True)]))
    if not panels:
        panels = [draw_panel("no metrics yet", [])]
    columns = max(1, min(columns, len(panels)))
    while len(panels) % columns:
        panels.append(np.full_like(panels[0], 255))
    grid = np.vstack([np.hstack(panels[i:i + columns]) for i in range(0, len(panels), columns)])
    legend = np.full((22, grid.shape[1], 3), 255, np.uint8)
    cv2.putText(legend, "train", (8, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _TRAIN_COLOR, 1, cv2.LINE_AA)
    cv2.putText(legend, "val", (70, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _VAL_COLOR, 1, cv2.LINE_AA)
    image = np.vstack([legend, grid])
    path = Path(path)
    ok, buf = cv2.imencode(".png", image)
    if ok:
        write_bytes(path, buf.tobytes())
    return path
