"""Report section of a Monte Carlo run (``quavjax.mc.simulate_batch`` Results).

What it shows: outcome counts; the success rate (ok and max ||e1|| after the settling time
within tol) with exact Clopper-Pearson intervals, and the rate as a function of tol;
percentile envelopes of ||e1||(t) from the saved traces; metric histograms; max ||e1|| after
settling against each drawn parameter; the worst samples with their parameters and traces.
It reads the table and traces only; nothing is simulated here.
"""

from __future__ import annotations

import math

import numpy as np

from .. import stats
from ..mc.status import STATUS_NAMES
from ..mc.results import Results, summary
from . import style
from .section import Figure, Section, Table

_HIST = (
    ("max_e1_after", "max ‖e1‖ after settling [m]", True, 1.0),
    ("rms_e1", "RMS ‖e1‖ [m]", True, 1.0),
    ("settling_time", "settling time [s]", False, 1.0),
    ("max_thrust", "max thrust u_p [N]", True, 1.0),
    ("max_tilt", "max tilt of the input [deg]", False, 180.0 / math.pi),
    ("time_uz_nonpos", "time with Uz ≤ 0 [s]", False, 1.0),
)

_IDENT = {"sample_index", "status", "fail_step", "fail_time"}

_PARAM_UNITS = {"kappa1": "1/s", "kappa2": "1/s", "K": "kg/s", "m": "kg", "g": "m/s²", "p0": "m", "v0": "m/s",
                "wind": "m/s²", "yaw": "rad", "thrust_max": "N", "tilt_max": "rad", "inertia": "kg m²"}


def _param_label(col: str) -> str:
    base = col.rsplit("_", 1)[0] if col[-2:] in ("_x", "_y", "_z") else col
    u = _PARAM_UNITS.get(base)
    return f"{col} [{u}]" if u else col


def _drawn_columns(res: Results) -> list[str]:
    """Parameter columns that vary across the batch."""
    metrics = set(res.metric_names)
    out = []
    for k, v in res.table.items():
        if k in metrics or k in _IDENT:
            continue
        v = np.asarray(v)
        if v.dtype.kind != "f" or v.size == 0:
            continue
        fin = v[np.isfinite(v)]
        if fin.size and np.ptp(fin) > 0:
            out.append(k)
    return out


def _fmt(x) -> str:
    if x is None:
        return "–"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    return f"{x:.4g}"


def fmt_rate(x) -> str:
    """A rate or interval end with significant digits: 3 of the distance to the nearer of 0
    and 1, so neither 3e-6 nor 0.999997 prints as a bare 0 or 1 (exactly 0 and 1 do)."""
    if x is None:
        return "–"
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    if x == 0 or x == 1:
        return f"{x:g}"
    near = min(abs(x), abs(1 - x))
    if x < 1e-3:
        return f"{x:.3g}"
    decimals = max(4, 2 - math.floor(math.log10(near)))
    return f"{x:.{decimals}f}"


def _rate_row(what, mask, level):
    r = stats.rate_with_ci(mask, level)
    return r, [what, f"{r['k']}/{r['n']}", fmt_rate(r["rate"]), f"[{fmt_rate(r['lo'])}, {fmt_rate(r['hi'])}]",
               "one-sided" if r["one_sided"] else "two-sided"]


_DIST_WORDS = {
    "uniform": lambda d: f"uniform on [{_fmt(d['low'])}, {_fmt(d['high'])}]",
    "loguniform": lambda d: f"log-uniform on [{_fmt(d['low'])}, {_fmt(d['high'])}]",
    "normal": lambda d: f"normal (mean {_fmt(d['mean'])}, std {_fmt(d['std'])})",
    "truncnormal": lambda d: (f"normal (mean {_fmt(d['mean'])}, std {_fmt(d['std'])}) truncated to "
                              f"[{_fmt(d.get('low', -math.inf))}, {_fmt(d.get('high', math.inf))}]"),
    "choice": lambda d: "one of {" + ", ".join(_fmt(v) for v in d["values"]) + "}",
    "fixed": lambda d: f"fixed at {_fmt(d['value'])}",
}


def _dist_words(d: dict) -> str:
    f = _DIST_WORDS.get(d.get("kind"))
    return f(d) if f else str(d)


