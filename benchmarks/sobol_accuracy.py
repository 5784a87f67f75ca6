"""Accuracy and interval coverage of quavjax.analysis.sensitivity.sobol_indices, against SALib.

Two test functions with analytic indices:
  Ishigami (a = 7, b = 0.1), d = 3, x uniform on [-pi, pi]^3;
  Sobol G-function, a = [0, 1, 4.5, 9, 99, 99], d = 6, x uniform on [0, 1]^6.

Accuracy: RMSE over many seeds of S1 and ST at N base rows (N (d + 2) evaluations: the same cost
for every method), for
  salib        SALib's sample.sobol (scrambled Sobol, 2d dims, seed) + analyze.sobol, when SALib
               imports; otherwise "salib-like": the same algorithm written out here (SciPy's
               qmc.Sobol(2d, scramble=True, seed), SALib's normalisation and estimators);
  iid          the previous quavjax design (A, B i.i.d. uniform), same estimators;
  R=1, R=4 ... quavjax with that many independent scrambled replicates of N / R rows.
Coverage: the fraction of seeds whose interval holds the analytic index, at N_cov rows, for
quavjax's replicate intervals (Student t over R replicates, jackknife), its percentile
bootstrap over rows (R = 1), and SALib's normal-bootstrap intervals (S1_conf, ST_conf).

Run:  python benchmarks/sobol_accuracy.py [--seeds 500] [--cov-seeds 500] [--n 8192] [--n-cov 256,1024]
Writes benchmarks/results/sobol_accuracy.json and .md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from quavjax.analysis.sensitivity import DEFAULT_REPLICATES, sobol_from_values, sobol_indices  # noqa: E402

try:  # SALib is not a dependency of quavjax: the baseline uses it where it imports
    from SALib.analyze import sobol as _salib_analyze
    from SALib.sample import sobol as _salib_sample

    HAVE_SALIB = True
except Exception:  # noqa: BLE001
    HAVE_SALIB = False

# --- test functions with analytic indices ------------------------------------------------


def ishigami(z, a=7.0, b=0.1):
    x = -np.pi + 2 * np.pi * np.asarray(z)
    return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])


def ishigami_indices(a=7.0, b=0.1):
    V1 = 0.5 * (1 + b * np.pi**4 / 5) ** 2
    V2 = a**2 / 8
    V13 = b**2 * np.pi**8 * (1 / 18 - 1 / 50)
    V = V1 + V2 + V13
    return np.array([V1, V2, 0.0]) / V, np.array([V1 + V13, V2, V13]) / V


G_A = np.array([0.0, 1.0, 4.5, 9.0, 99.0, 99.0])


def gfun(z, a=G_A):
    return np.prod((np.abs(4 * np.asarray(z) - 2) + a) / (1 + a), axis=1)


def gfun_indices(a=G_A):
    Vi = 1 / (3 * (1 + a) ** 2)
    V = np.prod(1 + Vi) - 1
    ST = np.array([Vi[i] * np.prod(np.delete(1 + Vi, i)) for i in range(a.size)]) / V
    return Vi / V, ST


FUNCTIONS = {"ishigami": (ishigami, 3, ishigami_indices()), "gfunction": (gfun, 6, gfun_indices())}

# --- baselines ---------------------------------------------------------------------------


def salib_like(f, d, n, seed, conf=0.95, num_resamples=100):
    """SALib's Sobol analysis written out (SALib 1.4-1.6, calc_second_order=False)."""
    from scipy.stats import norm, qmc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = qmc.Sobol(2 * d, scramble=True, seed=seed).random(n)
    A, B = base[:, :d], base[:, d:]
    X = np.empty((n * (d + 2), d))
    step = d + 2
    X[0::step] = A
    for i in range(d):
        ab = A.copy()
        ab[:, i] = B[:, i]
        X[i + 1::step] = ab
    X[d + 1::step] = B
    Y = f(X)
    Y = (Y - Y.mean()) / Y.std()
    fA, fB = Y[0::step], Y[d + 1::step]
    fAB = np.stack([Y[i + 1::step] for i in range(d)], axis=1)
    V = np.var(np.r_[fA, fB])
    S1 = np.mean(fB[:, None] * (fAB - fA[:, None]), axis=0) / V
    ST = 0.5 * np.mean((fA[:, None] - fAB) ** 2, axis=0) / V
    rng = np.random.default_rng(seed)
    r = rng.integers(n, size=(num_resamples, n))
    z = norm.ppf(0.5 + conf / 2)
    s1c, stc = np.empty(d), np.empty(d)
    for i in range(d):
        a_, ab_, b_ = fA[r], fAB[r, i], fB[r]
        vv = np.var(np.concatenate([a_, b_], axis=1), axis=1)
        s1c[i] = z * (np.mean(b_ * (ab_ - a_), axis=1) / vv).std(ddof=1)
        stc[i] = z * (0.5 * np.mean((a_ - ab_) ** 2, axis=1) / vv).std(ddof=1)
    return S1, ST, s1c, stc


