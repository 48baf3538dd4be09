"""Matplotlib for the evaluation's figures: a headless backend and atomic PNG writes."""

from __future__ import annotations

import io
import os
from pathlib import Path

from vrlpap_jax.io.atomic import atomic_write_bytes


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (imported on first use: it is slow to import)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Writes `fig` as a PNG at `path` (atomically, parent folders created) and closes it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return atomic_write_bytes(path, buf.getvalue())
