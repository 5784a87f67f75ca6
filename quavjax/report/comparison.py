"""The sweep comparison section: one row per job, and a figure of the headline numbers."""

from __future__ import annotations

import math

from . import style
from .section import Figure, Section, Table


def section(jobs: list[dict], columns: list[str], rows: list[list], metrics: list[str], outdir: str) -> Section:
    job_rows = [r for r in rows if r and r[0] != "spread"]
    n_ok = sum(1 for j in jobs if j.get("status") == "COMPLETED")
    text = (f"{len(jobs)} jobs, {n_ok} completed. Each row is one Hydra job (its folder holds its own "
            "report); the last row gives each number's relative spread (max − min)/max|value| across jobs, "
            "so a float32 × float64 or a step-size sweep reads as an agreement check directly.")
    figures = []
    plot = [m for m in metrics if any(isinstance(r[columns.index(m)], (int, float)) for r in job_rows)][:6]
    if plot and len(job_rows) >= 1:
        ncols = 2 if len(plot) > 1 else 1
        nrows = math.ceil(len(plot) / ncols)
        fig, axes = style.figure((style.PAGE_WIDTH, 1.0 + 1.9 * nrows), nrows, ncols)
        axes = list(axes.flat) if hasattr(axes, "flat") else [axes]
        varied = columns[1:columns.index("status")] if "status" in columns else []
        labels = [", ".join(str(r[columns.index(c)]) for c in varied) or str(r[0]) for r in job_rows]
        long_labels = max(len(x) for x in labels) > 8 or len(labels) > 6
        for ax, m in zip(axes, plot):
            vals = [r[columns.index(m)] for r in job_rows]
            vals = [float(v) if isinstance(v, (int, float)) else float("nan") for v in vals]
            ax.bar(range(len(vals)), vals, color=style.COLORS[0])
            ax.set_xticks(range(len(vals)), labels, rotation=35 if long_labels else 0,
                          ha="right" if long_labels else "center", fontsize=7.5 if long_labels else None)
            ax.set_xlabel(", ".join(varied) if varied else "job")
            ax.set_title(m)
            for i, v in enumerate(vals):
                if math.isfinite(v):
                    ax.annotate(f"{v:.3g}", (i, v), ha="center", va="bottom", fontsize=7)
        for ax in axes[len(plot):]:
            ax.set_visible(False)
        figures.append(Figure(style.save(fig, outdir, "sweep_headline.png"),
                              "Headline numbers per job, labelled by the swept values (rows of the comparison table)."))
    legend_cols = [c for c in columns if c not in metrics]
    return Section(
        key="comparison", title="Sweep comparison", text=text,
        tables=[Table("One row per job; " + ", ".join(legend_cols) + " identify it", columns, rows)],
        figures=figures, data={"columns": columns, "rows": rows},
    )
