"""The nominal-run section: one closed loop with the configured model, law, reference and
basis (what a sweep over structural choices compares), and its measured facts."""

from __future__ import annotations

import numpy as np

from . import style
from .section import Figure, Section, Table


def section(result: dict, outdir: str) -> Section:
    """result: {"trajectory": Trajectory (NumPy), "facts": dict, "settings": dict}."""
    tr, f, st = result["trajectory"], result["facts"], result["settings"]
    tag = f"{st['model']}, {st['law']} law, {st['reference']} reference, basis width {st['basis_width']:g}"
    e1n = np.linalg.norm(tr.e1, axis=1)
    fig, axes = style.figure("tall", 3, 1, sharex=True)
    finite = np.isfinite(e1n)
    axes[0].semilogy(tr.t[finite], np.maximum(e1n[finite], 1e-12), color=style.COLORS[0])
    axes[0].set_ylabel("‖e1‖ [m]")
    axes[0].set_title(f"Nominal run: {tag}")
    axes[1].plot(tr.t, tr.thrust, color=style.COLORS[1])
    axes[1].set_ylabel("thrust u_p [N]")
    axes[2].plot(tr.t, tr.adapt_norm, color=style.COLORS[2], label="ψ̂ or ‖Ŵ‖_F")
    axes[2].plot(tr.t, tr.nn_term, color=style.COLORS[3], ls="--", label="NN term")
    axes[2].set_ylabel("adaptive part")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(loc="upper right")
    name = style.save(fig, outdir, "nominal_run.png")
    keys = [("rms_e1", "RMS ‖e1‖ [m]"), ("rms_e1_tail", "RMS ‖e1‖, last 25 % [m]"), ("max_e1", "max ‖e1‖ [m]"),
            ("max_thrust", "max thrust [N]"), ("Uz_le0_time", "time with Uz ≤ 0 [s]"),
            ("adapt_max", "max ψ̂ / ‖Ŵ‖_F"), ("nn_term_peak_over_kappa2", "peak NN term / κ2")]
    rows = [[label, f.get(k)] for k, label in keys if k in f]
    diverged = not bool(np.all(np.isfinite(tr.p))) or bool(np.nanmax(e1n) > 1e3)
    verdicts = []
    if diverged:
        verdicts.append(f"The nominal run ({tag}) DIVERGES (‖e1‖ beyond 1e3 m or non-finite).")
    else:
        verdicts.append(
            f"The nominal run ({tag}) tracks with RMS ‖e1‖ {f['rms_e1_tail']:.3g} m over the last 25 % of "
            f"the horizon (peak {f['max_e1']:.3g} m)."
        )
    text = (f"One closed loop with the configured settings ({tag}; dt = {st['dt']:g} s over {st['t_final']:g} s, "
            f"{st['dtype']}). The paper reproduction section, when present, runs both laws on this case and its "
            "model variants (intermediary, ideal attitude as printed and with Uz floored at 0).")
    data = {k: f.get(k) for k, _ in keys if k in f}
    data["diverged"] = diverged
    data["settings"] = st
    return Section(key="nominal", title="Nominal run", text=text,
                   figures=[Figure(name, f"‖e1‖, thrust and the adaptive part over time ({tag}).")],
                   tables=[Table("Measured on the nominal run", ["quantity", "value"], rows)],
                   verdicts=verdicts, data=data)
