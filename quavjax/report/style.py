"""Shared figure style for every report section: page-sized figures, legible fonts.

Use ``fig, ax = style.figure("full")`` (or "half", "tall", "square", "wide") and
``style.save(fig, outdir, "name.png")``, which writes the PNG and returns the file name
to put into ``Figure(path=..., caption=...)``. Figures are ``matplotlib.figure.Figure``
objects (no pyplot state), so sections can draw from any thread and nothing leaks.
"""

from __future__ import annotations

import os
from typing import Any

import matplotlib

matplotlib.use("Agg", force=False)

from matplotlib.figure import Figure as _MplFigure  # noqa: E402

# Width of a report page's text column in inches (the HTML page shows figures at 100 % of
# a 900 px column; 7 in at 130 dpi is 910 px).
PAGE_WIDTH = 7.0
DPI = 130

SIZES = {
    "full": (PAGE_WIDTH, 3.4),
    "tall": (PAGE_WIDTH, 5.6),
    "wide": (PAGE_WIDTH, 2.6),
    "half": (PAGE_WIDTH / 2, 2.8),
    "square": (4.6, 4.2),
}

RC = {
    "font.size": 9.5,
    "axes.titlesize": 10.5,
    "axes.labelsize": 9.5,
    "legend.fontsize": 8.5,
    "xtick.labelsize": 8.5,
    "ytick.labelsize": 8.5,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "lines.linewidth": 1.4,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.dpi": DPI,
    "figure.dpi": DPI,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.05,
    "image.cmap": "viridis",
}

# Colour-blind-safe cycle (Okabe-Ito), in a fixed order so the same series keeps its colour.
COLORS = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000"]

_applied = False


def apply() -> None:
    """Set the report's rcParams once (idempotent)."""
    global _applied
    if _applied:
        return
    from cycler import cycler

    matplotlib.rcParams.update(RC)
    matplotlib.rcParams["axes.prop_cycle"] = cycler(color=COLORS)
    _applied = True


def figure(size: str | tuple[float, float] = "full", nrows: int = 1, ncols: int = 1, **subplot_kw: Any):
    """A (Figure, axes) pair of a page size; axes as from ``Figure.subplots(nrows, ncols)``."""
    apply()
    figsize = SIZES[size] if isinstance(size, str) else tuple(size)
    fig = _MplFigure(figsize=figsize, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=True, **subplot_kw)
    return fig, axes


def save(fig, outdir: str | os.PathLike, name: str) -> str:
    """Write ``fig`` as PNG ``outdir/name`` and return ``name`` (the path relative to outdir)."""
    if not name.endswith(".png"):
        name = name + ".png"
    path = os.path.join(os.fspath(outdir), name)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    return name
