"""Differential harness: no XLA setting quavjax may choose changes an answer.

    python benchmarks/differential.py                 # the full matrix, N = 2048 (about 30 min)
    python benchmarks/differential.py --ci            # every (model, integrator) pair, N = 64 (what CI runs)
    python benchmarks/differential.py --pairs         # every pair of factor values (14 rows), N = 64
    python benchmarks/differential.py --n 256 --json out.json

For every configuration the product offers (model x law x integrator x disturbance x dtype) it
runs the same seeded batch once per XLA setting, each setting in a fresh process (XLA reads its
flags when the backend starts), and checks:

1. across settings: the same status and fail step for every sample, and every metric equal to
   within RTOL[dtype] relative (abs floor ATOL; dopri5: RTOL_DOPRI5, ATOL_DOPRI5) on the samples that are ok in both;
2. repeat: two identical simulate_batch calls in one process give identical bits;
3. trace vs table: every traced sample (some chosen, the worst ones) has the table's status and
   fail step, and the metrics recomputed from its every-step trace equal the table's (to RTOL).

Rounding-sensitive samples. A different XLA setting fuses the same computation differently, and
XLA CPU contracts a*b+c into one FMA inside a fusion, so two settings round differently. Most
samples do not care; a sample on a knife edge (a divergence that reaches the blow-up threshold
near t_final, a shared dopri5 step sequence, noise that steers a marginal loop) can change its
answer under any rounding-level change, and no setting can be asked to reproduce it. Where two
settings disagree, the harness re-runs those configurations under the first setting with every
continuous input perturbed by PERTURB_ULPS ulps (two random sign patterns): a sample whose answer
moves beyond the tolerances under that perturbation is rounding-sensitive. Differences between
settings on rounding-sensitive samples are counted and reported; any difference on a sample that
is not rounding-sensitive fails the configuration.

Settings: "none" (XLA's defaults, one CPU device: QUAVJAX_XLA=0, XLA_FLAGS empty) and "quavjax"
(what importing quavjax and the command line both choose: quavjax._xla; the test suite checks
that the two choose the same). Any XLA setting can be added with --setting NAME=FLAGS.
"""

from __future__ import annotations

import argparse
import os
import itertools
import json
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

MODELS = ("intermediary", "ideal_attitude", "full")
LAWS = ("scalar", "matrix")
INTEGRATORS = ("rk4", "rk4_compensated", "dopri5")
DISTURBANCES = ("none", "gusts", "noise", "delay")
DTYPES = ("float32", "float64")
# Cross-setting tolerance on the metrics of samples ok in both. Fixed-step RK4: float rounding
# (a max or sum over hundreds of steps). dopri5: its accept/reject decisions are a discontinuous
# function of rounding, so a different rounding can take another step sequence: then the
# answers agree to the solver's tolerance, not to rounding (1e3 x its rtol |x| + atol; atol = rtol).
RTOL = {"float32": 1e-4, "float64": 1e-9}
ATOL = {"float32": 1e-5, "float64": 1e-11}
SOLVER_RTOL = {"float32": 1e-5, "float64": 1e-8}
RTOL_DOPRI5 = {k: 1e3 * v for k, v in SOLVER_RTOL.items()}
ATOL_DOPRI5 = RTOL_DOPRI5
# fail step of a diverging sample: the step at which |state| first passes blowup moves with
# rounding once the growth is fast; allowed to move by this fraction of the horizon
FAIL_STEP_FRAC = 0.02
# the rounding envelope: continuous inputs times (1 +- PERTURB_ULPS eps), PERTURB_SEEDS sign patterns
PERTURB_ULPS = 4
PERTURB_SEEDS = (1, 2)
ESCALATE_TO = 6  # a configuration still unexplained after PERTURB_SEEDS gets sign patterns up to this
NOT_PERTURBED = ("dist_seed", "noise_period", "delay")  # a seed, and times that pick sensor/delay steps
REFERENCE = {"full": {"kind": "hover", "point": [0.0, 0.0, 1.0]}}  # the others: the paper's helix

SETTINGS = {"none": {"QUAVJAX_XLA": "0", "XLA_FLAGS": ""}, "quavjax": {}}


