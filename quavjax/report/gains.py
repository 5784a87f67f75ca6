"""Gain-condition section: the empirical (kappa1, kappa2) map of tracks / bounded / diverged runs
beside Theorem 1's sufficient region kappa1 > 1/2, kappa2 > 1, per scenario, with rates and
Clopper-Pearson intervals. Draws; computes nothing new."""

from __future__ import annotations

import numpy as np

from . import style
from .section import Figure, Section, Table

_MARK = {"tracks": ("o", 2), "bounded": ("s", 4), "diverged": ("x", 1)}


def section(result, outdir) -> Section:
    results = result if isinstance(result, (list, tuple)) else [result]
    figs, tables, verdicts, data = [], [], [], {}
    for r in results:
        t = r.table
        fig, ax = style.figure("square")
        for cls, (mk, ci) in _MARK.items():
            m = t["cls"] == cls
            if m.any():
                ax.scatter(t["kappa1"][m], t["kappa2"][m], s=9, marker=mk, color=style.COLORS[ci],
                           label=f"{cls} ({int(m.sum())})", linewidths=0.8)
        k1lo, k1hi = r.config["kappa1_range"]
        k2lo, k2hi = r.config["kappa2_range"]
        ax.fill_between([0.5, max(k1hi, 0.5)], 1.0, max(k2hi, 1.0), color="0.85", zorder=0,
                        label="theorem's region k1 > 1/2, k2 > 1")
        ax.axvline(0.5, color="k", lw=0.8, ls="--")
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xlabel("kappa1")
        ax.set_ylabel("kappa2")
        ax.set_title(r.name, fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        key = "".join(c if c.isalnum() else "_" for c in r.name)[:40]
        figs.append(Figure(style.save(fig, outdir, f"gain_map_{key}.png"),
                           f"{r.name}: each run at its (kappa1, kappa2), classified by its ultimate ||e1|| "
                           f"(tracks <= {r.config['track_tol']} m; diverged: non-finite, > {r.config['diverge_e1']} m "
                           f"perturbations growing faster than {r.config.get('rate_tol', 0):g} 1/s, or drifting); "
                           "grey: the theorem's sufficient region."))
        rates = r.rates()
        rows = []
        for region, d in rates.items():
            if region == "linear test agrees" or not d.get("n"):
                continue
            rows.append([region, d["n"]] + [f"{d[c]['k']} ({d[c]['lo']:.3g} .. {d[c]['hi']:.3g})"
                                            for c in ("tracks", "bounded", "diverged")])
        tables.append(Table(f"{r.name}: runs per class, with {100 * r.level:g} % Clopper-Pearson intervals on the rate",
                            ["region", "n", "tracks", "bounded", "diverged"], rows))
        if "growth_rate" in t:
            tables.append(_growth_table(r))
        verdicts.extend(r.verdicts())
        data[r.name] = r.summary()
    text = ("kappa1 and kappa2 are drawn uniformly across and below the theorem's region, with damping K, mass "
            "and initial conditions drawn too. With the NN term negligible U = -kappa2 e2 is a PD law whose "
            "error dynamics are stable per axis iff kappa1 > 0 and kappa2 + K_i/m > 0 (trace -(kappa2 + K/m), "
            "determinant kappa1 kappa2): the theorem's conditions are sufficient, not necessary, and negative "
            "damping or actuator limits are where the loop can break. 'Tracks' is judged against a fixed "
            "tolerance: with gains of order 1 the gravity offset g/(kappa1 kappa2) alone exceeds it.\n\n"
            + _GROWTH_TEXT)
    return Section(key="gain_conditions", title="Gain conditions kappa1 > 1/2, kappa2 > 1: needed or not?",
                   text=text, figures=figs, tables=tables, verdicts=verdicts, data=data)


_GROWTH_TEXT = (
    "**How 'diverged' is decided.** A run is diverged if it blows up or goes non-finite, if its ultimate ||e1|| "
    "exceeds diverge_e1, if perturbations of it grow (growth_rate > rate_tol), or if ||e1|| doubles from one "
    "quarter of the horizon to the next while growth_rate >= -rate_tol (a drift). growth_rate is "
    "(1/tau) log rho(Phi), the spectral radius of the tangent propagator Phi of the integrator's step over the "
    "window [rate_start T, T] (tau its length), carried by jvps of the step in the same scan "
    "(quavjax.mc.metrics.GrowthRate): it measures how perturbations grow, so the gravity offset that hid slow "
    "instabilities from a size test (issue 13: draws with max Re lambda up to 0.147 1/s were 'bounded') does "
    "not enter it. What was checked (benchmarks/growth_verdict.py, float32): with the NN term off "
    "(gamma = 1e-9; the loop is then linear and its eigenvalues are the truth), on 2000 draws with K in "
    "[-3, 1] holding a hover point for 30 s, |growth_rate - max Re lambda| stays at rounding level "
    "(a few 1e-6 1/s) for windows from 1 s to 15 s, so the verdict misses no draw with max Re lambda > rate_tol "
    "and calls none with max Re lambda < -rate_tol diverged by the rate; the 'linear test disagrees' count of "
    "such a run counts only draws within +-rate_tol of neutral. Limits: a rate within +-rate_tol "
    "(1e-4 1/s by default, an e-folding time of 1e4 s) is not resolved; with the NN active or with attitude "
    "models the rate is that of the run's own linearisation over the window, which settles to an attracting "
    "equilibrium's max Re lambda (the NN holds some PD-unstable draws bounded, and those read negative) but "
    "carries an error of order log(transient gain) / tau while the run is still travelling, and a neutral "
    "direction (a limit cycle, a steady drift) reads ~0; polynomial growth is left to the size tests within "
    "the horizon. growth_rate_norm, the finite-time Lyapunov exponent (1/tau) log ||Phi||, is in the table "
    "beside it: never below growth_rate, biased upward by transient amplification (log(cond) / tau).")


def _growth_table(r):
    """The growth test's numbers for one scenario: how many runs each test flagged, and the rate's
    spread among the runs not called diverged."""
    t, c = r.table, r.config
    d = t["cls"] == "diverged"
    size = (t["status"] != 0) | ~(t["ultimate_e1"] <= c["diverge_e1"])
    rows = [["blow-up, non-finite or ultimate ||e1|| > diverge_e1", int(size.sum())],
            [f"growth_rate > rate_tol = {c['rate_tol']:g} 1/s (only)", int((t["rate_grows"] & ~size).sum())],
            ["drift: 2x size growth with growth_rate >= -rate_tol (only)",
             int((t["growing"] & ~t["rate_grows"] & ~size).sum())]]
    nd = ~d & np.isfinite(t["growth_rate"])
    if nd.any():
        q = np.percentile(t["growth_rate"][nd], [0, 50, 100])
        rows.append([f"growth_rate of the {int(nd.sum())} runs not diverged: min / median / max [1/s]",
                     f"{q[0]:.3g} / {q[1]:.3g} / {q[2]:.3g}"])
    pu = ~t["linear_stable"] & ~d
    rows.append(["PD-unstable by the linear test, not diverged (held by the NN or limits, or within +-rate_tol)",
                 int(pu.sum())])
    win = float(np.nanmax(t["growth_window"])) if np.isfinite(t["growth_window"]).any() else float("nan")
    return Table(f"{r.name}: the diverged verdict's tests (growth rate over the last {win:.3g} s of "
                 f"{c['t_final']:g} s)", ["test", "runs"], rows)
