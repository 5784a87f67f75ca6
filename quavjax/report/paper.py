"""The paper reproduction section: Figures 2-7 of the paper on the configured case, and the
measured facts.

Every sentence is built from the run's results (``analysis.paper.run_paper``): the reference,
gains, model and law named are the ones the run used, and a statement that holds on the
paper's own case (the NN term never acts, the two laws coincide, (4.1) as printed diverges) is
printed only where this run measured it. Numbers are printed with ``num`` (4 significant
digits) so a reader, or a test, can read each back against ``summary.json``."""

from __future__ import annotations

import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .section import Figure, Section, Table

AXES = ("x", "y", "z")
GREEK = {"kappa1": "κ1", "kappa2": "κ2", "gamma": "γ", "beta": "β", "psi0": "ψ̂(0)", "Gamma": "Γ", "sigma": "σ"}
MODEL_WORDS = {
    "intermediary": "intermediary model (U drives the translational plant directly, as the proof assumes)",
    "ideal_attitude": "ideal-attitude model (the attitude of (4.1) realises R(Θ)e3·u_p)",
    "full": "full model (attitude dynamics, the appendix's attitude loop, rotor mixing)",
}


def num(x, digits: int = 4) -> str:
    """A number in a sentence: `digits` significant digits; None as 'n/a'."""
    if x is None:
        return "n/a"
    x = float(x)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def vec(v, digits: int = 4) -> str:
    return "[" + ", ".join(num(x, digits) for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def _val(v) -> str:
    if isinstance(v, (list, tuple)):
        return vec(v)
    if isinstance(v, (int, float)):
        return num(v)
    return str(v)


def describe_reference(d: dict) -> str:
    """Words for quavjax.reference.describe(ref)."""
    k = d.get("kind")
    if k == "helix":
        return (f"helix reference p_r = [{num(d['radius'])} sin({num(d['omega'])}t), "
                f"{num(d['radius'])} cos({num(d['omega'])}t), {num(d['climb'])}t] m")
    if k == "hover":
        return f"hover reference at {vec(d['point'])} m"
    if k == "step":
        return (f"step reference from {vec(d['start'])} m to {vec(d['end'])} m at t = {num(d['t_step'])} s "
                f"(tanh blend, τ = {num(d['tau'])} s)")
    if k == "figure8":
        return (f"figure-eight reference (amplitudes {num(d['ax'])} m, {num(d['ay'])} m, ω = {num(d['omega'])} rad/s, "
                f"height {num(d['height'])} m)")
    return f"{k} reference"


def _difference_words(diffs) -> str:
    out = []
    for d in diffs:
        w = d["what"]
        if w == "reference":
            out.append(f"the {describe_reference(d['value'])} (the paper's: the {describe_reference(d['paper'])})")
        elif w == "model":
            out.append(f"model {d['value']} (the paper's: {d['paper']})")
        elif w == "basis":
            out.append(f"basis of {d['value']['size']} centres, width {num(d['value']['width'])} "
                       f"(the paper's: {d['paper']['size']}, width {num(d['paper']['width'])})")
        else:
            out.append(f"{GREEK.get(w, w)} = {_val(d['value'])} (the paper's case: {_val(d['paper'])})")
    return "; ".join(out)


def _save(fig, outdir, name):
    fig.tight_layout()
    fig.savefig(os.path.join(outdir, name), dpi=110)
    plt.close(fig)
    return name


def _tracking_3d(tr, title, ref_label):
    fig = plt.figure(figsize=(6.4, 5.0))
    ax = fig.add_subplot(projection="3d")
    pr = tr.p - tr.e1  # p_r = p - e1
    fin = np.isfinite(pr).all(1) & np.isfinite(tr.p).all(1)
    if fin.any() and np.ptp(pr[fin], axis=0).max() < 1e-9:  # a fixed point (hover): a line would not show
        ax.scatter(*pr[fin][0], color="k", marker="*", s=90, label=f"{ref_label} $p_r$", zorder=5)
    else:
        ax.plot(*pr[fin].T, "k--", lw=1.2, label=f"{ref_label} $p_r$")
    ax.plot(*tr.p[fin].T, "C0", lw=1.4, label="quadrotor $p$")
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
            seg = y[k:, i]
            seg = seg[np.isfinite(seg)]
            if seg.size < 2:
                continue
            ins = ax.inset_axes([0.55, 0.45, 0.42, 0.45])
            ins.plot(t[k:], y[k:, i], "C%d" % i, lw=1)
            lo, hi = float(seg.min()), float(seg.max())
            if hi - lo < 0.01:  # keep float32 roundoff (~1e-6 m at |p| ~ 20 m) from filling the inset
                mid = 0.5 * (lo + hi)
                ins.set_ylim(mid - 0.005, mid + 0.005)
            ins.tick_params(labelsize=7)
            ins.set_title(f"t ≥ {inset_from:g} s", fontsize=7)
    axs[0].set_title(title)
    axs[-1].set_xlabel("t [s]")
    return fig


def _law_words(law):
    return "the paper's scalar law (3.14)-(3.15)" if law == "scalar" else "the comparison weight-matrix law"


def verdict_lines(result) -> list[str]:
    """The section's verdicts, each from the measured facts of this run."""
    f, p = result.facts, result.params
    law, model = result.law, result.model
    other = "matrix" if law == "scalar" else "scalar"
    fp, fo = f[law], f[other]
    fs, fm = f["scalar"], f["matrix"]
    paper_case = f["is_paper_case"]
    case = "the paper's own case" if paper_case else "this run's case"
    t_f = float(result.scalar.t[-1])
    out = []

    # tracking, and the PD-law offset where the reference is steady
    if fp["diverged"]:
        out.append(f"Tracking ({law} law, {model} model): the run DIVERGES: ‖e1‖ passes 1e3 m or stops being finite "
                   f"at t = {num(fp['blowup_time'])} s.")
    else:
        s = (f"Tracking ({law} law, {model} model): RMS ‖e1‖ over the last 25 % of the {num(t_f)} s run is "
             f"{num(fp['rms_e1_tail'])} m (whole run {num(fp['rms_e1'])} m, peak {num(fp['max_e1'])} m).")
        off = f["steady_offset"]
        axes = [i for i in range(3) if off["steady_axes"][i]]
        if axes:
            names = ", ".join(AXES[i] for i in axes)
            meas = ", ".join(num(off["measured_tail_mean"][i]) for i in axes)
            pred = ", ".join(num(off["predicted"][i]) for i in axes)
            agree = [off["agree"][i] for i in axes]
            s += (f" On the axes where the reference is steady over the last 25 % ({names}) the mean error is "
                  f"({meas}) m against ({pred}) m predicted for the PD law with the NN term off, "
                  f"(wind − g·e3 − K·ṗ_r/m − p̈_r)/(κ1κ2): ")
            if all(agree):
                s += (f"they agree (largest difference {num(max(off['abs_diff'][i] for i in axes))} m).")
            else:
                bad = ", ".join(f"{AXES[i]} by {num(off['abs_diff'][i])} m" for i in axes if not off["agree"][i])
                s += f"they differ ({bad}; more than 5 % + 1e-4 m), so more than the PD law acts there."
        else:
            s += " The reference is not steady over the last 25 % on any axis, so no steady offset is predicted."
        out.append(s)

    # NN activity, measured on both laws
    crit = f["nn_inactive_criterion"]
    s = (f"NN term: its peak is {num(fs['nn_term_peak_over_kappa2'], 3)}·κ2 with the scalar law (γψ̂‖ϖ‖²) and "
         f"{num(fm['nn_term_peak_over_kappa2'], 3)}·κ2 with the matrix law (‖Ŵᵀϖ‖); χ comes within "
         f"{num(fs['min_chi_centre_distance'], 3)} (scalar) and {num(fm['min_chi_centre_distance'], 3)} (matrix) of "
         f"a centre; ψ̂ departs from pure decay ψ̂(0)e^(−βt) by at most {num(f['psi_hat_vs_pure_decay_max_abs'], 3)} "
         f"({num(100 * f['psi_hat_vs_pure_decay_max_rel'], 3)} % of ψ̂(0)).")
    if all(f["nn_inactive"].values()):
        s += (f" So the NN term never acts in this run (both peaks below {num(crit['nn_term_peak_over_kappa2_below'])}·κ2 "
              f"and ψ̂ within {num(100 * crit['psi_hat_vs_pure_decay_rel_below'])} % of pure decay).")
    else:
        acting = [lw for lw, v in f["nn_inactive"].items() if not v]
        s += (f" The NN term acts in this run ({' and '.join(acting)} law above the thresholds of an inactive term: "
              f"peak {num(crit['nn_term_peak_over_kappa2_below'])}·κ2, ψ̂ within "
              f"{num(100 * crit['psi_hat_vs_pure_decay_rel_below'])} % of pure decay).")
    out.append(s)

    # the two laws
    s = (f"Scalar and matrix laws give positions that differ by at most {num(f['scalar_vs_matrix_max_position_diff'], 3)} m. "
         f"Amplitudes: ψ̂ ≤ {num(fs['adapt_max'], 3)}, ‖Ŵ‖_F ≤ {num(fm['adapt_max'], 3)}.")
    if all(f["nn_inactive"].values()):
        s += " With the NN term measured inactive in both, both laws reduce to U = −κ2·e2."
    out.append(s)

    # the vertical demand
    u0 = fp["U0"]
    s = f"U(0) = {vec(u0)} m/s² ({law} law): Uz(0) " + ("< 0, a downward force." if u0[2] < 0 else
                                                        ("= 0." if u0[2] == 0 else "> 0."))
    if fp["Uz_le0_time"] > 0:
        s += (f" Uz ≤ 0 is asked for during {num(fp['Uz_le0_time'])} s of the {num(t_f)} s run "
              f"(last at t = {num(fp['Uz_le0_last_t'])} s)")
    else:
        s += " Uz stays > 0 at every saved step (no downward force is asked for)"
    s += f"; with the {other} law Uz ≤ 0 during {num(fo['Uz_le0_time'])} s."
    out.append(s)

    # the model variants
    fi, fc = f["ideal_attitude"], f["ideal_attitude_uz_min_0"]
    lim = []
    if math.isfinite(float(p.thrust_max)):
        lim.append(f"thrust ≤ {num(float(p.thrust_max))} N")
    if math.isfinite(float(p.tilt_max)):
        lim.append(f"tilt ≤ {num(float(p.tilt_max))} rad")
    lim_txt = f", with {' and '.join(lim)}" if lim else ""
    where = f"On the ideal-attitude model with (4.1) as printed (arctan{lim_txt}; {law} law), {case}"
    if fi["diverged"]:
        s = f"{where} DIVERGES: ‖e1‖ passes 1e3 m at t = {num(fi['blowup_time'])} s."
    else:
        s = (f"{where} stays bounded: max ‖e1‖ {num(fi['max_e1_finite'])} m, final ‖e1‖ {num(fi['e1_final_norm'])} m, "
             f"at most {num(fi['max_position_diff_vs_intermediary'], 3)} m from the intermediary run.")
    if fc["diverged"]:
        s += f" With Uz floored at 0 before (4.1) it DIVERGES too (at t = {num(fc['blowup_time'])} s)."
    else:
        s += (f" With Uz floored at 0 before (4.1) it stays bounded: final ‖e1‖ {num(fc['e1_final_norm'])} m, "
              f"at most {num(fc['max_position_diff_vs_intermediary'], 3)} m from the intermediary run.")
    out.append(s)
    return out


def intro_text(result) -> str:
    f, p = result.facts, result.params
    st = result.settings or {}
    K = np.asarray(p.K).reshape(-1)
    basis = result.basis
    nb = int(np.asarray(basis.centres).shape[0]) if basis is not None else None
    w = float(np.asarray(basis.width)) if basis is not None else None
    other = "matrix" if result.law == "scalar" else "scalar"
    s = (f"The case of this run: the {describe_reference(f['reference'])}, the "
         f"{MODEL_WORDS.get(result.model, result.model + ' model')}, κ1 = {num(float(p.kappa1))}, "
         f"κ2 = {num(float(p.kappa2))}, γ = {num(float(p.gamma))}, β = {num(float(p.beta))}, "
         f"ψ̂(0) = {num(float(p.psi0))}, K = diag{vec(K)} kg/s, m = {num(float(p.m))} kg, "
         f"{nb} RBF centres of width {num(w)}; fixed-step RK4, dt = {num(st.get('dt'))} s"
         + (" (Kahan-compensated)" if st.get("compensated") else "")
         + f", t_f = {num(st.get('t_final'))} s. ")
    if f["is_paper_case"]:
        s += "These are the paper's Section 4 values (with the [choice]s below where the paper gives none). "
    else:
        s += ("This is **not** the paper's Section 4 case: it differs in "
              + _difference_words(f["differences_from_paper_case"]) + ". ")
    s += (f"The configured law is the {result.law} law ({_law_words(result.law)}): Figures 2-4 and the model "
          f"variants show it; the {other} law runs beside it for Figures 5-7. Every number below is measured by "
          "this run.")
    return s


def section(result, outdir) -> Section:
    """Figures 2-7 and the measured facts of the run's case (`analysis.paper.run_paper`)."""
    os.makedirs(outdir, exist_ok=True)
    f = result.facts
    law, model = result.law, result.model
    other = "matrix" if law == "scalar" else "scalar"
    prim, oth, s_tr, m_tr = result.primary, result.other, result.scalar, result.matrix
    ref_kind = f["reference"].get("kind", "?")
    fp = f[law]
    figs = []
    t_in = min(5.0, 0.5 * float(prim.t[-1]))  # start of the steady-state insets
    name = _save(_tracking_3d(prim, f"Fig. 2: position tracking, {law} law, {ref_kind} reference", ref_kind),
                 outdir, "fig2_tracking.png")
    figs.append(Figure(name, f"Figure 2: 3-D position against the {describe_reference(f['reference'])} "
                             f"({law} law, {model} model)."))
    name = _save(_per_axis(prim.t, prim.e1, "$e_{{1,{}}}$ [m]", f"Fig. 3: tracking error $e_1 = p - p_r$ ({law} law)",
                           inset_from=t_in), outdir, "fig3_e1.png")
    figs.append(Figure(name, f"Figure 3: e1(t) per axis ({law} law); the insets show t ≥ {t_in:g} s; the mean error "
                             f"over the last 25 % is {vec(fp['e1_tail_mean'])} m."))
    name = _save(_per_axis(prim.t, prim.e2, "$e_{{2,{}}}$ [m/s]",
                           f"Fig. 4: second backstepping error $e_2 = v - \\alpha_e$ ({law} law)", inset_from=t_in),
                 outdir, "fig4_e2.png")
    figs.append(Figure(name, f"Figure 4: e2(t) per axis ({law} law)."))

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(s_tr.t, np.maximum(s_tr.psi_hat, 1e-30), "C0", lw=1.6, label="$\\hat\\psi(t)$ simulated")
    ax.plot(s_tr.t, float(result.params.psi0) * np.exp(-float(result.params.beta) * s_tr.t), "k:", lw=1.2,
            label="$\\hat\\psi(0)e^{-\\beta t}$ (NN term off)")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$\\hat\\psi$")
    ax.set_title("Fig. 5: the scalar adaptive parameter (scalar-law run)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    figs.append(Figure(_save(fig, outdir, "fig5_psi_hat.png"),
                       f"Figure 5: ψ̂(t) of the scalar-law run (log scale) against pure decay ψ̂(0)e^(−βt); in this "
                       f"run they differ by at most {num(f['psi_hat_vs_pure_decay_max_abs'], 3)} "
                       f"({num(100 * f['psi_hat_vs_pure_decay_max_rel'], 3)} % of ψ̂(0))."))

    name = _save(_tracking_3d(oth, f"Fig. 6: position tracking, {other} law, {ref_kind} reference", ref_kind),
                 outdir, "fig6_tracking_matrix.png")
    figs.append(Figure(name, f"Figure 6: tracking with the {other} law ({model} model)"
                             + (", Ŵ(0) = 0, σ-modification." if other == "matrix" else ".")))

    fig, axs = plt.subplots(1, 2, figsize=(9.0, 3.6))
    W = m_tr.W.reshape(len(m_tr.t), -1)
    axs[0].plot(m_tr.t, W, lw=0.8)
    axs[0].set_title(f"Fig. 7: the {W.shape[1]} weights $\\hat W_{{ij}}(t)$")
    axs[0].set_xlabel("t [s]")
    axs[0].set_ylabel("$\\hat W_{ij}$")
    axs[0].grid(alpha=0.3)
    axs[1].plot(m_tr.t, np.maximum(m_tr.adapt_norm, 1e-30), "C1", label="$\\|\\hat W\\|_F$ (matrix law)")
    axs[1].plot(s_tr.t, np.maximum(s_tr.adapt_norm, 1e-30), "C0", label="$\\hat\\psi$ (scalar law)")
    axs[1].set_yscale("log")
    axs[1].set_xlabel("t [s]")
    axs[1].set_title("adaptive-parameter amplitude")
    axs[1].legend()
    axs[1].grid(alpha=0.3, which="both")
    P = int(m_tr.W.shape[1])
    figs.append(Figure(_save(fig, outdir, "fig7_weights_matrix.png"),
                       f"Figure 7: the matrix law's weights (Ŵ ∈ R^{{{P}×3}}), and its amplitude ‖Ŵ‖_F beside ψ̂ "
                       f"(largest: ‖Ŵ‖_F {num(f['matrix']['adapt_max'], 3)}, ψ̂ {num(f['scalar']['adapt_max'], 3)})."))

    fig, ax = plt.subplots(figsize=(6.4, 3.6))

    def en(tr):
        e = np.linalg.norm(tr.e1, axis=1)
        return np.where(np.isfinite(e) & (e > 0), e, np.nan)

    base = result.intermediary if result.intermediary is not None else prim
    ax.semilogy(base.t, en(base), "C0", label=f"intermediary (the proof's plant), {law} law")
    if model == "full":
        ax.semilogy(prim.t, en(prim), "C4", label=f"full model, {law} law")
    ax.semilogy(result.ideal.t, en(result.ideal), "C3", label="ideal attitude, (4.1) as printed")
    ax.semilogy(result.ideal_clamped.t, en(result.ideal_clamped), "C2--", label="ideal attitude, $U_z$ floored at 0")
    ax.set_ylim(1e-3, 1e6)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$\\|e_1\\|$ [m]")
    ax.set_title(f"Model variants on this run's case ({law} law)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    figs.append(Figure(_save(fig, outdir, "fig_variants.png"),
                       f"Beyond the paper: the {law} law on the intermediary plant and when the attitude of (4.1) "
                       "realises U (ideal attitude), as printed and with Uz floored at 0."))

    fs, fm = f["scalar"], f["matrix"]
    ax3 = vec
    rows = [
        ["e1 at t_f [m] (x, y, z)", ax3(fs["e1_final"]), ax3(fm["e1_final"])],
        ["mean e1 over last 25 % [m]", ax3(fs["e1_tail_mean"]), ax3(fm["e1_tail_mean"])],
        ["RMS ‖e1‖, whole run [m]", num(fs["rms_e1"]), num(fm["rms_e1"])],
        ["RMS ‖e1‖, last 25 % [m]", num(fs["rms_e1_tail"]), num(fm["rms_e1_tail"])],
        ["adaptive parameter at t_f (ψ̂ or ‖Ŵ‖_F)", num(fs["adapt_final"], 3), num(fm["adapt_final"], 3)],
        ["largest adaptive amplitude", num(fs["adapt_max"], 3), num(fm["adapt_max"], 3)],
        ["peak NN term / κ2 (γψ̂‖ϖ‖² or ‖Ŵᵀϖ‖)", num(fs["nn_term_peak_over_kappa2"], 3), num(fm["nn_term_peak_over_kappa2"], 3)],
        ["max ‖ϖ‖²", num(fs["S_max"], 3), num(fm["S_max"], 3)],
        ["closest approach of χ to a centre", num(fs["min_chi_centre_distance"]), num(fm["min_chi_centre_distance"])],
        ["U(0) [m/s²]", ax3(fs["U0"]), ax3(fm["U0"])],
        ["time with Uz ≤ 0 asked for [s]", num(fs["Uz_le0_time"]), num(fm["Uz_le0_time"])],
        ["max thrust u_p [N]", num(fs["max_thrust"]), num(fm["max_thrust"])],
        ["L2(0), L2(t_f)", f"{num(fs['L2_0'], 5)}, {num(fs['L2_final'], 3)}", f"{num(fm['L2_0'], 5)}, {num(fm['L2_final'], 3)}"],
        ["diverged (‖e1‖ > 1e3 m or non-finite)", "yes" if fs["diverged"] else "no", "yes" if fm["diverged"] else "no"],
    ]
    mark = {"scalar": " (configured)" if law == "scalar" else "", "matrix": " (configured)" if law == "matrix" else ""}
    table = Table(f"Measured on this run's case ({model} model, {ref_kind} reference)",
                  ["quantity", f"scalar law (the paper's){mark['scalar']}", f"matrix law (comparison){mark['matrix']}"],
                  rows)

    verdicts = verdict_lines(result)
    text = intro_text(result) + ("\n\nChoices in force (docs/equations.md [choice]):\n\n"
                                 + "\n".join(f"- {c}" for c in result.choices))
    return Section("paper", "Paper reproduction (Section 4, Figures 2-7)", text, figs, [table], verdicts,
                   data={"facts": f, "choices": result.choices, "law": law, "model": model,
                         "settings": result.settings})