def full_matrix():
    out = []
    for m, law, integ, dist, dt in itertools.product(MODELS, LAWS, INTEGRATORS, DISTURBANCES, DTYPES):
        if integ == "dopri5" and dist == "noise":
            continue  # refused by simulate_batch (a piecewise-constant random input)
        out.append(dict(model=m, law=law, integrator=integ, disturbance=dist, dtype=dt))
    return out


def covering_matrix():
    """Every pair of factor values appears in some row (a strength-2 covering array), greedy."""
    rows = full_matrix()
    factors = ("model", "law", "integrator", "disturbance", "dtype")
    need = set()
    for r in rows:
        for a, b in itertools.combinations(factors, 2):
            need.add((a, r[a], b, r[b]))
    chosen = []
    while need:
        best = max(rows, key=lambda r: sum((a, r[a], b, r[b]) in need for a, b in itertools.combinations(factors, 2)))
        chosen.append(best)
        for a, b in itertools.combinations(factors, 2):
            need.discard((a, best[a], b, best[b]))
    return chosen


def ci_matrix():
    """What CI runs: every (model, integrator) pair once (9 rows), each row's law, disturbance and
    dtype chosen greedily to cover as many of the other factor pairs as 9 rows can, so every
    value of every factor appears. The full matrix (and covering_matrix, every pair of every two
    factors: 14 rows) is run for every change to the numerics, not in each CI run."""
    rows = full_matrix()
    factors = ("model", "law", "integrator", "disturbance", "dtype")
    pairs = lambda r: {(a, r[a], b, r[b]) for a, b in itertools.combinations(factors, 2)}  # noqa: E731
    need = set().union(*map(pairs, rows))
    chosen = []
    for m, integ in itertools.product(MODELS, INTEGRATORS):
        cands = [r for r in rows if r["model"] == m and r["integrator"] == integ]
        best = max(cands, key=lambda r: len(pairs(r) & need))
        chosen.append(best)
        need -= pairs(best)
    return chosen


def name_of(c):
    return "-".join(c[k] for k in ("model", "law", "integrator", "disturbance", "dtype"))


# --------------------------------------------------------------------------- worker (one process)


def batch_for(c, n, seed=0):
    """The seeded batch: gains from nearly unstable to stiff, damping of both signs, scattered
    initial conditions, so that every status occurs (ok, diverged, sometimes non-finite)."""
    import jax.numpy as jnp
    import numpy as np

    import quavjax as q

    if c["model"] == "full":  # its attitude loop holds only moderate gains near hover (issue 13)
        ranges = dict(kappa1=(0.6, 5.0), kappa2=(1.1, 8.0), K=(-0.5, 1.0), p0=(-0.3, 0.3), v0=(-0.3, 0.3))
    else:
        ranges = dict(kappa1=(0.05, 25.0), kappa2=(1.1, 15.0), K=(-4.0, 1.0), p0=(-1.0, 1.0), v0=(-1.0, 1.0))
    spec = q.UncertaintySpec.from_dict({"design": "random", "fields": {
        k: {"kind": "uniform", "low": lo, "high": hi} for k, (lo, hi) in ranges.items()}})
    b = q.sample(spec, n, seed=seed)
    rng = np.random.default_rng(seed + 1)
    if c["disturbance"] == "gusts":
        b = b.replace(gust_std=jnp.asarray(rng.uniform(0.0, 2.0, (n, 3))), gust_omega=jnp.full(n, 1.0))
    elif c["disturbance"] == "noise":
        b = b.replace(noise_p=jnp.full((n, 3), 0.01), noise_v=jnp.full((n, 3), 0.02), noise_period=jnp.full(n, 0.02),
                      dist_seed=jnp.asarray(np.arange(n) % 7, float))
    elif c["disturbance"] == "delay":
        b = b.replace(delay=jnp.asarray(rng.uniform(0.02, 0.1, n)))
    return b


def perturbed(b, seed, ulps=PERTURB_ULPS):
    """The batch with every continuous input field multiplied by (1 +- ulps eps), random signs."""
    import jax.numpy as jnp
    import numpy as np

    from quavjax.params import field_names

    rng = np.random.default_rng(1000 + seed)
    new = {}
    for k in field_names():
        x = jnp.asarray(getattr(b, k))
        if k in NOT_PERTURBED or not jnp.issubdtype(x.dtype, jnp.floating):
            continue
        sign = jnp.asarray(rng.choice([-1.0, 1.0], size=x.shape), x.dtype)
        new[k] = x * (1 + ulps * jnp.finfo(x.dtype).eps * sign)
    return b.replace(**new)


