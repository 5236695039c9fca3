"""``python -m fsi2p.cli ...``: the same as ``fsi2p ...``."""

from fsi2p.cli import main

raise SystemExit(main())
