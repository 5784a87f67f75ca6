"""Gain-condition section: the empirical (kappa1, kappa2) map of tracks / bounded / diverged runs
beside Theorem 1's sufficient region kappa1 > 1/2, kappa2 > 1, per scenario, with rates and
Clopper-Pearson bounds. Draws; computes nothing new."""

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
        tables.append(Table(f"{r.name}: runs per class, k (lo .. hi): {100 * r.level:g} % Clopper-Pearson bounds on the "
                            "rate, each one-sided (lo = 0 at k = 0, hi = 1 at k = n; stats.interval_guarantee)",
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
    "exceeds diverge_e1, if perturbations of it grow (growth_rate > rate_tol, and growth_rate_late > rate_tol "
    "too), or if ||e1|| doubles from one quarter of the horizon to the next while growth_rate >= -rate_tol (a "
    "drift). growth_rate is (1/tau) log rho(Phi), the spectral radius of the tangent propagator Phi of the "
    "integrator's step over the window [rate_start T, T] (tau its length; growth_rate_late: the same over the "
    "window's second half), carried by jvps of the step in the same scan (quavjax.mc.metrics.GrowthRate): it "
    "measures how perturbations grow, so the gravity offset that hid slow instabilities from the old size test "
    "(issue 13: draws with max Re lambda up to 0.147 1/s were 'bounded') does not enter it. "
    "**What was checked** (benchmarks/growth_verdict.py, float32, 2000 draws with K in [-3, 1] holding a hover "
    "point for 30 s, rate_tol = 1e-4 1/s, window [15 s, 30 s]): with the NN term off (gamma = 1e-9: the loop is "
    "linear, its eigenvalues are the truth) |growth_rate - max Re lambda| <= 4e-6 1/s (<= 1.2e-5 1/s for windows "
    "of 1 s to 15 s): no miss among the 1486 draws with max Re lambda > 0 (the old test missed 66, with max Re "
    "lambda 0.0011 to 0.147 1/s) and no false alarm among the 514 stable ones. With the NN active (gamma = 3), "
    "judged against the same draws run to 150 s: no miss among the 1463 that do not stay bounded, 3 false alarms "
    "among the 537 that do (draws 950, 1829, 1906, all called diverged by the rate: still travelling at 30 s, "
    "or, 1829, spiralling out to a bounded orbit); 22 of the 23 PD-unstable draws the NN holds bounded are not "
    "called diverged (draw 1537: growth_rate -0.45 1/s, 'tracks' at 0.909 m). "
    "**Limits.** A rate within +-rate_tol (an e-folding time of 1e4 s) is not resolved; for a linear loop the "
    "horizon sets only the rounding. With the NN active or with attitude models the rate is that of the run's own "
    "linearisation over the window: it settles to an attracting equilibrium's max Re lambda, but carries an "
    "error of order log(transient gain) / tau while the run is still travelling, and a bounded orbit that is "
    "not an equilibrium (a limit cycle) has a neutral direction that reads ~0 +- O(1/tau), so such runs can be "
    "called diverged at any horizon (a 60 s horizon gave 3 false alarms too); polynomial growth is left to the "
    "size tests within the horizon. growth_rate_norm, the finite-time Lyapunov exponent (1/tau) log ||Phi||, is "
    "in the table beside it: never below growth_rate, biased upward by transient amplification (log(cond) / tau: "
    "up to 0.08 1/s at tau = 15 s and 1.9 1/s at tau = 1 s on the linear draws), which is why the verdict does "
    "not use it.")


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