def run_config(c, n, t_final, dt, n_traced, perturb=None):
    """The config's batch under simulate_batch (twice: the repeat check), or with perturb=seed
    once, perturbed, without traces. Returns (table, traces, repeat_differs, wall_s, devices)."""
    import jax
    import numpy as np

    import quavjax as q

    kw = dict(t_final=t_final, dt=dt, model=c["model"], law=c["law"], progress=False,
              integrator="dopri5" if c["integrator"] == "dopri5" else "rk4",
              compensated=c["integrator"] == "rk4_compensated",
              save_traces=n_traced, worst_traces=n_traced, trace_every=1)
    if c["integrator"] == "dopri5":
        kw.update(rtol=SOLVER_RTOL[c["dtype"]], max_steps=20_000)
    kw["reference"] = REFERENCE.get(c["model"])
    if perturb is not None:
        kw.update(save_traces=0, worst_traces=0)
    with jax.enable_x64(c["dtype"] == "float64"):
        b = batch_for(c, n)
        if perturb is not None:
            b = perturbed(b, perturb)
        t0 = time.perf_counter()
        r1 = q.simulate_batch(b, **kw)
        wall = time.perf_counter() - t0
        table = {k: np.asarray(v) for k, v in r1.table.items()}
        if perturb is not None:
            return table, {}, [], wall, len(jax.devices())
        r2 = q.simulate_batch(b, **kw)
    repeat = sorted(k for k in table if not np.array_equal(table[k], np.asarray(r2.table[k]), equal_nan=True))
    return table, dict(r1.traces), repeat, wall, len(jax.devices())


def worker(configs, n, t_final, dt, n_traced, out_dir, perturb=()):
    import jax
    import numpy as np

    import quavjax  # noqa: F401  (applies quavjax's settings unless QUAVJAX_XLA=0)
    from quavjax import _xla

    info = {"xla": _xla.status(), "configs": {}}
    for c in configs:
        nm = name_of(c)
        for seed in perturb:  # the rounding envelope only
            table, _, _, wall, _ = run_config(c, n, t_final, dt, n_traced, perturb=seed)
            np.savez(os.path.join(out_dir, f"{nm}.p{seed}.table.npz"), **table)
            print(f"  {nm} perturbed ({seed}): {wall:.1f} s", flush=True)
            jax.clear_caches()
        if perturb:
            continue
        table, traces, repeat, wall, ndev = run_config(c, n, t_final, dt, n_traced)
        np.savez(os.path.join(out_dir, nm + ".table.npz"), **table)
        np.savez(os.path.join(out_dir, nm + ".traces.npz"), **traces)
        info["configs"][nm] = {"repeat_differs": repeat, "wall_s": wall, "devices": ndev}
        _write_info(out_dir, info)  # as it goes: a stopped worker's finished configurations stay usable
        jax.clear_caches()  # hundreds of compiled programs in one process exhaust LLVM's JIT memory maps
        print(f"  {nm}: {wall:.1f} s, statuses {np.bincount(table['status'], minlength=4).tolist()}", flush=True)
    _write_info(out_dir, info)


