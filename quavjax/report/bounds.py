"""Bound-check section (Theorem 1): L2 against the envelope (3.27) for chosen samples, the
L2/envelope ratios and the conservatism of the ultimate bound c/a, the constants per Psi choice,
verdicts with Clopper-Pearson intervals. Draws; computes nothing new."""

from __future__ import annotations

import math

import numpy as np

from . import style
from .section import Figure, Section, Table


def _g(x, nd=4):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(x):
        return "n/a" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return float(f"{x:.{nd}g}")


def section(result, outdir) -> Section:
    r = result
    figs = []
    ch = r.choices

    # 1. L2 and its envelope for the traced samples (and counterexamples), log y
    traces = list(r.traces) + [ce["trace"] for ce in r.counterexamples if "trace" in ce]
    if traces:
        nplot = min(len(traces), 4)
        fig, axes = style.figure("tall", nplot, 1, sharex=True)
        axes = np.atleast_1d(axes)
        for ax, tr in zip(axes, traces[:nplot]):
            for j, name in enumerate(tr["choices"]):
                col = style.COLORS[j % len(style.COLORS)]
                ax.plot(tr["t"], tr["L2"][j], color=col, lw=1.2, label=f"L2, Psi={name}")
                if np.isfinite(tr["envelope"][j]).any():
                    ax.plot(tr["t"], tr["envelope"][j], color=col, ls="--", lw=1.0, label=f"envelope (3.27), Psi={name}")
            ax.set_yscale("log")
            a = tr["a"]
            ax.set_title(f"sample {tr['sample']}: a = {a:.3g}" + ("" if a > 0 else " (a <= 0: no bound)"))
            ax.set_ylabel("L2")
        axes[0].legend(fontsize=7, ncol=2)
        axes[-1].set_xlabel("t [s]")
        figs.append(Figure(style.save(fig, outdir, "bound_envelope.png"),
                           "L2(t) (solid) against the envelope e^{-at} L2(0) + (c/a)(1 - e^{-at}) (dashed), per Psi "
                           "choice, log scale. The envelope's plateau c/a sits orders of magnitude above L2."))

    # 2. histograms: max L2/envelope after t=0, and tail-max L2 over c/a
    t = r.table
    has = t["bound_exists"] & t["finite"]
    if has.any():
        fig, (a1, a2) = style.figure("full", 1, 2)
        for j, name in enumerate(ch):
            ratio = np.asarray(t["max_L2_over_envelope"][:, j])[has]
            cons = (np.asarray(t["ultimate_L2"][:, j]) / np.asarray(t["c_over_a"][:, j]))[has]
            ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
            cons = cons[np.isfinite(cons) & (cons > 0)]
            col = style.COLORS[j % len(style.COLORS)]
            if ratio.size:
                a1.hist(ratio, bins=min(40, max(5, ratio.size)), histtype="step", color=col, label=name)
            if cons.size:
                a2.hist(np.log10(cons), bins=min(40, max(5, cons.size)), histtype="step", color=col, label=name)
        a1.axvline(1.0, color="k", lw=0.8, ls=":")
        a1.set_xlabel("max over t > 0 of L2 / envelope")
        a1.set_ylabel("samples")
        a1.legend(title="Psi")
        a2.axvline(0.0, color="k", lw=0.8, ls=":")
        a2.set_xlabel("log10( tail max L2 / (c/a) )")
        a2.set_title("conservatism of c/a", fontsize=9)
        figs.append(Figure(style.save(fig, outdir, "bound_ratios.png"),
                           "Left: the largest L2/envelope after t = 0 per sample (1 = the bound is reached). "
                           "Right: the tail's largest L2 against the ultimate bound c/a, log10 (0 = tight)."))

    # tables
    rows = []
    n = r.n
    for j, name in enumerate(ch):
        def med(k):
            v = np.asarray(t[k][:, j] if np.ndim(t[k]) == 2 else t[k], float)[has] if has.any() else np.array([np.nan])
            return _g(np.nanmedian(v)) if v.size else "n/a"
        rows.append([name, med("a"), med("c"), med("c_over_a"), med("psi_star"), med("sup_eps"), med("L2_0"),
                     med("L2_final"), med("max_L2_over_envelope"), med("c_env_needed"), med("ultimate_e1"),
                     med("e1_bound")])
    cap = ("Constants and checks per Psi choice" + (" (the single sample)" if n == 1 else
                                                   f" (medians over the {int(has.sum())} of {n} samples with a bound)"))
    tables = [Table(cap, ["Psi", "a", "c", "c/a", "psi*", "sup||eps||", "L2(0)", "L2(t_f)", "max L2/env",
                          "c needed by envelope", "ultimate ||e1|| [m]", "sqrt(2c/a) [m]"], rows)]
    if r.counterexamples:
        tables.append(Table("Counterexamples (a sample and Psi choice where a check failed)",
                            ["sample", "Psi", "failed", "a", "c", "max(dL2/dt + a L2)", "at t", "c needed by envelope"],
                            [[ce["sample"], ce["choice"], ", ".join(ce["failed"]), _g(ce["a"]), _g(ce["c"]),
                              _g(ce["max_r"]), _g(ce["t_max_r"]), _g(ce["c_env_needed"])]
                             for ce in r.counterexamples[:50]]))
    cfg = r.config
    text = (
        f"Theorem 1 checked on {n} sample(s), model `{cfg['model']}`, t_f = {cfg['t_final']} s, dt = {cfg['dt']} "
        f"({cfg['dtype']}). Omega = {'the chi visited by each run (every integration step)' if cfg['omega'] == 'visited' else cfg['omega']}. "
        "dL2/dt is evaluated exactly (forward-mode derivative along the closed-loop rate) at every "
        "integrator state; the inequality (3.26) holds at every step iff max(dL2/dt + a L2) <= c, and the "
        "envelope (3.27) holds iff the smallest c it needs is <= c. "
        "The running L2/envelope ratio uses c from the decimated Omega of pass 1 (<= the final c), so it "
        "is an upper bound on the ratio with the final c."
        + ("" if cfg.get("theorem_covers_model", True) else
           " The proof covers the intermediary model only: for this model violations are findings, not "
           "contradictions of the theorem.")
    )
    verdicts = [r.verdict(name) for name in ch]
    if r.counterexamples:
        verdicts.append(f"{len(r.counterexamples)} counterexample(s) recorded (sample, Psi choice); first: sample "
                        f"{r.counterexamples[0]['sample']}, Psi={r.counterexamples[0]['choice']}, failed "
                        f"{', '.join(r.counterexamples[0]['failed'])}.")
    else:
        verdicts.append("No counterexample: every check held on every sample with a bound.")
    return Section(key="bound_check", title="Theorem 1: the SGUUB bound against simulation", text=text,
                   figures=figs, tables=tables, verdicts=verdicts, data=r.summary())
