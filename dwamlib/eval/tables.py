"""One markdown table formatter for every experiment, and the cells they share.

A table is a list of ``Column(header, cell)``, where ``cell(name, block)`` formats one row's
value; ``table(blocks, columns)`` writes one row per (name, block). The shared cells:
``SR`` (success rate with its Wilson 95 % interval), ``TRIALS`` (successes / trials) and ``MS``
(manipulation score); ``levels(blocks)`` adds a success rate per task level and ``paper(values)``
the paper's number for the row.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Column:
    header: str
    cell: Callable[[str, dict], str]


def table(blocks: dict[str, dict], columns: list[Column]) -> str:
    """A markdown table with one row per (name, block) of ``blocks``."""
    lines = [
        "| " + " | ".join(c.header for c in columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for name, block in blocks.items():
        lines.append("| " + " | ".join(c.cell(name, block) for c in columns) + " |")
    return "\n".join(lines)


def sr_text(block: dict) -> str:
    lo, hi = block["sr_ci95"]
    return f"{block['sr']:.1f} [{lo:.1f}, {hi:.1f}]"


def number(key: str, fmt: str = ".1f", missing: str = "-") -> Callable[[str, dict], str]:
    """A cell with ``block[key]`` formatted (``missing`` where it is absent or None)."""

    def cell(_: str, block: dict) -> str:
        v = block.get(key)
        return missing if v is None else format(v, fmt)

    return cell


def name(header: str, labels: dict[str, str] | None = None) -> Column:
    return Column(header, lambda n, _: (labels or {}).get(n, n))


SR = Column("SR % [95% CI]", lambda _, b: sr_text(b))
TRIALS = Column("successes / trials", lambda _, b: f"{b['successes']} / {b['trials']}")
MS = Column("MS", number("ms"))


def levels(blocks: dict[str, dict]) -> list[Column]:
    """A success-rate column per task level present in the blocks' ``levels``."""
    present = sorted({lv for b in blocks.values() for lv in b.get("levels", {})})

    def cell(lv):
        return lambda _, b: f"{b['levels'][lv]['sr']:.0f}" if lv in b.get("levels", {}) else "-"

    return [Column(f"L{lv} SR %", cell(lv)) for lv in present]


def paper(values: dict[str, object], header: str = "paper SR %") -> Column:
    return Column(header, lambda n, _: str(values.get(n, "-")))


def success_table(
    blocks: dict[str, dict],
    label: str = "variant",
    paper_values: dict[str, object] | None = None,
    extra: list[Column] = (),
) -> str:
    """The standard success table: name, SR [CI], successes / trials, MS, per-level SR, any
    ``extra`` columns and, if given, the paper's values."""
    cols = [name(label), SR, TRIALS, MS, *levels(blocks), *extra]
    if paper_values:
        cols.append(paper(paper_values))
    return table(blocks, cols)