def _write_info(out_dir, info):
    tmp = os.path.join(out_dir, "info.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(info, fh)
    os.replace(tmp, os.path.join(out_dir, "info.json"))


# --------------------------------------------------------------------------- comparison


METRIC_SKIP = ("sample_index", "status", "fail_step", "fail_time", "n_accepted", "n_rejected")


def _close(a, b, rtol, atol):
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    both_nan = np.isnan(a) & np.isnan(b)
    same_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    with np.errstate(invalid="ignore"):
        ok = np.abs(np.where(np.isfinite(a) & np.isfinite(b), a - b, np.inf)) <= rtol * np.maximum(np.abs(a), np.abs(b)) + atol
    return ok | both_nan | same_inf


def sample_differs(ta, tb, dtype, params, integrator, n_steps):
    """Per sample: True where table b's answer differs from table a's beyond the tolerances
    (status, fail step beyond FAIL_STEP_FRAC of the horizon, a metric of a jointly-ok row);
    and {metric: mask} of the metric differences."""
    import numpy as np

    rtol, atol = ((RTOL_DOPRI5, ATOL_DOPRI5) if integrator == "dopri5" else (RTOL, ATOL))
    rtol, atol = rtol[dtype], atol[dtype]
    shift = np.abs(ta["fail_step"].astype(np.int64) - tb["fail_step"])
    ok = (ta["status"] == 0) & (tb["status"] == 0)
    per_metric = {}
    for k in ta:
        if k in METRIC_SKIP or k in params or ta[k].dtype.kind not in "fi":
            continue
        bad = ~_close(ta[k], tb[k], rtol, atol) & ok
        if bad.any():
            per_metric[k] = bad
    any_metric = np.zeros(len(ta["status"]), bool)
    for m in per_metric.values():
        any_metric |= m
    return (ta["status"] != tb["status"]) | (shift > FAIL_STEP_FRAC * n_steps) | any_metric, per_metric


def within_envelope(runs, tb, dtype, params, integrator, n_steps):
    """Per sample: True where table b's answer lies inside the envelope that the runs (the first
    setting's table and its perturbed re-runs) span: b's status is one of theirs, b's fail step
    within [min, max] of their fail steps +- FAIL_STEP_FRAC of the horizon, and each metric of b
    (where b is ok) within [min, max] of the ok runs' values widened by the tolerance. A sample
    whose answers move under a rounding-level perturbation moves within a range; another setting
    that lands in that range is explained by rounding, one that lands outside it is not."""
    import numpy as np

    rtol, atol = ((RTOL_DOPRI5, ATOL_DOPRI5) if integrator == "dopri5" else (RTOL, ATOL))
    rtol, atol = rtol[dtype], atol[dtype]
    st = np.stack([r["status"] for r in runs])
    inside = (st == tb["status"]).any(axis=0)
    fs = np.stack([r["fail_step"].astype(np.int64) for r in runs])
    failed = fs >= 0
    lo = np.where(failed, fs, np.iinfo(np.int64).max).min(axis=0)
    hi = np.where(failed, fs, -1).max(axis=0)
    slack = FAIL_STEP_FRAC * n_steps
    b_fs = tb["fail_step"].astype(np.int64)
    inside &= (b_fs < 0) | ((b_fs >= lo - slack) & (b_fs <= hi + slack))
    ok_runs = st == 0
    b_ok = tb["status"] == 0
    for k in tb:
        if k in METRIC_SKIP or k in params or tb[k].dtype.kind not in "fi" or k not in runs[0]:
            continue
        v = np.stack([np.asarray(r[k], np.float64) for r in runs])
        good = ok_runs & np.isfinite(v)
        vlo = np.where(good, v, np.inf).min(axis=0)
        vhi = np.where(good, v, -np.inf).max(axis=0)
        b = np.asarray(tb[k], np.float64)
        with np.errstate(invalid="ignore"):
            in_k = ((b >= vlo - (rtol * np.abs(vlo) + atol)) & (b <= vhi + (rtol * np.abs(vhi) + atol))) | \
                _close(runs[0][k], b, rtol, atol)  # within tolerance of the first setting itself
        inside &= ~b_ok | in_k
    return inside


def compare_tables(ta, tb, dtype, params, integrator, n_steps, sensitive=None):
    """Differences of table b against table a: statuses, fail steps, metrics on jointly-ok rows.
    With ``sensitive`` (a per-sample mask of rounding-sensitive samples), "unexplained" counts
    the samples that differ beyond the tolerances and are not rounding-sensitive."""
    import numpy as np

    out = {}
    s_diff = ta["status"] != tb["status"]
    shift = np.abs(ta["fail_step"].astype(np.int64) - tb["fail_step"])
    out["status_differs"] = int(s_diff.sum())
    out["fail_step_differs"] = int((shift > 0).sum())
    out["fail_step_max_shift"] = int(shift.max(initial=0))
    out["fail_step_beyond"] = int((shift > FAIL_STEP_FRAC * n_steps).sum())
    differs, per_metric = sample_differs(ta, tb, dtype, params, integrator, n_steps)
    worst = {}
    for k, bad in per_metric.items():
        a, b = ta[k][bad].astype(float), tb[k][bad].astype(float)
        worst[k] = {"n": int(bad.sum()), "max_rel": float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300)))}
    out["metrics_differ"] = worst
    out["samples_differ"] = int(differs.sum())
    if sensitive is not None:
        out["rounding_sensitive"] = int(sensitive.sum())
        out["differ_sensitive"] = int((differs & sensitive).sum())
    out["unexplained"] = int((differs & ~(sensitive if sensitive is not None else False)).sum())
    out["bitwise"] = all(np.array_equal(ta[k], tb[k], equal_nan=True) for k in ta)
    return out


