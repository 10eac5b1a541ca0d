"""One renderer for every report: each benchmark turns its JSON report into :class:`Table` s,
and the same tables print as text (``crackess bench NAME``) and as Markdown
(``benchmarks/make_results.py`` -> ``RESULTS.md``), so a figure is formatted once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from .common import format_table


@dataclass
class Table:
    """``header`` names the columns; ``rows`` hold formatted cells. ``bold`` is the column that
    Markdown sets in bold (the figure the table is about); ``notes`` are lines after the table."""

    title: str
    header: Sequence[str]
    rows: list[list[str]] = field(default_factory=list)
    bold: int | None = None
    notes: list[str] = field(default_factory=list)

    def text(self) -> str:
        parts = [self.title] if self.title else []
        if self.rows:
            parts.append(format_table(self.header, self.rows))
        return "\n".join(parts + self.notes)

    def markdown(self) -> str:
        lines = [self.title, ""] if self.title else []
        if self.rows:
            lines += ["| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
            for r in self.rows:
                cells = [f"**{c}**" if i == self.bold and c else c for i, c in enumerate(r)]
                lines.append("| " + " | ".join(cells) + " |")
        if self.notes:
            lines += [""] + self.notes
        return "\n".join(lines)


def text(tables: Sequence[Table]) -> str:
    return "\n\n".join(t.text() for t in tables)


def markdown(tables: Sequence[Table]) -> str:
    return "\n\n".join(t.markdown() for t in tables)


def machine_line(rep: dict) -> str:
    """The machine a report ran on, in one line (RESULTS.md prints it with every table)."""
    m = rep.get("machine", {})
    isa = m.get("cpu_vector_isa")
    cpu = m.get("cpu_model", "?") + (f" ({' '.join(isa) if isa else 'no AVX2'})" if isa is not None else "")
    gpu = f", GPU {m['cuda_device']} (CUDA {m.get('cuda_runtime', '?')})" if m.get("cuda_device") else ""
    return (f"{cpu}{gpu}, {m.get('cpu_cores_usable', '?')} usable cores, torch {m.get('torch', '?')}, "
            f"{rep.get('threads', m.get('torch_num_threads', '?'))} threads, load average "
            f"{m.get('load_average_1_5_15', ['?'])[0]}, commit {m.get('git_commit', '?')}"
            + (" with local changes" if m.get("code_modified_since_commit") else "") + f", {m.get('date_utc', '?')}")


__all__ = ["Table", "text", "markdown", "machine_line"]
