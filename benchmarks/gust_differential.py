"""Differential test of the gusts' fast path: the Monte Carlo loop's gusts (disturbance.sine in
float32, each sinusoid once per step, t_k + dt/2 from the half-angle identity) against the
definition evaluated at every RK4 stage with XLA's own sin (disturbance.gust from t, jnp.sin), for
every configuration with gusts: no answer may change beyond rounding.

    python benchmarks/gust_differential.py              # the covering and CI rows with gusts, N = 64
    python benchmarks/gust_differential.py --full       # every configuration with gusts (36 rows)
    python benchmarks/gust_differential.py --only full-scalar-rk4 --json out.json

The batches, tolerances and rounding envelope are benchmarks/differential.py's, scored by
basis_differential.compare, both runs in this one process: the reference run replaces
disturbance.prepare by "no fast path" (the loop then evaluates gust() and measure() from t at each
stage, as simulate does) and disturbance.sine by jnp.sin. Where the two disagree beyond the
tolerances, the fast-path run is repeated with every continuous input perturbed by a few ulps; a
sample whose answer moves under that perturbation, or whose reference answer lies inside the range
the perturbed runs span, is rounding-sensitive (explained). Any other difference fails the
configuration (exit status 1). The dopri5 rows evaluate gust() from t in both runs (the adaptive
loop has no fast path): there only the sine differs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


@contextlib.contextmanager
def definition_gusts():
    """The disturbances from their definitions at every stage, with jnp.sin."""
    import jax.numpy as jnp

    from quavjax import disturbance as dist

    saved = dist.prepare, dist.sine
    dist.prepare = lambda *a, **kw: None
    dist.sine = jnp.sin
    try:
        yield
    finally:
        dist.prepare, dist.sine = saved


def run(c, n, t_final, dt, which, perturb=None):
    """The configuration's table with the fast path (which="fast") or the definition ("definition")."""
    import jax
    import numpy as np

    import differential as D
    import quavjax as q

    kw = dict(t_final=t_final, dt=dt, model=c["model"], law=c["law"], progress=False,
              integrator="dopri5" if c["integrator"] == "dopri5" else "rk4",
              compensated=c["integrator"] == "rk4_compensated", reference=D.REFERENCE.get(c["model"]))
    if c["integrator"] == "dopri5":
        kw.update(rtol=D.SOLVER_RTOL[c["dtype"]], max_steps=20_000)
    with jax.enable_x64(c["dtype"] == "float64"):
        b = D.batch_for(c, n)
        if perturb is not None:
            b = D.perturbed(b, perturb)
        jax.clear_caches()  # the two runs trace the same function differently
        if which == "fast":
            r = q.simulate_batch(b, **kw)
        else:
            with definition_gusts():
                r = q.simulate_batch(b, **kw)
        return {k: np.asarray(v) for k, v in r.table.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="every configuration with gusts")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--only", default="", help="run the rows whose name contains this text")
    ap.add_argument("--json", default="", help="write the report here")
    ns = ap.parse_args(argv)
    if ns.n < 1:
        ap.error(f"--n must be >= 1, got {ns.n}")
    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import basis_differential as B
    import differential as D

    if ns.full:
        configs = D.full_matrix()
    else:
        configs = D.covering_matrix() + [c for c in D.ci_matrix() if c not in D.covering_matrix()]
    configs = [c for c in configs if c["disturbance"] == "gusts" and ns.only in D.name_of(c)]
    rows = []
    for c in configs:
        row = B.compare(c, ns.n, ns.t_final, ns.dt, run=run, which=("fast", "definition"), relative_only=())
        rows.append(row)
        worst = max(row["metrics_differ"].items(), key=lambda kv: kv[1]["max_rel"], default=None)
        print(f"{'ok  ' if row['ok'] else 'FAIL'} {row['config']}: statuses {row['statuses']}, bitwise {row['bitwise']}, "
              f"samples beyond tolerance {row['samples_differ']} (rounding-sensitive "
              f"{row.get('rounding_sensitive', 0)}), unexplained {row['unexplained']}"
              + (f"; largest metric change {worst[0]} {worst[1]['max_rel']:.1e}" if worst else ""), flush=True)
    bad = [r["config"] for r in rows if not r["ok"]]
    print(f"\n{len(rows)} configurations with gusts, N = {ns.n}, {ns.t_final} s at dt = {ns.dt}: "
          f"{sum(r['bitwise'] for r in rows)} bitwise identical, {len(rows) - len(bad)} within rounding, "
          f"{len(bad)} with unexplained differences" + (f": {bad}" if bad else ""))
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump({"n": ns.n, "t_final": ns.t_final, "dt": ns.dt, "rows": rows}, fh, indent=1, default=str)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
