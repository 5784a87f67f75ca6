"""Sensitivity section: Sobol indices with their intervals (across scrambled Sobol designs, or a bootstrap), local elasticities at the nominal
point. Draws; computes nothing new."""

from __future__ import annotations

import numpy as np

from . import style
from .section import Figure, Section, Table


def section(result, outdir) -> Section:
    s, loc = result.sobol, result.local
    x = np.arange(len(s.names))
    conf = int(s.conf * 100)
    if s.interval == "replicates":
        how = f"{conf} % Student-t intervals from the spread across {s.replicates} independently scrambled Sobol designs"
        short = f"{conf} % intervals across {s.replicates} scrambled Sobol designs"
    else:
        how = f"{conf} % percentile bootstrap over {s.n_boot} resamples of the rows"
        short = f"{conf} % bootstrap intervals"
    fig, ax = style.figure("full")
    w = 0.38
    for off, val, lo, hi, lab, c in ((-w / 2, s.S1, s.S1_lo, s.S1_hi, "first order S1", style.COLORS[0]),
                                     (w / 2, s.ST, s.ST_lo, s.ST_hi, "total ST", style.COLORS[1])):
        err = np.vstack([np.maximum(val - lo, 0), np.maximum(hi - val, 0)])
        ax.bar(x + off, val, w, yerr=err, capsize=3, color=c, label=lab)
    ax.set_xticks(x, s.names)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylabel("Sobol index")
    ax.set_title(f"Sobol indices of {result.metric} ({short}, n = {s.n})")
    ax.legend()
    f1 = style.save(fig, outdir, "sensitivity_sobol.png")

    keep = [i for i in range(len(loc.names)) if np.isfinite(loc.elasticity[i]) and loc.elasticity[i] != 0]
    keep = sorted(keep, key=lambda i: -abs(loc.elasticity[i]))[:15]
    fig, ax = style.figure("full")
    if keep:
        ax.barh(np.arange(len(keep)), [loc.elasticity[i] for i in keep], color=style.COLORS[2])
        ax.set_yticks(np.arange(len(keep)), [loc.names[i] for i in keep])
        ax.invert_yaxis()
    ax.axvline(0, color="k", lw=0.6)
    ax.set_xlabel("d log f / d log p at the nominal point")
    ax.set_title(f"Local sensitivity of {result.metric} (f = {loc.value:.4g})")
    f2 = style.save(fig, outdir, "sensitivity_local.png")

    st = s.table()
    t1 = Table(f"Sobol indices of {result.metric} (Saltelli 2010 first order, Jansen total; {how}; "
               f"{s.n_runs} runs, {s.n_dropped} rows dropped as non-finite)",
               st["columns"], [[r[0], *(round(v, 4) for v in r[1:])] for r in st["rows"]])
    lt = loc.table()
    nz = [r for r in lt["rows"] if r[2] != 0.0]
    t2 = Table(f"Local sensitivities at the nominal point ({len(lt['rows']) - len(nz)} entries with zero derivative omitted)",
               lt["columns"], [[r[0], float(f"{r[1]:.6g}"), float(f"{r[2]:.4g}"), float(f"{r[3]:.4g}")] for r in nz])
    order = np.argsort(-s.ST)
    top = s.names[order[0]]
    verdicts = [f"{top} drives the most variance of {result.metric}: ST = {s.ST[order[0]]:.3f} "
                f"[{s.ST_lo[order[0]]:.3f}, {s.ST_hi[order[0]]:.3f}], S1 = {s.S1[order[0]]:.3f} "
                f"[{s.S1_lo[order[0]]:.3f}, {s.S1_hi[order[0]]:.3f}]."]
    neg = [n for n, h in zip(s.names, s.ST_hi) if h < 0.01]
    if neg:
        verdicts.append(f"Negligible (ST upper bound < 0.01): {', '.join(neg)}.")
    inter = float(np.sum(s.ST) - np.sum(s.S1))
    verdicts.append(f"Sum S1 = {np.sum(s.S1):.3f}, sum ST = {np.sum(s.ST):.3f}: "
                    + ("interactions matter." if inter > 0.1 else "the metric is close to additive in these groups."))
    if keep:
        i = keep[0]
        verdicts.append(f"Locally, {loc.names[i]} has the largest elasticity: 1 % more {loc.names[i]} changes "
                        f"{result.metric} by {loc.elasticity[i]:.3g} %.")
    text = (f"Which uncertain quantity drives **{result.metric}**: the box "
            f"{', '.join(f'{k} in [{v[0]:g}, {v[1]:g}]' for k, v in result.box.items())}, drawn as a "
            f"scrambled Sobol design (A, B and AB_i matrices of {s.n} rows in {s.replicates} independent "
            f"scramble(s), seed {result.config['seed']}); horizon "
            f"{result.config['t_final']} s, dt {result.config['dt']} s. Local sensitivities are one reverse-mode "
            f"gradient at the nominal point.")
    return Section(key="sensitivity", title="Sensitivity: Sobol indices and local gradients", text=text,
                   figures=[Figure(f1, f"First-order and total Sobol indices with {short}."),
                            Figure(f2, "Largest local elasticities d log f / d log p at the nominal point.")],
                   tables=[t1, t2], verdicts=verdicts, data=result.summary())