def _field_words(name: str, fs: dict, spec: dict) -> str:
    """'K: uniform on [0, 1] kg/s, each axis drawn independently' for one uncertainty field."""
    unit = _PARAM_UNITS.get(name)
    u = f" {unit}" if unit else ""
    if "axes" in fs:
        body = "; ".join(f"{ax} {_dist_words(d)}{u}" for ax, d in zip("xyz", fs["axes"]))
    else:
        body = _dist_words(fs["dist"]) + u
        if name in _VECTOR:
            body += ", one draw shared by the three axes" if fs.get("shared") else ", each axis drawn independently"
    mode = spec.get(f"{name}_mode")
    if mode == "relative":
        base = {"p0": "p_r(0)", "v0": "ṗ_r(0)", "psi0": "params.psi0"}.get(name, "the base value")
        body += f" (added to {base})"
    return f"{name}: {body}"


_VECTOR = ("K", "p0", "v0", "wind", "inertia", "gust_std", "noise_p", "noise_v", "noise_att", "noise_rate")
_FIXED_SHOWN = (("kappa1", "κ1"), ("kappa2", "κ2"), ("gamma", "γ"), ("beta", "β"), ("psi0", "ψ̂(0)"), ("m", "m"),
                ("K_x", "K_x"), ("K_y", "K_y"), ("K_z", "K_z"))


def sampling_words(res: Results) -> tuple[str, list[str]]:
    """(a sentence on what was drawn from what and what stayed fixed, the WARNING verdicts for
    params.* values that the draw replaced)."""
    md = res.metadata
    meta = md.get("meta", {}) or {}
    spec = meta.get("spec") or {}
    fields = spec.get("fields") or {}
    t = res.table
    if fields:
        s = ("Drawn (" + ", ".join(f"{k} {meta[k]}" for k in ("design", "seed") if k in meta) + "): "
             + "; ".join(_field_words(k, v, spec) for k, v in fields.items()) + ".")
    elif spec:
        s = "Nothing is drawn (uncertainty.fields is empty): every sample is the nominal params.*."
    else:
        s = "What was drawn is not recorded in this result's metadata."
    fixed = []
    for col, label in _FIXED_SHOWN:
        if col in t and col.split("_")[0] not in fields:
            v = np.asarray(t[col], dtype=np.float64)
            if v.size and np.all(v == v[0]):
                fixed.append(f"{label} = {_fmt(v[0])}")
    if fixed and fields:
        s += " Held fixed in every sample (read from the table): " + ", ".join(fixed) + "; every other parameter not drawn is params.*."
    warnings = []
    for w in md.get("params_replaced_by_uncertainty") or []:
        name = w["field"]
        fs = fields.get(name)
        what = _field_words(name, fs, spec).split(": ", 1)[1] if fs else "the uncertainty entry"
        warnings.append(
            f"WARNING: params.{name} = {w['value']} was set (the default is {w['default']}), but this Monte Carlo "
            f"replaces it by uncertainty.fields.{name} ({what}): the set value is NOT used in the Monte Carlo "
            f"(the other sections use it). To hold it fixed here, drop the entry: '~uncertainty.fields.{name}' "
            "(or uncertainty=none)."
        )
    return s, warnings


