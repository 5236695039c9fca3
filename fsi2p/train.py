"""``python -m fsi2p.train ...`` / ``torchrun --nproc_per_node N -m fsi2p.train ...``: the same as ``fsi2p train``."""

from __future__ import annotations

import sys

from fsi2p.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["train", *sys.argv[1:]]))
