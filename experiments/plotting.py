"""Figures for the experiment outputs: matplotlib without pyplot's global state (safe in
worker processes and threads), saved atomically as PNG."""
from __future__ import annotations

import io
import os
from pathlib import Path

from soil_dem.io_utils import atomic_write_bytes


def figure(size=(7.0, 4.5)):
    """A matplotlib Figure on the Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: str | os.PathLike, dpi: int = 110, tight: bool = True) -> Path:
    """Render ``fig`` to PNG in memory and write it atomically to ``path``."""
    if tight:
        fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())
