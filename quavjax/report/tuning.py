"""Gain-tuning section: tuned against paper gains on the held-out set. Draws; computes nothing new."""

from __future__ import annotations

import numpy as np
from matplotlib.ticker import NullFormatter

from . import style
from .section import Figure, Section, Table


def section(result, outdir) -> Section:
    r = result
    cp, ct = r.test_cost_paper, r.test_cost_tuned
    fig, (a1, a2) = style.figure("full", 1, 2)
    fin = np.concatenate([cp[np.isfinite(cp)], ct[np.isfinite(ct)]])
    if fin.size and fin.min() > 0:
        bins = np.geomspace(fin.min(), fin.max(), 30)
        a1.set_xscale("log")
        a1.xaxis.set_minor_formatter(NullFormatter())
    else:
        bins = 30
    a1.hist(cp[np.isfinite(cp)], bins=bins, alpha=0.6, color=style.COLORS[0], label="paper gains")
    a1.hist(ct[np.isfinite(ct)], bins=bins, alpha=0.6, color=style.COLORS[1], label="tuned gains")
    a1.set_xlabel("cost per held-out run")
    a1.set_ylabel("runs")
    a1.set_title(f"Held-out cost (n = {cp.size})")
    a1.legend()
    a2.plot(np.arange(1, r.history.size + 1), r.history, color=style.COLORS[2])
    a2.set_yscale("log")
    a2.yaxis.set_minor_formatter(NullFormatter())
    a2.set_xlabel("iteration")
    a2.set_ylabel(f"training {r.objective} cost")
    a2.set_title("Training")
    f1 = style.save(fig, outdir, "tuning_costs.png")

    g = r.gains_table()
    t1 = Table("Gains: the paper's against the tuned ones (bounds: "
               + ", ".join(f"{k} in [{v[0]:g}, {v[1]:g}]" for k, v in r.bounds.items()) + ")",
               g["columns"], [[a, round(b, 4), round(c, 4)] for a, b, c in g["rows"]])
    h = r.heldout_table()
    t2 = Table("Held-out Monte Carlo set: cost statistics and mean metrics", h["columns"],
               [[a, float(f"{b:.5g}"), float(f"{c:.5g}")] for a, b, c in h["rows"]])
    s = r.summary_stats
    lo, hi = s["paired_ci95"]
    verdicts = []
    if s["tuned_beats_paper"]:
        verdicts.append(f"The tuned gains beat the paper's on the held-out set: {r.objective} cost "
                        f"{s['tuned']['objective']:.4g} against {s['paper']['objective']:.4g}; paired mean improvement "
                        f"{s['paired_mean_improvement']:.4g} (95 % CI [{lo:.4g}, {hi:.4g}]), better in "
                        f"{s['fraction_improved']:.0%} of {s['n_compared']} runs.")
    else:
        verdicts.append(f"The tuned gains did NOT beat the paper's on the held-out set: {r.objective} cost "
                        f"{s['tuned']['objective']:.4g} against {s['paper']['objective']:.4g} (paired mean improvement "
                        f"{s['paired_mean_improvement']:.4g}, 95 % CI [{lo:.4g}, {hi:.4g}]).")
    for name, c in r.theorem_conditions.items():
        if not c["holds"]:
            verdicts.append(f"The {name} gains violate Theorem 1's conditions (kappa1 > 1/2, kappa2 > 1, beta, gamma > 0).")
    still = [k for k in r.gains if abs(np.log(r.tuned_gains[k] / r.paper_gains[k])) < 1e-3]
    if still:
        verdicts.append(f"{', '.join(still)} did not move from the paper's values: the cost is insensitive to "
                        f"{'them' if len(still) > 1 else 'it'} in this setting (zero or vanishing gradient).")
    if r.skipped_steps:
        verdicts.append(f"{r.skipped_steps} optimiser steps were skipped for a non-finite loss or gradient.")
    w = r.config["weights"]
    text = (f"Tune {', '.join(r.gains)} in log space with Adam ({r.config['n_iters']} iterations, lr {r.config['lr']}) "
            f"to minimise the {r.objective} cost over {r.config['n_train']} training samples (seed {r.config['seed']})"
            + (f" (soft-max temperature {r.temperature:g})" if r.objective == "softmax" else "")
            + f"; judged on {r.config['n_test']} held-out samples (seed {r.config['test_seed']}). Cost = "
            f"{w['w_rms']:g} rms||e1|| + {w['w_ultimate']:g} ultimate||e1|| + {w['w_effort']:g} RMS||U||/g + "
            f"{w['w_thrust']:g} mean relu(u_p/{r.config['thrust_limit']:g} N - 1)^2 + {w['w_tilt']:g} mean "
            f"relu(tilt - {r.config['tilt_limit']:g} rad)^2; horizon {r.config['t_final']} s, dt {r.config['dt']} s.")
    return Section(key="tuning", title="Gain tuning over the uncertainty", text=text,
                   figures=[Figure(f1, "Held-out cost distribution of both gain sets, and the training curve.")],
                   tables=[t1, t2], verdicts=verdicts, data=r.summary())
