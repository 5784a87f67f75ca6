"""Gain-condition section: the empirical (kappa1, kappa2) map of tracks / bounded / diverged runs
beside Theorem 1's sufficient region kappa1 > 1/2, kappa2 > 1, per scenario, with rates and
Clopper-Pearson intervals. Draws; computes nothing new."""

from __future__ import annotations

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
                           "or growing); grey: the theorem's sufficient region."))
        rates = r.rates()
        rows = []
        for region, d in rates.items():
            if region == "linear test agrees" or not d.get("n"):
                continue
            rows.append([region, d["n"]] + [f"{d[c]['k']} ({d[c]['lo']:.3g} .. {d[c]['hi']:.3g})"
                                            for c in ("tracks", "bounded", "diverged")])
        tables.append(Table(f"{r.name}: runs per class, with {100 * r.level:g} % Clopper-Pearson intervals on the rate",
                            ["region", "n", "tracks", "bounded", "diverged"], rows))
        verdicts.extend(r.verdicts())
        data[r.name] = r.summary()
    text = ("kappa1 and kappa2 are drawn uniformly across and below the theorem's region, with damping K, mass "
            "and initial conditions drawn too. With the NN term negligible U = -kappa2 e2 is a PD law whose "
            "error dynamics are stable per axis iff kappa1 > 0 and kappa2 + K_i/m > 0 (trace -(kappa2 + K/m), "
            "determinant kappa1 kappa2): the theorem's conditions are sufficient, not necessary, and negative "
            "damping or actuator limits are where the loop can break. 'Tracks' is judged against a fixed "
            "tolerance: with gains of order 1 the gravity offset g/(kappa1 kappa2) alone exceeds it.")
    return Section(key="gain_conditions", title="Gain conditions kappa1 > 1/2, kappa2 > 1: needed or not?",
                   text=text, figures=figs, tables=tables, verdicts=verdicts, data=data)
