"""Reports: tables written as Markdown and JSON, the way every report here writes them."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Callable

__all__ = ["md_table", "write_markdown", "save_table", "print_report"]


def md_table(header: list[str], rows: list[list]) -> list[str]:
    """A Markdown table's lines: the header, the rule, one line per row (cells as given)."""
    return ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header),
            *["| " + " | ".join(map(str, r)) + " |" for r in rows]]


def write_markdown(path, lines: list[str]) -> Path:
    """`lines` as one Markdown file (one trailing newline)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).rstrip("\n") + "\n")
    return path


def save_table(out: Path, name: str, payload: dict, lines: list[str]) -> None:
    """`out/<name>.json` (the payload) and `out/<name>.md` (the lines)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2))
    write_markdown(out / f"{name}.md", lines)


def print_report(name: str, make: Callable[[], Path]) -> int:
    """A measuring tool's `main`: `make()` writes its files and returns one of them; prints the
    `REPORT.md` beside it and returns 0, or prints `name: error: ...` for a ValueError or
    FileNotFoundError and returns 2."""
    try:
        path = make()
    except (ValueError, FileNotFoundError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 2
    print((Path(path).parent / "REPORT.md").read_text())
    return 0
