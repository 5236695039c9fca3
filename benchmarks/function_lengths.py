"""Code lines per function in the package (blank lines, comments and docstrings not counted): the distribution and
the longest ones. Compare two trees (for example ``git worktree add /tmp/old REV``) side by side.

    python benchmarks/function_lengths.py fsi2p [--top 10]
"""

from __future__ import annotations

import argparse
import ast
import io
import statistics
import sys
import tokenize
from pathlib import Path


def _code_lines(source: str) -> set[int]:
    """Line numbers holding code tokens (not comments, not blank)."""
    lines: set[int] = set()
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENCODING,
            tokenize.ENDMARKER}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type not in skip:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines


def function_lengths(root: Path) -> list[tuple[str, int]]:
    """(qualified name, code lines) of every function and method below ``root``; nested functions count in their
    parent and again on their own."""
    out = []
    for path in sorted(root.rglob("*.py")):
        source = path.read_text()
        code = _code_lines(source)
        tree = ast.parse(source)
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body
                first = body[0]
                doc = set()
                if isinstance(first, ast.Expr) and isinstance(getattr(first, "value", None), ast.Constant) \
                        and isinstance(first.value.value, str):
                    doc = set(range(first.lineno, first.end_lineno + 1))
                span = set(range(node.lineno, (node.end_lineno or node.lineno) + 1))
                out.append((f"{path.relative_to(root.parent)}:{node.name}", len((span & code) - doc)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="package folder, e.g. fsi2p")
    ap.add_argument("--top", type=int, default=10)
    args = ap.parse_args(argv)
    lengths = function_lengths(Path(args.root).resolve())
    n = [k for _, k in lengths]
    print(f"{len(n)} functions; median {statistics.median(n):.0f} code lines; over 40: {sum(k > 40 for k in n)}; "
          f"over 80: {sum(k > 80 for k in n)}")
    for name, k in sorted(lengths, key=lambda x: -x[1])[: args.top]:
        print(f"{k:5d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
