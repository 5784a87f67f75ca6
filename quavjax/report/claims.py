"""The paper's claims section: computation per step of the scalar vs matrix law against the
neuron count, psi_hat vs ||W_hat|| amplitude, NN activity against basis width and centre
placement. Draws; computes nothing new."""

from __future__ import annotations

import numpy as np

from . import style
from .section import Figure, Section, Table


def section(result, outdir) -> Section:
    r = result
    figs, tables = [], []
    c = r.computation
    if c is not None:
        fig, (a1, a2) = style.figure("full", 1, 2)
        for i, law in enumerate(c["laws"]):
            a1.plot(c["counts"], c["s_per_step"][i] * 1e6, "o-", color=style.COLORS[i], label=f"{law} law")
            a2.plot(c["counts"], c["temp_bytes"][i] + c["arg_bytes"][i] + c["out_bytes"][i], "o-",
                    color=style.COLORS[i], label=f"{law} law")
        for a in (a1, a2):
            a.set_xscale("log", base=2)
            a.set_yscale("log")
            a.set_xlabel("neurons P")
            a.legend()
        a1.set_ylabel("wall time per RK4 step [us]")
        a2.set_ylabel("XLA memory of the run [bytes]")
        figs.append(Figure(style.save(fig, outdir, "claims_computation.png"),
                           f"Scalar vs matrix law on {c['config']['device']} (batch {c['config']['batch']}, "
                           f"{c['config']['n_steps']} steps, median of {c['config']['repeats']})."))
        rows = [[int(n), float(f"{c['s_per_step'][0, j] * 1e6:.4g}"), float(f"{c['s_per_step'][1, j] * 1e6:.4g}"),
                 float(f"{c['speedup'][j]:.3g}"), int(c["state_floats"][0, j]), int(c["state_floats"][1, j]),
                 c["flops_per_step"][0, j], c["flops_per_step"][1, j]] for j, n in enumerate(c["counts"])]
        tables.append(Table("Time and size per step: scalar vs matrix law",
                            ["P", "scalar [us/step]", "matrix [us/step]", "matrix/scalar", "scalar state",
                             "matrix state", "scalar flops/step", "matrix flops/step"], rows))
    a = r.amplitude
    if a is not None:
        p = a["paper"]
        fig, (a1, a2) = style.figure("full", 1, 2)
        a1.plot(p["t"], p["psi_hat"], color=style.COLORS[0], label="psi_hat (scalar law)")
        a1.plot(p["t"], np.sqrt(np.maximum(p["psi_hat"], 0)), color=style.COLORS[0], ls=":", label="sqrt(psi_hat)")
        a1.plot(p["t"], p["W_norm"], color=style.COLORS[1], label="||W_hat||_F (matrix law)")
        a1.set_yscale("symlog", linthresh=1e-6)
        a1.set_xlabel("t [s]")
        a1.set_title("paper's case", fontsize=9)
        a1.legend(fontsize=7)
        t = a["table"]
        ok = t["ok"]
        a2.loglog(np.maximum(t["psi_hat_max"][ok], 1e-300), np.maximum(t["W_max"][ok], 1e-300), "o", ms=3,
                  color=style.COLORS[2])
        lim = [np.nanmin(np.r_[t["psi_hat_max"][ok], t["W_max"][ok]].clip(1e-12)),
               np.nanmax(np.r_[t["psi_hat_max"][ok], t["W_max"][ok]])]
        a2.plot(lim, lim, "k:", lw=0.8)
        a2.set_xlabel("max psi_hat")
        a2.set_ylabel("max ||W_hat||_F")
        a2.set_title(f"{int(ok.sum())} samples (row 0: paper)", fontsize=9)
        figs.append(Figure(style.save(fig, outdir, "claims_amplitude.png"),
                           "Adaptive-parameter amplitude: psi_hat (which estimates ||Psi*||^2) against ||W_hat||_F "
                           f"(which estimates Psi*); in the paper's-case run psi_hat(0) = {float(p['psi_hat'][0]):.3g} "
                           f"and ||W_hat(0)||_F = {float(p['W_norm'][0]):.3g}."))
    act = r.activity
    if act is not None:
        fig, ax = style.figure("full")
        med = np.nanmedian(act["nn_mean_rel"], axis=-1)
        for j, (lo, hi) in enumerate(act["placements"]):
            ax.plot(act["widths"], np.maximum(med[:, j], 1e-30), "o-", color=style.COLORS[j % 8],
                    label=f"centres in [{lo:g}, {hi:g}]")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("basis width")
        ax.set_ylabel("time-average gamma psi_hat ||varpi||^2 / kappa2 (median)")
        ax.legend(fontsize=7)
        figs.append(Figure(style.save(fig, outdir, "claims_activity.png"),
                           "How much of the feedback gain the NN term supplies, against basis width and centre "
                           f"placement ({act['config']['count']} diagonal centres; median over the paper's case and "
                           f"{act['config']['n_samples']} draws)."))
        rows = []
        for i, w in enumerate(act["widths"]):
            for j, (lo, hi) in enumerate(act["placements"]):
                rows.append([float(w), f"[{lo:g}, {hi:g}]", float(f"{act['nn_peak_rel'][i, j, 0]:.3g}"),
                             float(f"{act['nn_mean_rel'][i, j, 0]:.3g}"),
                             float(f"{np.nanmedian(act['nn_mean_rel'][i, j]):.3g}"),
                             float(f"{np.nanmedian(act['nn_active_frac'][i, j]):.3g}"),
                             float(f"{act['ultimate_e1'][i, j, 0]:.3g}")])
        tables.append(Table("NN activity per basis (paper's case, and medians over samples)",
                            ["width", "centres", "peak rel (paper)", "mean rel (paper)", "mean rel (median)",
                             "active fraction (median)", "ultimate ||e1|| paper [m]"], rows))
    text = ("The paper claims that training one scalar instead of P x 3 weights cuts computation, with similar "
            "tracking and a smaller adaptive-parameter amplitude. Timings are measured in this analysis run "
            "(not asserted anywhere); both laws evaluate all P basis functions every step.")
    return Section(key="claims", title="The paper's claims, measured", text=text, figures=figs, tables=tables,
                   verdicts=r.verdicts(), data=r.summary())
