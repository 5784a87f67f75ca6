"""The gain-condition verdict's growth test (issue 13, item 1) against the ground truth.

    python benchmarks/growth_verdict.py [N] [--x64] [--long T] [--dump]   # default N = 2000, T = 150 s

(about 3 to 6 min on 2 busy cores at N = 2000; --dump also writes the per-draw numbers to
benchmarks/results/growth-verdict-draws.npz)

1. Linear case: run_gain_conditions(N, 0, K_range=(-3, 1), reference hover [0, 0, 1], t_final = 30,
   dt = 5e-3, base = paper_params().replace(gamma=1e-9)): the NN term is off to 1e-9 (the
   recorded results were made so; gamma = 0 is allowed too), so the loop is linear and its eigenvalues are the truth:
   per axis [[0, 1], [-k1 k2, -(k2 + K_i/m)]] and psi_hat's -beta. Reports misses (max Re lambda >
   1e-3, or > 0, not called diverged), false alarms (max Re lambda < -delta called diverged) for
   the new verdict and for the old one (size and 2x-growth tests only), and |growth_rate - max Re
   lambda|.
2. Rate resolution vs horizon: the first 256 draws at t_final = 2, 5, 10, 30 s: max error of
   growth_rate (spectral radius of the propagator) and of growth_rate_norm (its norm, the FTLE).
3. gamma = 3 (the paper's gain, NN active near hover), same draws: classes, and the truth from a
   long run of the same draws (t_final = T, plain metrics): a draw is held bounded if its status
   stays ok and its max ||e1|| over [T/2, T] is <= 1e3 m and <= 1.05 x its max over [T/4, T/2]
   + 1e-3 m; draw 1537's numbers are printed.
Writes benchmarks/results/growth-verdict-<UTC>.json and .md.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)


def main(argv):
    args = [a for a in argv if not a.startswith("--")]
    if "--x64" in argv:
        import jax

        jax.config.update("jax_enable_x64", True)
    T_long = float(argv[argv.index("--long") + 1]) if "--long" in argv else 150.0
    if "--long" in argv:
        args.remove(argv[argv.index("--long") + 1])
    n = int(args[0]) if args else 2000

    import jax.numpy as jnp

    from quavjax.analysis import gains
    from quavjax.mc.engine import simulate_batch
    from quavjax.mc.metrics import UltimateE1
    from quavjax.params import broadcast_batch, paper_params

    ref = {"kind": "hover", "point": [0, 0, 1]}
    kw = dict(K_range=(-3, 1), reference=ref, t_final=30.0, dt=5e-3)
    out = {"n": n, "dtype": str(jnp.result_type(float)), "config": {k: v for k, v in kw.items()}}

    def lam_max(t, beta):
        k1, k2, K, m = t["kappa1"], t["kappa2"], t["K"], t["m"]
        lam = np.full(len(k1), -float(beta))
        for a in range(3):
            A = np.zeros((len(k1), 2, 2))
            A[:, 0, 1] = 1.0
            A[:, 1, 0] = -k1 * k2
            A[:, 1, 1] = -(k2 + K[:, a] / m)
            lam = np.maximum(lam, np.linalg.eigvals(A).real.max(axis=1))
        return lam

    def old_verdict(t, r):  # the verdict before issue 13: size, and the 2x size growth alone
        c = r.config
        grow2x = (t["ultimate_e1"] > c["growth"] * t["e1_window_max"]) & (t["ultimate_e1"] > c["track_tol"])
        return (t["status"] != 0) | ~np.isfinite(t["ultimate_e1"]) | (t["ultimate_e1"] > c["diverge_e1"]) | grow2x

    # 1. linear case ------------------------------------------------------------------------
    base0 = paper_params().replace(gamma=1e-9)
    t0 = time.perf_counter()
    r = gains.run_gain_conditions(n, 0, base=base0, **kw)
    wall = time.perf_counter() - t0
    t = r.table
    lam = lam_max(t, float(np.asarray(base0.beta)))
    div = t["cls"] == "diverged"
    old = old_verdict(t, r)
    err = np.abs(t["growth_rate"] - lam)
    ok = t["status"] == 0
    lin = {"wall_s": wall, "n_unstable": int((lam > 0).sum()), "n_unstable_gt_1e-3": int((lam > 1e-3).sum()),
           "misses_gt_1e-3": {"new": int(((lam > 1e-3) & ~div).sum()), "old": int(((lam > 1e-3) & ~old).sum())},
           "misses_gt_0": {"new": int(((lam > 0) & ~div).sum()), "old": int(((lam > 0) & ~old).sum())},
           "false_alarms": {f"lam < -{d:g}": {"new": int(((lam < -d) & div).sum()), "old": int(((lam < -d) & old).sum()),
                                              "n": int((lam < -d).sum())} for d in (0.0, 1e-3, 1e-2)},
           "old_bounded_with_lam_in_(1e-3, inf)": int(((lam > 1e-3) & ~old & (t["cls"] != "diverged")).sum()),
           "old_missed_lam_range": [float(lam[(lam > 1e-3) & ~old].min()), float(lam[(lam > 1e-3) & ~old].max())]
           if ((lam > 1e-3) & ~old).any() else None,
           "rate_error_max (status ok)": float(err[ok].max()), "rate_error_median": float(np.median(err[ok])),
           "closest_to_zero": {"lam": float(lam[np.argmin(np.abs(lam))]),
                               "growth_rate": float(t["growth_rate"][np.argmin(np.abs(lam))])},
           "diverged_by": {"status/size": int(((t["status"] != 0) | (t["ultimate_e1"] > r.config["diverge_e1"])).sum()),
                           "2x growth only": int((t["growing"] & ~t["rate_grows"] & (t["status"] == 0)
                                                  & (t["ultimate_e1"] <= r.config["diverge_e1"])).sum()),
                           "rate only": int((t["rate_grows"] & ~t["growing"]
                                             & (t["ultimate_e1"] <= r.config["diverge_e1"])).sum())},
           "counts": {c: int((t["cls"] == c).sum()) for c in gains.CLASSES}}
    if n > 84:
        lin["draw_84"] = {k: (np.asarray(t[k][84]).tolist()) for k in ("kappa1", "kappa2", "K", "m", "ultimate_e1",
                                                                    "growth_rate", "growth_rate_norm", "cls")}
        lin["draw_84"]["lam_max"] = float(lam[84])
    out["linear"] = lin

    # 2. resolution vs horizon --------------------------------------------------------------
    nh = min(256, n)
    res_h = {}
    for T in (2.0, 5.0, 10.0, 30.0):
        rh = gains.run_gain_conditions(nh, 0, base=base0, **dict(kw, t_final=T))
        th = rh.table
        lh = lam_max(th, float(np.asarray(base0.beta)))
        okh = th["status"] == 0
        res_h[f"{T:g}"] = {"window_s": float(np.nanmax(th["growth_window"])),
                           "max_err_growth_rate": float(np.abs(th["growth_rate"] - lh)[okh].max()),
                           "max_err_growth_rate_norm": float(np.abs(th["growth_rate_norm"] - lh)[okh].max()),
                           "median_bias_growth_rate_norm": float(np.median((th["growth_rate_norm"] - lh)[okh])),
                           "n_ok": int(okh.sum())}
    out["resolution_vs_horizon"] = res_h

    # 3. gamma = 3 --------------------------------------------------------------------------
    base3 = paper_params()
    t0 = time.perf_counter()
    r3 = gains.run_gain_conditions(n, 0, base=base3, **kw)
    wall3 = time.perf_counter() - t0
    t3 = r3.table
    lam3 = lam_max(t3, float(np.asarray(base3.beta)))  # of the PD loop with the NN off
    div3 = t3["cls"] == "diverged"
    # the truth: the same draws run to T_long
    pb = broadcast_batch(base3, n).replace(kappa1=t3["kappa1"], kappa2=t3["kappa2"], K=t3["K"], m=t3["m"],
                                           p0=t3["p0"], v0=t3["v0"])
    t0 = time.perf_counter()
    long = simulate_batch(pb, t_final=T_long, dt=kw["dt"], reference=ref, progress=False,
                          metrics=[UltimateE1(fraction=0.5), gains.WindowMaxE1(0.25, 0.5)]).table
    wall_long = time.perf_counter() - t0
    ult_l = np.asarray(long["ultimate_e1"], float)  # max ||e1|| over [T/2, T]
    win_l = np.asarray(long["e1_window_max"], float)  # max ||e1|| over [T/4, T/2)
    st_l = np.asarray(long["status"])
    held = (st_l == 0) & (ult_l <= 1e3) & (ult_l <= 1.05 * win_l + 1e-3)
    g3 = {"wall_s": wall3, "wall_long_s": wall_long, "T_long": T_long,
          "counts": {c: int((t3["cls"] == c).sum()) for c in gains.CLASSES},
          "linearly_unstable (PD, NN off)": int((lam3 > 0).sum()),
          "linearly_unstable_not_diverged": int(((lam3 > 0) & ~div3).sum()),
          "held_bounded_at_T_long": int(held.sum()),
          "misses (called not diverged, not held by T_long)": int((~div3 & ~held).sum()),
          "false_alarms (called diverged, held by T_long)": int((div3 & held).sum()),
          "false_alarms_by_rate_only": int((div3 & held & t3["rate_grows"] & ~t3["growing"]
                                            & (t3["status"] == 0)).sum()),
          "false_alarms_by_2x_growth": int((div3 & held & t3["growing"]).sum()),
          "held_and_linearly_unstable": int((held & (lam3 > 0)).sum()),
          "held_and_linearly_unstable_called_diverged": int((held & (lam3 > 0) & div3).sum()),
          "rate_only_diverged": int((t3["rate_grows"] & ~t3["growing"] & (t3["status"] == 0)
                                     & (t3["ultimate_e1"] <= r3.config["diverge_e1"])).sum()),
          "growth_rate_quantiles_not_diverged": np.nanpercentile(t3["growth_rate"][~div3], [50, 95, 99, 100]).tolist()
          if (~div3).any() else None,
          "growth_rate_quantiles_lin_unstable_not_diverged":
              np.nanpercentile(t3["growth_rate"][(lam3 > 0) & ~div3], [0, 50, 100]).tolist()
              if ((lam3 > 0) & ~div3).any() else None}
    if n > 1537:
        g3["draw_1537"] = {k: np.asarray(t3[k][1537]).tolist() for k in ("kappa1", "kappa2", "K", "m", "ultimate_e1",
                                                                         "growth_rate", "growth_rate_norm", "cls")}
        g3["draw_1537"].update({"lam_max_PD": float(lam3[1537]), "max_e1_over_[T/2,T]_long": float(ult_l[1537]),
                                "max_e1_over_[T/4,T/2)_long": float(win_l[1537]),
                                "status_long": int(st_l[1537]), "held_long": bool(held[1537])})
    bad = np.flatnonzero(div3 & held)[:20]
    g3["false_alarm_examples"] = [{"i": int(i), "lam_PD": float(lam3[i]), "growth_rate": float(t3["growth_rate"][i]),
                                   "ult30": float(t3["ultimate_e1"][i]), "ult_long": float(ult_l[i]),
                                   "win_long": float(win_l[i]), "growing": bool(t3["growing"][i])} for i in bad]
    bad = np.flatnonzero(~div3 & ~held)[:20]
    g3["miss_examples"] = [{"i": int(i), "lam_PD": float(lam3[i]), "growth_rate": float(t3["growth_rate"][i]),
                            "ult30": float(t3["ultimate_e1"][i]), "ult_long": float(ult_l[i]),
                            "win_long": float(win_l[i]), "status_long": int(st_l[i])} for i in bad]
    out["gamma3"] = g3
    # the same draws judged on a 60 s horizon (the truth as above)
    r60 = gains.run_gain_conditions(n, 0, base=base3, **dict(kw, t_final=60.0))
    d60 = r60.table["cls"] == "diverged"
    out["gamma3_T60"] = {"misses": int((~d60 & ~held).sum()), "false_alarms": int((d60 & held).sum()),
                         "false_alarm_idx": np.flatnonzero(d60 & held).tolist()[:20],
                         "held_and_linearly_unstable_called_diverged": int((held & (lam3 > 0) & d60).sum())}

    if "--dump" in argv:  # the per-draw numbers, for trying other rules offline
        cols = {"lin": (t, lam), "g3": (t3, lam3)}
        np.savez(os.path.join(HERE, "results", "growth-verdict-draws.npz"), g3_held=held, g3_ult_long=ult_l,
                 g3_win_long=win_l,
                 **{f"{pre}_{key}": tt[col] for pre, (tt, _) in cols.items()
                    for key, col in (("rate", "growth_rate"), ("early", "growth_rate_early"),
                                     ("late", "growth_rate_late"), ("flow", "growth_flow_rate"), ("status", "status"),
                                     ("ult", "ultimate_e1"), ("win", "e1_window_max"), ("cls", "cls"))},
                 **{f"{pre}_lam": lm for pre, (_, lm) in cols.items()})
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    base = os.path.join(HERE, "results", f"growth-verdict-{stamp}")
    with open(base + ".json", "w") as fh:
        json.dump(out, fh, indent=1, default=float)
    L, G, G60 = out["linear"], out["gamma3"], out["gamma3_T60"]
    md = [f"# growth verdict, {stamp} (n = {n}, {out['dtype']})", "",
          "Rule: diverged if blow-up / non-finite, ultimate ||e1|| > 1e3 m, growth_rate > 1e-4 1/s and "
          "growth_rate_late > 1e-4 1/s (spectral radius of the jvp tangent propagator over [T/2, T] and over "
          "[3T/4, T]), or 2x size growth with growth_rate >= -1e-4.", "",
          f"- linear (gamma = 1e-9), T = 30 s: {L['n_unstable']} draws with max Re lambda > 0 "
          f"({L['n_unstable_gt_1e-3']} above 1e-3); misses new {L['misses_gt_1e-3']['new']}, old (2x test) "
          f"{L['misses_gt_1e-3']['old']} (max Re lambda {L['old_missed_lam_range']}); false alarms among "
          f"{L['false_alarms']['lam < -0']['n']} stable draws: new {L['false_alarms']['lam < -0']['new']}, old "
          f"{L['false_alarms']['lam < -0']['old']}; max |growth_rate - max Re lambda| = "
          f"{L['rate_error_max (status ok)']:.2g} 1/s",
          "- rate resolution vs horizon (first 256 draws; window = T/2): "
          + "; ".join(f"T = {k} s: rho-rate err {v['max_err_growth_rate']:.2g}, FTLE err {v['max_err_growth_rate_norm']:.2g}"
                      for k, v in out["resolution_vs_horizon"].items()),
          f"- gamma = 3, T = 30 s, truth from a {G['T_long']:g} s run: held bounded {G['held_bounded_at_T_long']}; "
          f"misses {G['misses (called not diverged, not held by T_long)']}; false alarms "
          f"{G['false_alarms (called diverged, held by T_long)']} "
          f"({[e['i'] for e in G['false_alarm_examples']]}); PD-unstable and held: {G['held_and_linearly_unstable']}, "
          f"of them called diverged {G['held_and_linearly_unstable_called_diverged']}; draw 1537: "
          f"{G.get('draw_1537', {}).get('cls')} (growth_rate {G.get('draw_1537', {}).get('growth_rate', float('nan')):.3g})",
          f"- gamma = 3, T = 60 s: misses {G60['misses']}, false alarms {G60['false_alarms']} ({G60['false_alarm_idx']})",
          "", "```json", json.dumps(out, indent=1, default=float), "```", ""]
    with open(base + ".md", "w") as fh:
        fh.write("\n".join(md))
    print(json.dumps(out, indent=1, default=float))
    print("wrote", base + ".json")


if __name__ == "__main__":
    main(sys.argv[1:])
