"""What every benchmark report records about the machine it ran on."""

from __future__ import annotations

import platform
from pathlib import Path


def cpu_name() -> str:
    """CPU model from /proc/cpuinfo where available (platform.processor() is often empty on Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def write_report(out: str | Path, stem: str, data: dict, lines: list[str]) -> None:
    """``out/stem.json`` (``data``) and ``out/stem.md`` (``lines``), each written whole; the Markdown is printed."""
    import json

    from fsi2p.atomic import write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / f"{stem}.json", json.dumps(data, indent=2) + "\n")
    write_text(out / f"{stem}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    """Markdown table lines: the header, the rule and one line per row of cells."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]