def _salib_version():
    try:
        from importlib.metadata import version

        return version("SALib")
    except Exception:  # noqa: BLE001  (imported from a path, no metadata)
        return getattr(__import__("SALib"), "__version__", "(version unknown)")


def salib(f, d, n, seed, conf=0.95, num_resamples=100):
    if not HAVE_SALIB:
        return salib_like(f, d, n, seed, conf, num_resamples)
    pb = dict(num_vars=d, names=[f"x{i}" for i in range(d)], bounds=[[0.0, 1.0]] * d)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        X = _salib_sample.sample(pb, n, calc_second_order=False, scramble=True, seed=seed)
        r = _salib_analyze.analyze(pb, f(X), calc_second_order=False, num_resamples=num_resamples,
                                   conf_level=conf, seed=seed)
    return np.asarray(r["S1"]), np.asarray(r["ST"]), np.asarray(r["S1_conf"]), np.asarray(r["ST_conf"])


def iid_design(f, d, n, seed):
    """The previous quavjax design: A and B i.i.d. uniform (here NumPy's generator)."""
    rng = np.random.default_rng(seed)
    A, B = rng.random((n, d)), rng.random((n, d))
    AB = np.repeat(A[None], d, axis=0)
    for i in range(d):
        AB[i][:, i] = B[:, i]
    r = sobol_from_values(f(A), f(B), np.stack([f(AB[i]) for i in range(d)]), [f"x{i}" for i in range(d)],
                          n_boot=10, interval="bootstrap")
    return r.S1, r.ST


# --- studies -----------------------------------------------------------------------------


def rmse(est, truth):
    return np.sqrt(np.mean((np.asarray(est) - truth) ** 2, axis=0))


def accuracy(name, seeds, n, reps):
    f, d, (S1t, STt) = FUNCTIONS[name]
    out = {}
    runs = {"salib": lambda s: salib(f, d, n, s, num_resamples=2)[:2], "iid": lambda s: iid_design(f, d, n, s)}
    for R in reps:
        runs[f"R={R}"] = (lambda R: lambda s: (lambda r: (r.S1, r.ST))(
            sobol_indices(f, d, n, seed=s, replicates=R, interval="replicates" if R > 1 else "bootstrap",
                          n_boot=10)))(R)
    for key, fn in runs.items():
        t0 = time.perf_counter()
        res = [fn(s) for s in range(seeds)]
        S1 = np.array([r[0] for r in res])
        ST = np.array([r[1] for r in res])
        e1, eT = np.abs(S1 - S1t), np.abs(ST - STt)
        # sampling error of the RMSE itself: bootstrap over the seeds (heavy tails: a few
        # unlucky scrambles carry much of the mean square)
        bi = np.random.default_rng(0).integers(0, seeds, size=(200, seeds))
        se1 = float(np.std(np.sqrt(np.mean(((S1 - S1t) ** 2)[bi], axis=(1, 2)))))
        seT = float(np.std(np.sqrt(np.mean(((ST - STt) ** 2)[bi], axis=(1, 2)))))
        out[key] = dict(S1_rmse=rmse(S1, S1t).tolist(), ST_rmse=rmse(ST, STt).tolist(),
                        S1_mean=S1.mean(0).tolist(), ST_mean=ST.mean(0).tolist(),
                        S1_median_abs_err=np.median(e1, 0).tolist(), ST_median_abs_err=np.median(eT, 0).tolist(),
                        S1_rmse_all=float(np.sqrt(np.mean((S1 - S1t) ** 2))),
                        ST_rmse_all=float(np.sqrt(np.mean((ST - STt) ** 2))),
                        S1_rmse_all_se=se1, ST_rmse_all_se=seT,
                        seconds=time.perf_counter() - t0)
        print(f"  accuracy {name} N={n} {key:8s} S1 rmse {np.round(out[key]['S1_rmse'], 5)} "
              f"ST rmse {np.round(out[key]['ST_rmse'], 5)}", flush=True)
    return out


