"""Reports: tables written as Markdown and JSON, the way every report here writes them."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["md_table", "write_markdown", "save_table"]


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