def from_trace(tr, i, n_steps, dt, settle_step, ult_k0):
    """The default metrics of traced sample i recomputed from its every-step trace (NaN after a
    failure, as simulate_batch writes it)."""
    import numpy as np

    e = np.asarray(tr["e1_norm"][i], np.float64)
    valid = ~np.isnan(e)
    k = np.arange(len(e))
    last = int(np.nonzero(valid)[0][-1]) if valid.any() else 0
    nanmax = lambda x: float(np.nanmax(np.asarray(x, np.float64))) if valid.any() else -np.inf  # noqa: E731
    uz = np.asarray(tr["Uz"][i], np.float64)
    after = valid & (k >= settle_step)
    ult = valid & (k >= ult_k0)
    return {
        "rms_e1": float(np.sqrt(np.nansum(e * e) / (n_steps + 1))),
        "max_e1": nanmax(e),
        "final_e1": float(e[last]),
        "max_e1_after": float(np.max(e[after])) if after.any() else np.nan,
        "ultimate_e1": float(np.max(e[ult])) if ult.any() else 0.0,
        "max_U": nanmax(tr["U_norm"][i]),
        "max_thrust": nanmax(tr["thrust"][i]),
        "max_tilt": nanmax(tr["tilt"][i]),
        "time_uz_nonpos": float(np.sum((uz <= 0) & valid & (k < n_steps)) * dt),
        "max_adapt": nanmax(np.abs(np.asarray(tr["adapt"][i], np.float64))),
        "max_nn": nanmax(np.abs(np.asarray(tr["nn_term"][i], np.float64))),
        "max_L2": nanmax(tr["L2"][i]),
    }


def trace_vs_table(table, traces, dtype, n_steps, dt):
    """Traced samples whose status, fail step or recomputed metrics disagree with the table."""
    import numpy as np

    settle = int(min(max(round(0.5 * n_steps), 0), n_steps))
    ult_k0 = n_steps - int(round(0.25 * n_steps))
    tol = {"float32": 2e-4, "float64": 1e-9}[dtype]  # a float32 trace vs a float32 streaming sum
    out = {"n_traced": int(len(traces["sample_index"])), "status": 0, "fail_step": 0, "metrics": {},
           "not_bitwise": int(np.sum(~traces["reproduces_table"]))}  # simulate_batch's own bit check
    for i, s in enumerate(traces["sample_index"]):
        if traces["status"][i] != table["status"][s]:
            out["status"] += 1
        if traces["fail_step"][i] != table["fail_step"][s]:
            out["fail_step"] += 1
        rec = from_trace(traces, i, n_steps, dt, settle, ult_k0)
        for k, v in rec.items():
            t = float(table[k][s])
            if np.isnan(v) and np.isnan(t):
                continue
            if not abs(v - t) <= tol * max(abs(v), abs(t)) + ATOL[dtype] * 10 and not (np.isinf(v) and v == t):
                out["metrics"].setdefault(k, 0)
                out["metrics"][k] += 1
    return out


def run_settings(configs, settings, n, t_final, dt, n_traced, work, parallel=True, perturb=(), wait=True):
    """One fresh worker process per setting (run side by side: compilation is mostly one core
    each); returns {setting: (out_dir, info)}. wait=False (one setting): returns a function
    that waits for it and returns its out_dir."""
    procs = {}
    for name, env_over in settings.items():
        d = os.path.join(work, name.replace(" ", "_"))
        os.makedirs(d, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "QUAVJAX_XLA", "JAX_NUM_CPU_DEVICES")}
        env.update(env_over)
        env.setdefault("JAX_PLATFORMS", "cpu")
        env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
        args = json.dumps(dict(configs=configs, n=n, t_final=t_final, dt=dt, n_traced=n_traced, out_dir=d,
                               perturb=list(perturb)))
        log = open(os.path.join(d, "worker.log"), "w")
        procs[name] = (d, log, subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", args], env=env,
                                                text=True, stdout=log, stderr=subprocess.STDOUT))
        if not parallel:
            procs[name][2].wait()
    if not wait:
        (name,) = procs
        return lambda: _finish(name, *procs[name])[0]
    return {name: _finish(name, *v) for name, v in procs.items()}