def coverage(name, seeds, n, reps, conf):
    f, d, (S1t, STt) = FUNCTIONS[name]
    out = {}
    for R in reps:
        key = f"R={R}" if R > 1 else "R=1 bootstrap"
        h1, hT, w1, wT = [], [], [], []
        t0 = time.perf_counter()
        for s in range(seeds):
            r = sobol_indices(f, d, n, seed=10_000 + s, replicates=R, conf=conf, n_boot=200,
                              interval="replicates" if R > 1 else "bootstrap")
            h1.append((r.S1_lo <= S1t) & (S1t <= r.S1_hi))
            hT.append((r.ST_lo <= STt) & (STt <= r.ST_hi))
            w1.append(r.S1_hi - r.S1_lo)
            wT.append(r.ST_hi - r.ST_lo)
        out[key] = _cov_entry(h1, hT, w1, wT, seeds, time.perf_counter() - t0)
        _print_cov(name, n, key, out[key])
    h1, hT, w1, wT = [], [], [], []
    t0 = time.perf_counter()
    for s in range(seeds):
        S1, ST, c1, cT = salib(f, d, n, 10_000 + s, conf=conf, num_resamples=100)
        h1.append(np.abs(S1 - S1t) <= c1)
        hT.append(np.abs(ST - STt) <= cT)
        w1.append(2 * c1)
        wT.append(2 * cT)
    out["salib"] = _cov_entry(h1, hT, w1, wT, seeds, time.perf_counter() - t0)
    _print_cov(name, n, "salib", out["salib"])
    return out


def _cov_entry(h1, hT, w1, wT, seeds, sec):
    h1, hT = np.array(h1), np.array(hT)
    allh = np.concatenate([h1, hT], axis=1)
    p = float(allh.mean())
    return dict(S1_coverage=h1.mean(0).tolist(), ST_coverage=hT.mean(0).tolist(), pooled=p,
                pooled_se=math.sqrt(p * (1 - p) / allh.size), min_index=float(allh.mean(0).min()),
                max_index=float(allh.mean(0).max()), per_index_se=math.sqrt(0.95 * 0.05 / seeds),
                S1_mean_width=np.mean(w1, 0).tolist(), ST_mean_width=np.mean(wT, 0).tolist(), seconds=sec)


def _print_cov(name, n, key, e):
    print(f"  coverage {name} N={n} {key:14s} pooled {e['pooled']:.3f} +- {e['pooled_se']:.3f} "
          f"(per index {e['min_index']:.3f}..{e['max_index']:.3f}) S1 {np.round(e['S1_coverage'], 3)} "
          f"ST {np.round(e['ST_coverage'], 3)}", flush=True)


