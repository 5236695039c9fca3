"""Output folders of the commands that write a few files at once (``register``, ``demo``): checked before any work,
written all at once at the end, and JSON laid out for people."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.errors import FsI2PError


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_folder(out: Path, *, overwrite: bool = False, inputs: tuple[str | None, ...] = (),
                        names: tuple[str, ...] = ()) -> None:
    """FsI2PError unless ``out`` can be created by this user; nothing is created. A folder that holds anything is
    refused unless ``overwrite``; and never may one of the files ``names`` written into ``out`` be one of the
    ``inputs`` (a ground-truth pose beside the results, say), ``overwrite`` or not."""
    if out.exists() and not out.is_dir():
        raise FsI2PError(f"--out {out}: exists and is not a folder")
    given = {os.path.realpath(p) for p in inputs if p}
    clash = [n for n in names if os.path.realpath(out / n) in given]
    if clash:
        raise FsI2PError(f"--out {out}: would write over your input {out / clash[0]}; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FsI2PError(f"--out {out}: not empty (an earlier result?); pass --overwrite to replace its files or "
                         f"choose another --out")
    base = _nearest_existing(out.parent)
    if not base.is_dir():
        raise FsI2PError(f"--out {out}: {base} is not a folder")
    if not os.access(base, os.W_OK | os.X_OK) or (out.is_dir() and not os.access(out, os.W_OK | os.X_OK)):
        raise FsI2PError(f"--out {out}: {out if out.is_dir() else base} is not writable")


def write_outputs(out: Path, files: dict[str, bytes], stale: tuple[str, ...] = ()) -> None:
    """Write ``files`` (name -> bytes) into ``out`` all at once: a hidden folder beside it, renamed at the end.

    An existing ``out`` keeps its other files; ours are replaced one rename each, and the ``stale`` names this run
    does not write (an earlier run's pose after a run that did not register) are removed. On any error nothing
    new stays.
    """
    created: list[Path] = []  # parent folders this call makes, deepest first
    p = out.parent
    while not p.exists():
        created.append(p)
        p = p.parent
    staging = out.parent / f".{out.name}.register-tmp-{os.getpid()}"
    done = False
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        for name, data in files.items():
            (staging / name).write_bytes(data)
        if out.is_dir():
            for name in files:
                os.replace(staging / name, out / name)
            for name in stale:
                if name not in files and (out / name).is_file():
                    (out / name).unlink()
        else:
            os.replace(staging, out)
        done = True
    except OSError as exc:
        raise FsI2PError(f"--out {out}: cannot write ({exc.strerror or exc})") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if not done and created:
            shutil.rmtree(created[-1], ignore_errors=True)


def json_text(obj: Any) -> str:
    """Indented JSON with every innermost list of numbers / booleans on one line (matrix rows, pixel pairs)."""
    import re

    text = json.dumps(obj, indent=1)
    flat = re.compile(r"\[\s+((?:-?[0-9.eE+-]+|true|false|null|NaN|-?Infinity)(?:,\s+(?:-?[0-9.eE+-]+|true|false|null"
                      r"|NaN|-?Infinity))*)\s+\]")
    return flat.sub(lambda m: "[" + re.sub(r",\s+", ", ", m.group(1)) + "]", text) + "\n"


def png_bytes(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise FsI2PError("could not encode a PNG figure")
    return buf.tobytes()
