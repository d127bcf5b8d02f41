"""An experiment's results table, written as Markdown (to read) and CSV (to load)."""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Table:
    columns: list[tuple[str, str]]  # (CSV key, Markdown header)
    rows: list[dict[str, Any]] = field(default_factory=list)
    title: str = ""
    note: str = ""

    def keys(self) -> list[str]:
        return [k for k, _ in self.columns]


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def markdown_cell(value: Any) -> str:
    if _missing(value):
        return "n/a"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def csv_cell(value: Any) -> str:
    if _missing(value):
        return ""
    if isinstance(value, float):
        return f"{value:.4f}"
    return str(value)


def to_markdown(table: Table) -> str:
    lines = [f"# {table.title}", ""] if table.title else []
    lines.append("| " + " | ".join(h for _, h in table.columns) + " |")
    lines.append("|" + "|".join("---" for _ in table.columns) + "|")
    for row in table.rows:
        lines.append("| " + " | ".join(markdown_cell(row.get(k)) for k in table.keys()) + " |")
    if table.note:
        lines += ["", table.note]
    return "\n".join(lines) + "\n"


def write(table: Table, folder: Path, stem: str = "results") -> tuple[Path, Path]:
    """folder/stem.md and folder/stem.csv."""
    folder.mkdir(parents=True, exist_ok=True)
    md, csv_path = folder / f"{stem}.md", folder / f"{stem}.csv"
    md.write_text(to_markdown(table))
    with open(csv_path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(table.keys())
        for row in table.rows:
            out.writerow([csv_cell(row.get(k)) for k in table.keys()])
    return md, csv_path
