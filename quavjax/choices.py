"""The [choice]s of docs/equations.md in force for a run, stated in words for reports."""

from __future__ import annotations

import numpy as np

from .reference import describe


def _fmt(x):
    a = np.asarray(x)
    if a.ndim == 0:
        return f"{float(a):g}"
    return "[" + ", ".join(f"{float(v):g}" for v in a.reshape(-1)) + "]"


def choices_in_force(params, *, model, law, reference, basis, dt, t_final) -> list[str]:
    """One line per open choice of the paper, with the value this run used."""
    b_c = np.asarray(basis.centres)
    diagonal = bool(np.allclose(b_c, b_c[:, :1]))
    lines = [
        f"Damping K = diag{_fmt(params.K)} kg/s (the paper gives no value; docs/equations.md nominal 0.25 per axis).",
        f"Initial position p0 = {_fmt(params.p0)} m and velocity v0 = {_fmt(params.v0)} m/s "
        "(the paper writes 'υ1(0) = 0.3', 'υ2(0) = 0.5': read as every component).",
        "The paper's 'υr(0) = [0.35, 0.35, 0.35]' contradicts its reference p_r(0) = [0, 5, 0]; "
        "treated as a typo, the stated reference is kept.",
        (f"RBF basis: {basis.size} centres ι_i = c_i·1 (all six components equal), c_i evenly spaced in "
         f"[{b_c[0, 0]:g}, {b_c[-1, 0]:g}], width {float(basis.width):g}" if diagonal else
         f"RBF basis: {basis.size} centres on a grid, width {float(basis.width):g}")
        + "; ϖ_i = exp(−‖χ−ι_i‖²/(2w²)) (2.6).",
        f"Horizon t_f = {t_final:g} s (not given in the paper); fixed-step RK4, dt = {dt:g} s.",
        f"Yaw ψ = {_fmt(params.yaw)} rad (the paper: π/4).",
        f"Model variant: {model} "
        + {
            "intermediary": "(the plant driven by U directly, as the proof assumes).",
            "ideal_attitude": "(attitude from (4.1), realised force R(Θ)e3·u_p: differs from U when Uz ≤ 0).",
            "full": "(attitude dynamics with the appendix's adaptive NN attitude loop and rotor mixing; "
                    "attitude state a unit quaternion, normalised on read, its norm held by λ_q = 10 1/s; "
                    "(5.5)-(5.8) read the ZYX Euler triple nearest the command; at the rotor limits the "
                    "thrust is kept and the roll-pitch, then the yaw torque scaled).",
        }.get(model, ""),
        f"Adaptive law: {law}"
        + (" (the paper's scalar ψ̂, (3.14)-(3.15))." if law == "scalar" else
           f" (comparison weight matrix, Ŵ(0) = 0, Γ = {_fmt(params.Gamma)}, σ = {_fmt(params.sigma)}: "
           "the paper gives no values)."),
        f"Reference: {describe(reference)}.",
    ]
    if model == "full":
        lines.append(
            f"Full model [choices, the paper gives none]: attitude gains κ3 = {_fmt(params.kappa3)}, "
            f"κ4 = {_fmt(params.kappa4)}, γa = {_fmt(params.gamma_a)}, βa = {_fmt(params.beta_a)}, "
            f"ψ̂a(0) = {_fmt(params.psi_a0)}; η_re's derivatives from a second-order command filter "
            f"(ωn = {_fmt(params.cmd_omega)} rad/s, ζ = {_fmt(params.cmd_zeta)}); attitude RBF centres c_i·1 in R⁹ on "
            f"[−9, 9], width 1; rotors b = {_fmt(params.rotor_b)}, d = {_fmt(params.rotor_d)}, l = {_fmt(params.arm)} m, "
            f"ω_max = {_fmt(params.omega_max)}, motor lag τ = {_fmt(params.motor_tau)} s.")
    return lines