def _finish(name, d, log, p):
    """Wait for one setting's worker; (out_dir, info)."""
    rc = p.wait()
    log.close()
    with open(os.path.join(d, "worker.log")) as fh:
        text = fh.read()
    print(f"setting {name!r}:\n{text}", flush=True)
    if rc:
        raise RuntimeError(f"worker for setting {name!r} failed:\n{text[-4000:]}")
    with open(os.path.join(d, "info.json")) as fh:
        return d, json.load(fh)


def harness(configs, settings=None, n=64, t_final=2.0, dt=0.01, n_traced=4, work=None,
            perturb_seeds=PERTURB_SEEDS, reuse=False, escalate_to=ESCALATE_TO):
    """Run and compare (the envelope with the sign patterns perturb_seeds, each its own
    process); returns a JSON-able report with one row per configuration. reuse: score the
    tables a finished run left in work (its envelope re-run only where it is missing)."""
    import numpy as np

    settings = dict(SETTINGS if settings is None else settings)
    if reuse:  # rescore a finished run's saved tables (work holds <setting>/ and envelope/)
        runs = {}
        for name in settings:
            d = os.path.join(work, name.replace(" ", "_"))
            with open(os.path.join(d, "info.json")) as fh:
                runs[name] = (d, json.load(fh))
    else:
        work = work or tempfile.mkdtemp(prefix="quavjax-diff-")
        runs = run_settings(configs, settings, n, t_final, dt, n_traced, work)
    names = list(settings)
    n_steps = round(t_final / dt)
    rows = []
    from quavjax.params import field_names

    params = set(field_names())
    for c in configs:
        nm = name_of(c)
        row = {"config": nm, **c, "settings": {}, "pairs": {}}
        tabs = {}
        for s in names:
            d, info = runs[s]
            with np.load(os.path.join(d, nm + ".table.npz")) as z:
                tabs[s] = {k: z[k] for k in z.files}
            with np.load(os.path.join(d, nm + ".traces.npz")) as z:
                tr = {k: z[k] for k in z.files}
            ci = info["configs"][nm]
            row["settings"][s] = {
                "xla_flags": info["xla"]["xla_flags"], "devices": ci["devices"], "wall_s": ci["wall_s"],
                "statuses": np.bincount(tabs[s]["status"], minlength=4).tolist(),
                "repeat_differs": ci["repeat_differs"],
                "trace_vs_table": trace_vs_table(tabs[s], tr, c["dtype"], n_steps, dt),
            }
        row["_tables"] = tabs
        rows.append(row)
    pair_args = lambda c: (c["dtype"], params, c["integrator"], n_steps)  # noqa: E731
    for c, row in zip(configs, rows):
        for a, b in itertools.combinations(names, 2):
            row["pairs"][f"{a} vs {b}"] = compare_tables(row["_tables"][a], row["_tables"][b], *pair_args(c))
    # the rounding envelope of the configurations where settings disagree (under the first setting)
    # the rounding envelope of the configurations where settings disagree (under the first
    # setting): perturb_seeds sign patterns; a configuration still unexplained then gets more
    # patterns, up to escalate_to (a better estimate of its rounding range where it matters)
    first = names[0]
    env_root = os.path.join(work, "envelope")
    env_tables = {}  # config name -> [first setting's table, perturbed tables...]

    def unexplained(c):
        return any(p["unexplained"] for p in rows[configs.index(c)]["pairs"].values())

    def run_envelope(cs, seeds):
        def have(seed):
            return reuse and all(os.path.exists(os.path.join(env_root, f"{first}-p{seed}", f"{name_of(c)}.p{seed}.table.npz"))
                                 for c in cs)

        waits = {seed: (lambda seed=seed: os.path.join(env_root, f"{first}-p{seed}")) if have(seed) else
                 run_settings(cs, {f"{first}-p{seed}": settings[first]}, n, t_final, dt, n_traced,
                              env_root, perturb=(seed,), wait=False)
                 for seed in seeds}  # one process per sign pattern, side by side
        dirs = {seed: wait() for seed, wait in waits.items()}
        for c in cs:
            nm = name_of(c)
            row = rows[configs.index(c)]
            env_tables.setdefault(nm, [row["_tables"][first]])
            for seed in seeds:
                with np.load(os.path.join(dirs[seed], f"{nm}.p{seed}.table.npz")) as z:
                    env_tables[nm].append({k: z[k] for k in z.files})
            score_envelope(c, row)
            row["perturb_seeds"] = sorted(set(row.get("perturb_seeds", [])) | set(seeds))

    def score_envelope(c, row):
        tabs = env_tables[name_of(c)]
        base = tabs[0]
        sensitive = np.zeros(len(base["status"]), bool)
        for t in tabs[1:]:
            sensitive |= sample_differs(base, t, *pair_args(c))[0]
        row["rounding_sensitive"] = np.nonzero(sensitive)[0].tolist()
        for a, b in itertools.combinations(names, 2):
            # explained: a rounding-sensitive sample, or one whose answer under b lies inside the
            # range the envelope spans (a pair not led by the first setting: sensitivity only)
            inside = (within_envelope(tabs, row["_tables"][b], *pair_args(c)) if a == first
                      else np.zeros_like(sensitive))
            p = compare_tables(row["_tables"][a], row["_tables"][b], *pair_args(c), sensitive=sensitive | inside)
            p["differ_explained"] = p.pop("differ_sensitive")
            p["rounding_sensitive"] = int(sensitive.sum())
            differs = sample_differs(row["_tables"][a], row["_tables"][b], *pair_args(c))[0]
            p["within_envelope"] = int((differs & inside & ~sensitive).sum())  # explained by the range only
            row["pairs"][f"{a} vs {b}"] = p

    need = [c for c in configs if unexplained(c)]
    if need:
        run_envelope(need, tuple(perturb_seeds))
        more = tuple(range(max(perturb_seeds) + 1, escalate_to + 1))
        still = [c for c in need if unexplained(c)]
        if still and more:
            run_envelope(still, more)
    for row in rows:
        del row["_tables"]
        row["ok"] = row_ok(row)
    return {"n": n, "t_final": t_final, "dt": dt, "settings": settings, "perturb_ulps": PERTURB_ULPS,
            "perturb_seeds": list(perturb_seeds), "escalate_to": escalate_to, "rows": rows,
            "all_ok": all(r["ok"] for r in rows)}


