"""How numbers and comments are written into LAMMPS files."""
from __future__ import annotations

import textwrap

COMMENT_WIDTH = 96


def number(value: float) -> str:
    """``value`` as the shortest text LAMMPS reads back to the same double."""
    return repr(float(value))


def comment(text: str) -> list[str]:
    """``text`` as ``#`` lines (paragraphs kept; each wrapped at COMMENT_WIDTH)."""
    out = []
    for paragraph in text.strip("\n").split("\n"):
        wrapped = textwrap.wrap(paragraph, COMMENT_WIDTH - 2, break_on_hyphens=False) or [""]
        out += [f"# {line}".rstrip() for line in wrapped]
    return out
