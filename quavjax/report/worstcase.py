"""Worst-case search section: best value found against runs (gradient, CEM, Monte Carlo at the
same budget) and the worst case's trace beside the nominal one. Draws; computes nothing new."""

from __future__ import annotations

import math


from . import style
from .section import Figure, Section, Table

_UNITS = {"ultimate_e1": "m", "rms_e1": "m", "max_e1": "m", "max_thrust": "N", "effort": "m/s^2",
          "max_tilt": "rad", "max_L2_over_envelope": "-", "cost": "-"}
_LABEL = {"gradient": "projected gradient ascent (Adam)", "cem": "cross-entropy method", "mc": "pure Monte Carlo"}


def _fmt(x, nd=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{nd}g}"


def section(result, outdir) -> Section:
    r = result
    unit = _UNITS.get(r.metric, "")
    fig, ax = style.figure("full")
    for i, (name, rec) in enumerate(r.searches.items()):
        ls = "-" if name != "mc" else "--"
        ax.plot(rec.runs, rec.best, ls, color=style.COLORS[i], label=f"{_LABEL.get(name, name)}: {_fmt(rec.worst_value)}",
                drawstyle="steps-post", marker="o" if name != "mc" and len(rec.runs) < 60 else None, ms=2.5)
    ax.axhline(r.nominal_value, color="0.5", lw=0.9, ls=":", label=f"nominal point: {_fmt(r.nominal_value)}")
    ax.set_xscale("log")
    ax.set_xlabel(f"closed-loop runs (one forward+backward = {r.grad_cost_runs:g} runs)")
    ax.set_ylabel(f"worst {r.metric} found [{unit}]")
    ax.set_title(f"Worst case of {r.metric}: search against Monte Carlo at the same budget")
    ax.legend(loc="lower right")
    f1 = style.save(fig, outdir, "worst_case_convergence.png")

    fig, (a1, a2) = style.figure("tall", 2, 1, sharex=True)
    a1.plot(r.nominal_trace["t"], r.nominal_trace["e1norm"], color=style.COLORS[0], label="nominal")
    a1.plot(r.trace["t"], r.trace["e1norm"], color=style.COLORS[1], label="worst case found")
    a1.set_yscale("log")
    if r.metric == "ultimate_e1":
        t_end = float(r.trace["t"][-1])
        a1.axvspan(0.75 * t_end, t_end, color="0.85", alpha=0.6, lw=0, label="ultimate window (last 25 %)")
    a1.set_ylabel("||e1|| [m]")
    a1.legend()
    a1.set_title("Worst case against the nominal point")
    a2.plot(r.nominal_trace["t"], r.nominal_trace["thrust"], color=style.COLORS[0], label="nominal")
    a2.plot(r.trace["t"], r.trace["thrust"], color=style.COLORS[1], label="worst case found")
    a2.set_yscale("log")
    a2.set_ylabel("thrust u_p [N]")
    a2.set_xlabel("t [s]")
    f2 = style.save(fig, outdir, "worst_case_trace.png")

    tab = r.table()
    t_search = Table("Searchers at the same budget (worst = largest finite metric found; "
                     "n_diverged = runs whose closed loop went non-finite)",
                     tab["columns"], [[c if not isinstance(c, float) else float(f"{c:.6g}") for c in row]
                                      for row in tab["rows"]])
    rows = [[n, float(f"{x:.6g}"), lo, hi, r.at_bound[n]] for n, x, (lo, hi) in
            zip(r.factor_names, r.worst_x, (r.box[n] for n in r.factor_names))]
    t_worst = Table(f"The worst case found ({r.method_used})", ["factor", "value", "low", "high", "at bound"], rows)
    dg = r.gradient_diagnostics
    t_diag = Table("Gradient reliability over all (start, iteration) pairs",
                   ["pairs", "non-finite", "zero gradient", "exploding", "fraction flagged", "threshold"],
                   [[dg["pairs"], dg["nonfinite"], dg["zero_gradient"], dg["exploding"],
                     round(dg["unreliable_fraction"], 4), dg["threshold"]]])
    mc = r.searches["mc"]
    main = r.searches[r.method_used]
    verdicts = [
        f"{_LABEL[r.method_used]} found {r.metric} = {_fmt(main.worst_value)} {unit} in {main.n_runs} runs; "
        f"pure Monte Carlo found {_fmt(mc.worst_value)} {unit} in {mc.n_runs} runs "
        f"(nominal point: {_fmt(r.nominal_value)} {unit}).",
        f"Method used: {r.method_used}; {r.reason}.",
    ]
    if math.isfinite(main.worst_value) and math.isfinite(mc.worst_value):
        better = "higher (worse)" if main.worst_value > mc.worst_value else "not higher"
        verdicts.append(f"At equal budget the {r.method_used} search's worst case is {better} than Monte Carlo's "
                        f"({_fmt(main.worst_value)} against {_fmt(mc.worst_value)}).")
    if math.isfinite(r.measured_grad_cost) and r.measured_grad_cost > r.grad_cost_runs:
        verdicts.append(f"Caution: a forward+backward pass took {r.measured_grad_cost:.3g} forward runs of wall time here, "
                        f"more than the {r.grad_cost_runs:g} charged: the equal-budget comparison favours the gradient "
                        f"search (rerun with grad_cost_runs=\"measured\").")
    at = [n for n, v in r.at_bound.items() if v != "inside"]
    if at:
        verdicts.append(f"The worst case lies on the box boundary in {', '.join(at)}.")
    n_div = sum(rec.n_diverged for rec in r.searches.values())
    if n_div:
        verdicts.append(f"{n_div} runs diverged (non-finite) during the searches: the box contains unstable cases.")
    text = (
        f"Maximise **{r.metric}** over the box {', '.join(f'{k} in [{v[0]:g}, {v[1]:g}]' for k, v in r.box.items())}. "
        f"Budget: {r.budget_runs} closed-loop runs ({r.config['n_starts']} starts x {r.config['n_iters']} "
        f"iterations; one forward+backward pass counted as {r.grad_cost_runs:g} runs, measured here at "
        f"{_fmt(r.measured_grad_cost, 3)} forward runs of wall time; the final iterates cost one run each). "
        f"Monte Carlo spends the same budget on uniform samples. Horizon {r.config['t_final']} s, dt {r.config['dt']} s, "
        f"model {r.config['model']}, law {r.config['law']}, seed {r.config['seed']}."
    )
    return Section(key="worst_case", title="Worst-case search", text=text,
                   figures=[Figure(f1, "Worst value found against the number of closed-loop runs."),
                            Figure(f2, "Trace of the worst case found (quavjax.simulate) against the nominal point.")],
                   tables=[t_search, t_worst, t_diag], verdicts=verdicts, data=r.summary())