def section(results: Results, outdir, *, tol: float = 0.05, level: float = 0.95, metric: str = "max_e1_after",
            n_worst: int = 8) -> Section:
    """One Section for the report: rates with Clopper-Pearson intervals, envelopes, histograms,
    parameter scatter, worst samples. tol [m]: the tracking tolerance after the settling time."""
    res = results
    t = res.table
    md = res.metadata
    cfg = md.get("config", {})
    n = res.n
    ok = res.ok
    counts = res.counts()
    s = summary(res, tol=tol, metric=metric) if metric in t else summary(res, tol=None)
    settle = md.get("settle_time")
    figures, tables, verdicts = [], [], []

    # --- rates with exact intervals
    val = np.asarray(t[metric], dtype=np.float64) if metric in t else np.full(n, np.nan)
    success = ok & np.isfinite(val) & (val <= tol)
    rows = []
    r_succ, row = _rate_row(f"success: ok and {metric} ≤ {tol:g} m", success, level)
    rows.append(row)
    r_div, row = _rate_row("diverged (|state| > blow-up)", t["status"] == 1, level)
    rows.append(row)
    r_nf, row = _rate_row("non-finite", t["status"] == 2, level)
    rows.append(row)
    tables.append(Table(caption=f"Outcome rates with exact Clopper-Pearson {100 * level:g} % intervals "
                                f"(one-sided when 0 or all samples count: then only the bound on the open side is "
                                f"exact, and the switch makes the whole procedure not an exact two-sided one).",
                        columns=["outcome", "k/n", "rate", f"{100 * level:g} % CI", "interval"], rows=rows))
    verdicts.append(
        f"Tracking within {tol:g} m after t = {_fmt(settle)} s: "
        + stats.describe_rate(r_succ, "samples") + "."
    )
    if counts.get("unfinished"):
        verdicts.append(f"{counts['unfinished']} samples of {n} are unfinished: the adaptive integrator ran out of "
                        "max_steps before t_final; they are left out of the statistics like failed ones.")
    if counts["diverged"] or counts["non_finite"]:
        verdicts.append(f"{counts['diverged']} diverged and {counts['non_finite']} non-finite samples of {n} "
                        "(kept in the table, left out of the statistics).")
    else:
        verdicts.append(f"No sample diverged: {stats.describe_rate(r_div, 'diverged')}.")

    # success rate against the tolerance, with pointwise CP bands
    if np.isfinite(val[ok]).any():
        fig, ax = style.figure("full")
        v_ok = val[ok & np.isfinite(val)]
        lo_t = max(np.min(v_ok) * 0.8, 1e-6)
        hi_t = max(np.max(v_ok) * 1.25, lo_t * 10)
        tols = np.geomspace(lo_t, hi_t, 60)
        ks = np.array([(ok & np.isfinite(val) & (val <= x)).sum() for x in tols])
        band = np.array([stats.clopper_pearson(int(k), n, level, alternative="two-sided") for k in ks])
        ax.fill_between(tols, band[:, 0], band[:, 1], alpha=0.25, label=f"{100 * level:g} % Clopper-Pearson band")
        ax.plot(tols, ks / n, label="success rate")
        ax.axvline(tol, color="k", ls="--", lw=1, label=f"tol = {tol:g} m")
        ax.set_xscale("log")
        ax.set_xlabel(f"tolerance on {metric} [m]")
        ax.set_ylabel("fraction of all samples")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"Success rate against the tolerance (N = {n}, after t = {_fmt(settle)} s)")
        ax.legend(loc="lower right")
        figures.append(Figure(style.save(fig, outdir, "mc_success_vs_tol.png"),
                              f"Fraction of the {n} samples that are ok and keep max ‖e1‖ after t = {_fmt(settle)} s "
                              f"below the tolerance, with pointwise exact {100 * level:g} % intervals."))

    # --- envelopes of ||e1||(t) from the chosen traces
    tr = res.traces
    if tr is not None and "e1_norm" in tr:
        sel = np.asarray(tr["selected_by"]) == "chosen"
        if sel.sum() >= 2:
            e = np.asarray(tr["e1_norm"], dtype=np.float64)[sel]
            tt = np.asarray(tr["t"])
            fig, ax = style.figure("full")
            with np.errstate(all="ignore"):
                cnt = np.sum(np.isfinite(e), axis=0)
                pct = {q: np.nanpercentile(np.where(np.isfinite(e), e, np.nan), q, axis=0) for q in (5, 25, 50, 75, 95)}
                mx = np.nanmax(np.where(np.isfinite(e), e, np.nan), axis=0)
            ax.fill_between(tt, pct[5], pct[95], alpha=0.2, color=style.COLORS[0], label="5–95 %")
            ax.fill_between(tt, pct[25], pct[75], alpha=0.35, color=style.COLORS[0], label="25–75 %")
            ax.plot(tt, pct[50], color=style.COLORS[0], label="median")
            ax.plot(tt, mx, color=style.COLORS[1], lw=1, label="max")
            ax.axhline(tol, color="k", ls="--", lw=1, label=f"tol = {tol:g} m")
            if settle is not None:
                ax.axvline(settle, color="gray", ls=":", lw=1, label=f"settling time {settle:g} s")
            ax.set_yscale("log")
            ax.set_xlabel("time t [s]")
            ax.set_ylabel("‖e1(t)‖ [m]")
            ax.set_title(f"Tracking-error envelope over {int(sel.sum())} traced samples")
            ax.legend(loc="upper right", ncol=2)
            figures.append(Figure(style.save(fig, outdir, "mc_envelope.png"),
                                  f"Percentile envelopes of ‖e1(t)‖ over {int(sel.sum())} evenly spaced samples "
                                  f"(at least {int(cnt.min())} finite values at every time; a failed sample's "
                                  "trace stops at its failure)."))

    # --- histograms
    present = [h for h in _HIST if h[0] in t]
    if present:
        ncol = 3
        nrow = -(-len(present) // ncol)
        fig, axes = style.figure((style.PAGE_WIDTH, 2.3 * nrow), nrow, ncol)
        axes = np.atleast_1d(axes).reshape(-1)
        for ax, (k, label, logx, scale) in zip(axes, present):
            v = np.asarray(t[k], dtype=np.float64)[ok] * scale
            v = v[np.isfinite(v)]
            n_inf = int(ok.sum() - v.size)
            if v.size == 0:
                ax.text(0.5, 0.5, "no finite values", ha="center", va="center", transform=ax.transAxes)
            else:
                if logx and v.min() > 0 and v.max() / v.min() > 20:
                    bins = np.geomspace(v.min(), v.max(), 30)
                    ax.set_xscale("log")
                else:
                    bins = 30
                ax.hist(v, bins=bins, color=style.COLORS[0], alpha=0.85)
            if k == "max_e1_after":
                ax.axvline(tol, color="k", ls="--", lw=1)
            ax.set_xlabel(label + (f" ({n_inf} {'not settled' if k == 'settling_time' else 'not finite'})" if n_inf else ""))
            ax.set_ylabel("samples")
        for ax in axes[len(present):]:
            ax.set_visible(False)
        figures.append(Figure(style.save(fig, outdir, "mc_histograms.png"),
                              f"Metric histograms over the {int(ok.sum())} ok samples (failed samples left out; "
                              "a settling time of inf = not settled within the horizon is not drawn)."))

    # --- metric against each drawn parameter
    drawn = _drawn_columns(res)
    if drawn and metric in t:
        show = drawn[:6]
        ncol = min(3, len(show))
        nrow = -(-len(show) // ncol)
        fig, axes = style.figure((style.PAGE_WIDTH, 2.3 * nrow), nrow, ncol)
        axes = np.atleast_1d(axes).reshape(-1)
        fin = ok & np.isfinite(val)
        for ax, k in zip(axes, show):
            x = np.asarray(t[k], dtype=np.float64)
            ax.scatter(x[fin & success], val[fin & success], s=4, color=style.COLORS[2], label="success", rasterized=True)
            ax.scatter(x[fin & ~success], val[fin & ~success], s=4, color=style.COLORS[1], label="outside tol",
                       rasterized=True)
            if (~ok).any():
                ymin = 0.6 * np.nanmin(val[fin]) if fin.any() else 1e-3
                ax.scatter(x[~ok], np.full((~ok).sum(), ymin), marker="x", s=12, color="k", label="failed")
            ax.axhline(tol, color="k", ls="--", lw=1)
            ax.set_yscale("log")
            ax.set_xlabel(_param_label(k))
            ax.set_ylabel(f"{metric} [m]")
        for ax in axes[len(show):]:
            ax.set_visible(False)
        axes[0].legend(loc="best", markerscale=2)
        figures.append(Figure(style.save(fig, outdir, "mc_vs_params.png"),
                              f"{metric} against each drawn parameter (first {len(show)} of {len(drawn)}); "
                              f"dashed: tol = {tol:g} m; crosses: failed samples (drawn at the bottom)."))

    # --- worst samples
    failed = ~ok
    key_fail = np.where(failed, t["fail_step"].astype(np.float64), np.inf)
    key_val = np.where(failed | ~np.isfinite(val), np.inf, -val)
    order = np.lexsort((np.arange(n), key_val, key_fail))[: min(n_worst, n)]
    cols = ["sample", "status", metric] + drawn[:6]
    wrows = []
    names = {**STATUS_NAMES, 3: STATUS_NAMES[3] + " (max_steps)"}
    for i in order:
        st = int(t["status"][i])
        stxt = names.get(st, str(st)) + (f" at t = {_fmt(t['fail_time'][i])} s" if st else "")
        wrows.append([int(t["sample_index"][i]), stxt, _fmt(val[i])] + [_fmt(t[k][i]) for k in drawn[:6]])
    tables.append(Table(caption=f"The {len(order)} worst samples: failed first, then largest {metric}.",
                        columns=cols, rows=wrows))
    if tr is not None and "e1_norm" in tr:
        wsel = np.asarray(tr["selected_by"]) == "worst"
        if wsel.any():
            fig, ax = style.figure("full")
            tt = np.asarray(tr["t"])
            for j, i in enumerate(np.nonzero(wsel)[0][:8]):
                ax.plot(tt, np.asarray(tr["e1_norm"][i], dtype=np.float64), lw=1,
                        color=style.COLORS[j % len(style.COLORS)], label=f"sample {int(tr['sample_index'][i])}")
            ax.axhline(tol, color="k", ls="--", lw=1, label=f"tol = {tol:g} m")
            ax.set_yscale("log")
            ax.set_xlabel("time t [s]")
            ax.set_ylabel("‖e1(t)‖ [m]")
            ax.set_title("Worst samples")
            ax.legend(loc="upper right", ncol=3, fontsize=7.5)
            figures.append(Figure(style.save(fig, outdir, "mc_worst.png"),
                                  "‖e1(t)‖ of the worst samples (their parameters in the table); a failed "
                                  "sample's curve ends at its failure."))

    integ = str(cfg.get("integrator", "rk4"))
    if integ == "dopri5":  # the shared step: its tolerance and blocks, as the run set them
        like = " of like stiffness" if cfg.get("group_by") == "stiffness" else ""
        integ_words = (f"dopri5 (adaptive steps at rtol {_fmt(cfg.get('rtol'))}, one per block of "
                       f"{cfg.get('block_size', '?')} samples{like}), metric grid dt")
    else:
        integ_words = ("RK4 dt" if integ == "rk4" else f"{integ} (adaptive steps), metric grid dt") if integ else "dt"
    ref = cfg.get("reference") or {}
    ref_words = f", {ref['kind']} reference" if isinstance(ref, dict) and ref.get("kind") else ""
    text = (
        f"{n} closed-loop runs ({cfg.get('model', '?')} model, {cfg.get('law', '?')} law{ref_words}, {integ_words} = "
        f"{_fmt(cfg.get('dt'))} s over {_fmt(cfg.get('t_final'))} s, {cfg.get('dtype', '?')}"
        + "".join(f", {k} {md['meta'][k]}" for k in ("design", "seed") if k in md.get("meta", {}))
        + f"): {counts['ok']} ok, {counts['diverged']} diverged, {counts['non_finite']} non-finite. "
        "Statistics are over ok samples with finite values; rates are over all samples."
    )
    drawn_text, sampling_warnings = sampling_words(res)
    text += "\n\n" + drawn_text
    verdicts[:0] = sampling_warnings
    meta = md.get("meta", {})
    if "dt_choice" in meta:
        c = meta["dt_choice"]
        text += (f" The step was chosen for a position tolerance of {_fmt(c['tol'])} m: dt = {_fmt(c['dt'])} s "
                 f"({c['n_steps']} steps), step-doubling estimate {_fmt(c['est_error'])} m.")
    acc = md.get("accuracy")
    if acc:
        n_cmp = acc.get("n_compared", len(acc["indices"]))
        nc = acc.get("not_comparable", [])
        skipped = (f"; {len(nc)} of the {len(acc['indices'])} checked samples diverge in the reference too "
                   f"(samples {nc[:10]}) and have no position error to measure" if nc else "")
        if n_cmp:
            text += (f" Accuracy measured after the run: the largest position error of the run's integrator against "
                     f"SciPy DOP853 (rtol = atol = 1e-12) over the {n_cmp} checked samples that stay bounded (of the "
                     f"stiffest, the least damped and random ones), at {acc.get('grid', 'every step')}, is "
                     f"{_fmt(acc['max_pos_error'])} m "
                     f"(sample {acc['worst_index']}, t = {_fmt(acc['t_at_max'])} s){skipped}.")
        else:
            text += (f" Accuracy after the run: none of the {len(acc['indices'])} checked samples stays bounded in the "
                     f"SciPy DOP853 reference, so the run's position error is not measured.")
            verdicts.append("ACCURACY: not measured (every checked sample diverges in the reference)")
        tc = acc.get("table_check")
        if tc and tc.get("n_compared"):
            text += (f" The table's own values for the {tc['n_compared']} checked samples that stayed bounded were "
                     f"recomputed from the DOP853 solution on the same grid: every metric agrees to "
                     f"{_fmt(tc['max_rel'])} relative (largest: {tc['worst_metric']}).")
        if tc and tc.get("status_disagrees"):
            text += (f" {len(tc['status_disagrees'])} checked sample(s) the table calls failed stayed bounded in the "
                     f"reference solve (samples {tc['status_disagrees'][:10]}): treat those statuses as suspect.")
            verdicts.append(f"ACCURACY: {len(tc['status_disagrees'])} table status(es) contradicted by the reference solve")
    data = {"accuracy": acc, "counts": counts, "success": s.get("success"), "rates": {"success": r_succ, "diverged": r_div,
                                                                      "non_finite": r_nf},
            "tol": tol, "settle_time": settle, "drawn": drawn, "sampling": drawn_text,
            "params_replaced_by_uncertainty": md.get("params_replaced_by_uncertainty") or [],
            "metrics": {k: {"count": v["count"], "mean": v["mean"], "p50": v["percentiles"].get("p50"),
                            "p95": v["percentiles"].get("p95"), "max": v["max"]} for k, v in s["metrics"].items()}}
    return Section(key="monte_carlo", title="Monte Carlo robustness", text=text, figures=figures, tables=tables,
                   verdicts=verdicts, data=data)
