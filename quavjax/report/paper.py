"""The paper reproduction section: Figures 2-7 of the paper, and the measured facts."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .section import Figure, Section, Table

AXES = ("x", "y", "z")


def _save(fig, outdir, name):
    fig.tight_layout()
    fig.savefig(os.path.join(outdir, name), dpi=110)
    plt.close(fig)
    return name


def _tracking_3d(tr, title):
    fig = plt.figure(figsize=(6.4, 5.0))
    ax = fig.add_subplot(projection="3d")
    pr = tr.p - tr.e1  # p_r = p - e1
    ax.plot(*pr.T, "k--", lw=1.2, label="reference $p_r$")
    ax.plot(*tr.p.T, "C0", lw=1.4, label="quadrotor $p$")
    ax.scatter(*tr.p[0], color="C3", s=20, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax.legend(loc="upper left")
    return fig


def _per_axis(t, y, ylabel, title, inset_from=None):
    fig, axs = plt.subplots(3, 1, figsize=(6.4, 5.6), sharex=True)
    for i, ax in enumerate(axs):
        ax.plot(t, y[:, i], "C%d" % i, lw=1.2)
        ax.set_ylabel(ylabel.format(AXES[i]))
        ax.grid(alpha=0.3)
        if inset_from is not None:
            k = np.searchsorted(t, inset_from)
            ins = ax.inset_axes([0.55, 0.45, 0.42, 0.45])
            ins.plot(t[k:], y[k:, i], "C%d" % i, lw=1)
            lo, hi = float(y[k:, i].min()), float(y[k:, i].max())
            if hi - lo < 0.01:  # keep float32 roundoff (~1e-6 m at |p| ~ 20 m) from filling the inset
                mid = 0.5 * (lo + hi)
                ins.set_ylim(mid - 0.005, mid + 0.005)
            ins.tick_params(labelsize=7)
            ins.set_title(f"t ≥ {inset_from:g} s", fontsize=7)
    axs[0].set_title(title)
    axs[-1].set_xlabel("t [s]")
    return fig


def section(result, outdir) -> Section:
    """Figures 2-7 and the measured facts of the paper's case (`analysis.paper.run_paper`)."""
    os.makedirs(outdir, exist_ok=True)
    s, mtx, f = result.scalar, result.matrix, result.facts
    figs = []
    t_in = min(5.0, 0.5 * float(s.t[-1]))  # start of the steady-state insets
    name = _save(_tracking_3d(s, "Fig. 2: position tracking, scalar law (3.14)-(3.15)"), outdir, "fig2_tracking.png")
    figs.append(Figure(name, "Figure 2: 3-D position against the helix reference (scalar law)."))
    name = _save(_per_axis(s.t, s.e1, "$e_{{1,{}}}$ [m]", "Fig. 3: tracking error $e_1 = p - p_r$", inset_from=t_in), outdir, "fig3_e1.png")
    figs.append(Figure(name, f"Figure 3: e1(t) per axis; the insets show t ≥ {t_in:g} s (z carries the gravity offset)."))
    name = _save(_per_axis(s.t, s.e2, "$e_{{2,{}}}$ [m/s]", "Fig. 4: second backstepping error $e_2 = v - \\alpha_e$", inset_from=t_in), outdir, "fig4_e2.png")
    figs.append(Figure(name, "Figure 4: e2(t) per axis."))

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(s.t, s.psi_hat, "C0", lw=1.6, label="$\\hat\\psi(t)$ simulated")
    ax.plot(s.t, float(result.params.psi0) * np.exp(-float(result.params.beta) * s.t), "k:", lw=1.2,
            label="$\\hat\\psi(0)e^{-\\beta t}$ (NN term off)")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$\\hat\\psi$")
    ax.set_title("Fig. 5: the scalar adaptive parameter")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    figs.append(Figure(_save(fig, outdir, "fig5_psi_hat.png"),
                       "Figure 5: ψ̂(t) (log scale) against pure decay ψ̂(0)e^(−βt): they coincide when the NN input stays far from every centre."))

    name = _save(_tracking_3d(mtx, "Fig. 6: position tracking, comparison weight-matrix law"), outdir, "fig6_tracking_matrix.png")
    figs.append(Figure(name, "Figure 6: tracking with the comparison law (Ŵ ∈ R^{16×3}, σ-modification)."))

    fig, axs = plt.subplots(1, 2, figsize=(9.0, 3.6))
    W = mtx.W.reshape(len(mtx.t), -1)
    axs[0].plot(mtx.t, W, lw=0.8)
    axs[0].set_title("Fig. 7: the 48 weights $\\hat W_{ij}(t)$")
    axs[0].set_xlabel("t [s]")
    axs[0].set_ylabel("$\\hat W_{ij}$")
    axs[0].grid(alpha=0.3)
    axs[1].plot(mtx.t, np.maximum(mtx.adapt_norm, 1e-30), "C1", label="$\\|\\hat W\\|_F$ (matrix law)")
    axs[1].plot(s.t, np.maximum(s.psi_hat, 1e-30), "C0", label="$\\hat\\psi$ (scalar law)")
    axs[1].set_yscale("log")
    axs[1].set_xlabel("t [s]")
    axs[1].set_title("adaptive-parameter amplitude")
    axs[1].legend()
    axs[1].grid(alpha=0.3, which="both")
    figs.append(Figure(_save(fig, outdir, "fig7_weights_matrix.png"),
                       "Figure 7: the comparison law's weights, and its amplitude ‖Ŵ‖_F beside ψ̂ (Figure 5 against Figure 7)."))

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    e_i = np.linalg.norm(result.ideal.e1, axis=1)
    e_c = np.linalg.norm(result.ideal_clamped.e1, axis=1)
    ax.semilogy(s.t, np.linalg.norm(s.e1, axis=1), "C0", label="intermediary (the proof's plant)")
    ax.semilogy(result.ideal.t, np.where(np.isfinite(e_i), e_i, np.nan), "C3", label="ideal attitude, (4.1) as printed")
    ax.semilogy(result.ideal_clamped.t, e_c, "C2--", label="ideal attitude, $U_z$ floored at 0")
    ax.set_ylim(1e-3, 1e6)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$\\|e_1\\|$ [m]")
    ax.set_title("Model variants on the paper's case")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    figs.append(Figure(_save(fig, outdir, "fig_variants.png"),
                       "Beyond the paper: the same controller when the attitude of (4.1) realises U (ideal attitude)."))

    fs, fm = f["scalar"], f["matrix"]
    ax3 = lambda v: ", ".join(f"{x:+.4f}" for x in v)
    rows = [
        ["e1 at t_f [m] (x, y, z)", ax3(fs["e1_final"]), ax3(fm["e1_final"])],
        ["mean e1 over last 25 % [m]", ax3(fs["e1_tail_mean"]), ax3(fm["e1_tail_mean"])],
        ["RMS ‖e1‖, whole run [m]", f"{fs['rms_e1']:.4g}", f"{fm['rms_e1']:.4g}"],
        ["RMS ‖e1‖, last 25 % [m]", f"{fs['rms_e1_tail']:.4g}", f"{fm['rms_e1_tail']:.4g}"],
        ["adaptive parameter at t_f (ψ̂ or ‖Ŵ‖_F)", f"{fs['adapt_final']:.3g}", f"{fm['adapt_final']:.3g}"],
        ["largest adaptive amplitude", f"{fs['adapt_max']:.3g}", f"{fm['adapt_max']:.3g}"],
        ["peak NN term / κ2 (γψ̂‖ϖ‖² or ‖Ŵᵀϖ‖)", f"{fs['nn_term_peak_over_kappa2']:.3g}", f"{fm['nn_term_peak_over_kappa2']:.3g}"],
        ["max ‖ϖ‖²", f"{fs['S_max']:.3g}", f"{fm['S_max']:.3g}"],
        ["closest approach of χ to a centre", f"{fs['min_chi_centre_distance']:.3f}", f"{fm['min_chi_centre_distance']:.3f}"],
        ["U(0) [m/s²]", ax3(fs["U0"]), ax3(fm["U0"])],
        ["time with Uz ≤ 0 asked for [s]", f"{fs['Uz_le0_time']:.3f}", f"{fm['Uz_le0_time']:.3f}"],
        ["max thrust u_p [N]", f"{fs['max_thrust']:.4g}", f"{fm['max_thrust']:.4g}"],
        ["L2(0), L2(t_f)", f"{fs['L2_0']:.5g}, {fs['L2_final']:.3g}", f"{fm['L2_0']:.5g}, {fm['L2_final']:.3g}"],
    ]
    table = Table("Measured on the paper's case (intermediary model)", ["quantity", "scalar law (paper)", "matrix law (comparison)"], rows)

    fi, fc = f["ideal_attitude"], f["ideal_attitude_uz_min_0"]
    verdicts = [
        f"Tracking: the steady z error is {fs['e1_tail_mean'][2]:+.4f} m against the prediction of the PD law with the NN term off "
        f"−(g + Kz·ż_r/m)/(κ1κ2) = {f['gravity_offset_prediction_z']:+.4f} m; RMS ‖e1‖ over the last 25 % is {fs['rms_e1_tail']:.3g} m.",
        f"The NN term never acts on the paper's case: its peak is {fs['nn_term_peak_over_kappa2']:.2g}·κ2, because χ stays "
        f"at least {fs['min_chi_centre_distance']:.2f} from every centre; ψ̂ follows pure decay ψ̂(0)e^(−βt) to "
        f"{f['psi_hat_vs_pure_decay_max_abs']:.1g}.",
        f"Scalar and matrix laws give positions that differ by at most {f['scalar_vs_matrix_max_position_diff']:.2g} m: "
        f"with an inactive basis both reduce to U = −κ2·e2. Amplitudes: ψ̂ ≤ {fs['adapt_max']:.3g}, ‖Ŵ‖_F ≤ {fm['adapt_max']:.3g}.",
        f"U(0) = [{ax3(fs['U0'])}] m/s² asks for Uz < 0 (downward force) for {fs['Uz_le0_time']:.3f} s.",
        ("On the ideal-attitude variant, with (4.1) as printed (arctan), the paper's own case DIVERGES: ‖e1‖ passes "
         f"1e3 m at t = {fi['blowup_time']:.3f} s." if fi["diverged"] else
         f"On the ideal-attitude variant with (4.1) as printed the run stays bounded (max ‖e1‖ {fi['max_e1_finite']:.3g} m).")
        + (" With Uz floored at 0 before (4.1) it tracks: final ‖e1‖ "
           f"{fc['e1_final_norm']:.3g} m, at most {fc['max_position_diff_vs_intermediary']:.3g} m from the intermediary run."
           if not fc["diverged"] else " With Uz floored at 0 it diverges too."),
    ]
    text = (
        "The paper's Section 4 case: helix reference, κ1 = 18, κ2 = 12, γ = 3, β = 2, ψ̂(0) = 0.6, "
        "16 RBF nodes, solved with fixed-step RK4. Every number below is measured by this run.\n\n"
        "Choices in force (docs/equations.md [choice]):\n\n" + "\n".join(f"- {c}" for c in result.choices)
    )
    return Section("paper", "Paper reproduction (Section 4, Figures 2-7)", text, figs, [table], verdicts,
                   data={"facts": f, "choices": result.choices})