def markdown(res) -> str:
    a = res["args"]
    L = [f"# Sobol indices: accuracy and interval coverage ({res['when']})", "",
         f"quavjax.analysis.sensitivity.sobol_indices (default replicates = {res['default_replicates']}) against "
         f"{res['baseline']} on Ishigami (a = 7, b = 0.1) and the G-function (a = [0, 1, 4.5, 9, 99, 99]). "
         f"Same cost for every method: N (d + 2) evaluations. `python benchmarks/sobol_accuracy.py "
         f"--seeds {a['seeds']} --cov-seeds {a['cov_seeds']} --n {a['n']} --n-cov {a['n_cov']}`.", ""]
    for name in FUNCTIONS:
        acc = res["accuracy"][name]
        L += [f"## Accuracy, {name}, N = {a['n']} base rows, RMSE over {a['seeds']} seeds", "",
              "| method | S1 RMSE per index | ST RMSE per index | S1 RMSE (all indices, +- s.e.) | ST RMSE (all, +- s.e.) | vs SALib S1 / ST |",
              "| --- | --- | --- | --- | --- | --- |"]
        b = acc["salib"]
        for k, e in acc.items():
            L.append(f"| {k} | {' '.join(f'{x:.2e}' for x in e['S1_rmse'])} | {' '.join(f'{x:.2e}' for x in e['ST_rmse'])}"
                     f" | {e['S1_rmse_all']:.2e} +- {e['S1_rmse_all_se']:.1e} | {e['ST_rmse_all']:.2e} +- {e['ST_rmse_all_se']:.1e} | "
                     f"{e['S1_rmse_all'] / b['S1_rmse_all']:.2f} / {e['ST_rmse_all'] / b['ST_rmse_all']:.2f} |")
        L.append("")
    for name, ncov in ((nm, nc) for nc in res["coverage"] for nm in FUNCTIONS):
        cov = res["coverage"][ncov][name]
        L += [f"## Coverage of nominal {a['conf']:.0%} intervals, {name}, N = {ncov} rows, "
              f"{a['cov_seeds']} independent scrambles", "",
              "| method | pooled over indices (+- s.e.) | lowest / highest index | S1 per index | ST per index | mean width S1 / ST |",
              "| --- | --- | --- | --- | --- | --- |"]
        for k, e in cov.items():
            L.append(f"| {k} | {e['pooled']:.3f} +- {e['pooled_se']:.3f} | {e['min_index']:.3f} / {e['max_index']:.3f} | "
                     f"{' '.join(f'{x:.3f}' for x in e['S1_coverage'])} | {' '.join(f'{x:.3f}' for x in e['ST_coverage'])} | "
                     f"{np.mean(e['S1_mean_width']):.4f} / {np.mean(e['ST_mean_width']):.4f} |")
        L.append(f"\nPer-index coverage has a binomial s.e. of {cov[next(iter(cov))]['per_index_se']:.3f} "
                 f"at {a['cov_seeds']} seeds; the pooled s.e. treats the indices of one design as independent "
                 f"(they are not), so it is a lower bound.\n")
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=500, help="seeds of the accuracy study")
    ap.add_argument("--cov-seeds", type=int, default=500, help="independent scrambles of the coverage study")
    ap.add_argument("--n", type=int, default=8192, help="base rows of the accuracy study")
    ap.add_argument("--n-cov", type=str, default="256,1024", help="base rows of the coverage study (comma list)")
    ap.add_argument("--reps", type=str, default="1,4,8,16", help="replicate counts compared")
    ap.add_argument("--conf", type=float, default=0.95)
    ap.add_argument("--out", type=str, default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    ap.add_argument("--tag", type=str, default="", help="suffix of the result files")
    ap.add_argument("--render", type=str, default="", help="only rewrite the .md from this .json")
    args = ap.parse_args(argv)
    if args.render:
        with open(args.render) as fh:
            res = json.load(fh)
        with open(args.render[:-5] + ".md", "w") as fh:
            fh.write(markdown(res))
        return
    reps = [int(x) for x in args.reps.split(",")]
    res = dict(args=vars(args), when=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               baseline=f"SALib {_salib_version()}" if HAVE_SALIB else "salib-like (SALib's algorithm, written out)",
               default_replicates=DEFAULT_REPLICATES, python=platform.python_version(), numpy=np.__version__,
               analytic={k: dict(S1=v[2][0].tolist(), ST=v[2][1].tolist()) for k, v in FUNCTIONS.items()},
               accuracy={}, coverage={})
    if HAVE_SALIB:  # the written-out baseline is SALib's algorithm: check it once
        S1a, STa, _, _ = salib(ishigami, 3, 1024, 7, num_resamples=2)
        S1b, STb, _, _ = salib_like(ishigami, 3, 1024, 7, num_resamples=2)
        res["salib_like_max_diff"] = float(max(np.abs(S1a - S1b).max(), np.abs(STa - STb).max()))
    t0 = time.perf_counter()
    for name in FUNCTIONS:
        res["accuracy"][name] = accuracy(name, args.seeds, args.n, reps)
    for ncov in (int(x) for x in args.n_cov.split(",")):
        res["coverage"][str(ncov)] = {name: coverage(name, args.cov_seeds, ncov, reps, args.conf) for name in FUNCTIONS}
    res["seconds"] = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, "sobol_accuracy" + (f"-{args.tag}" if args.tag else ""))
    with open(stem + ".json", "w") as fh:
        json.dump(res, fh, indent=1)
    with open(stem + ".md", "w") as fh:
        fh.write(markdown(res))
    print(f"wrote {stem}.json / .md in {res['seconds']:.0f} s")


if __name__ == "__main__":
    main()