def row_ok(row):
    for s in row["settings"].values():
        tv = s["trace_vs_table"]
        if s["repeat_differs"] or tv["status"] or tv["fail_step"] or tv["metrics"] or tv["not_bitwise"]:
            return False
    return not any(p["unexplained"] for p in row["pairs"].values())


def print_report(rep):
    names = list(rep["settings"])
    print(f"\nN = {rep['n']}, t_final = {rep['t_final']} s, dt = {rep['dt']} s; settings: "
          + "; ".join(f"{k} = {v or 'quavjax._xla'}" for k, v in rep["settings"].items()))
    print("| configuration | statuses ok/div/nonfin/unfin | " + " | ".join(f"{p}: status, fail step, metrics"
          for p in rep["rows"][0]["pairs"]) + " | repeat | trace vs table (status, fail step, metrics, not bitwise) |")
    print("|---|---|" + "---|" * len(rep["rows"][0]["pairs"]) + "---|---|")
    for r in rep["rows"]:
        st = r["settings"][names[0]]["statuses"]
        def fmt(p):
            m = "; ".join(f"{k} {v['n']} (rel {v['max_rel']:.1e})" for k, v in p["metrics_differ"].items())
            same = " (bitwise)" if p.get("bitwise") else ""
            env = (f"; rounding-sensitive {p['rounding_sensitive']}, differ inside the envelope's range only "
                   f"{p.get('within_envelope', 0)}, differ but explained "
                   f"{p.get('differ_explained', p.get('differ_sensitive'))}" if "rounding_sensitive" in p else "")
            return (f"{p['status_differs']}, {p['fail_step_differs']} (max shift {p['fail_step_max_shift']}), "
                    f"{m or 0}{same}{env}; unexplained {p['unexplained']}")

        pairs = " | ".join(fmt(p) for p in r["pairs"].values())
        rep_d = ", ".join(f"{s}: {'bitwise' if not v['repeat_differs'] else 'DIFFERS ' + ','.join(v['repeat_differs'])}"
                          for s, v in r["settings"].items())
        tv = ", ".join(f"{s}: {v['trace_vs_table']['status']}/{v['trace_vs_table']['fail_step']}/"
                       f"{sum(v['trace_vs_table']['metrics'].values())}/{v['trace_vs_table']['not_bitwise']} of "
                       f"{v['trace_vs_table']['n_traced']}" for s, v in r["settings"].items())
        print(f"| {r['config']} | {'/'.join(map(str, st))} | {pairs} | {rep_d} | {tv} |")
    n_env = sum("rounding_sensitive" in r for r in rep["rows"])
    n_sens = sum(len(r.get("rounding_sensitive", ())) for r in rep["rows"])
    n_more = sum(len(r.get("perturb_seeds", ())) > len(rep["perturb_seeds"]) for r in rep["rows"])
    print(f"\n{sum(r['ok'] for r in rep['rows'])}/{len(rep['rows'])} configurations pass; {n_env} needed the "
          f"rounding envelope ({n_sens} rounding-sensitive samples of {rep['n'] * n_env}, inputs perturbed by "
          f"{rep['perturb_ulps']} ulps, {len(rep['perturb_seeds'])} sign patterns"
          + (f"; {n_more} of them with up to {rep['escalate_to']}" if n_more else "") + ")")
    print(f"all configurations agree: {rep['all_ok']}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--ci", action="store_true", help="every (model, integrator) pair at N = 64 (CI)")
    ap.add_argument("--pairs", action="store_true", help="every pair of factor values (a covering array) at N = 64")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--only", default=None, help="run only configurations whose name contains this "
                    "(comma-separated: any of these)")
    ap.add_argument("--perturb-seeds", type=int, default=None,
                    help=f"sign patterns of the rounding envelope (default {len(PERTURB_SEEDS)})")
    ap.add_argument("--escalate-to", type=int, default=ESCALATE_TO,
                    help=f"sign patterns for a configuration still unexplained (default {ESCALATE_TO})")
    ap.add_argument("--setting", action="append", default=[], help="NAME=XLA_FLAGS: an extra setting to compare")
    ap.add_argument("--json", default=None, help="write the report here")
    ap.add_argument("--rescore", default=None, metavar="WORK",
                    help="score the tables a finished run left in WORK (its quavjax-diff-* folder) again")
    ns = ap.parse_args(argv)
    if ns.worker:
        a = json.loads(ns.worker)
        worker(a["configs"], a["n"], a["t_final"], a["dt"], a["n_traced"], a["out_dir"], a.get("perturb", ()))
        return 0
    configs = ci_matrix() if ns.ci else covering_matrix() if ns.pairs else full_matrix()
    if ns.only:
        configs = [c for c in configs if any(o in name_of(c) for o in ns.only.split(","))]
    seeds = tuple(range(1, ns.perturb_seeds + 1)) if ns.perturb_seeds else PERTURB_SEEDS
    n = ns.n or (64 if ns.ci or ns.pairs else 2048)
    settings = dict(SETTINGS)
    for s in ns.setting:
        k, _, v = s.partition("=")
        settings[k] = {"QUAVJAX_XLA": "0", "XLA_FLAGS": v}
    t0 = time.perf_counter()
    if ns.rescore:
        import numpy as np

        first = os.path.join(ns.rescore, "none")
        configs = [c for c in configs if os.path.exists(os.path.join(first, name_of(c) + ".table.npz"))]
        with np.load(os.path.join(first, name_of(configs[0]) + ".table.npz")) as z:
            n = len(z["status"])
        settings = {k: settings.get(k, {}) for k in ["none", "quavjax"] + sorted(
            d for d in os.listdir(ns.rescore) if d not in ("none", "quavjax", "envelope"))}
        env = os.path.join(ns.rescore, "envelope")
        found = sorted(int(d.rsplit("-p", 1)[1]) for d in os.listdir(env)) if os.path.isdir(env) else []
        seeds = tuple(found) if not ns.perturb_seeds else seeds
    rep = harness(configs, settings, n=n, t_final=ns.t_final, dt=ns.dt, perturb_seeds=seeds,
                  work=ns.rescore, reuse=bool(ns.rescore), escalate_to=ns.escalate_to)
    rep["wall_s"] = time.perf_counter() - t0
    print_report(rep)
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump(rep, fh, indent=1)
    return 0 if rep["all_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
