"""Differential test of the windowed basis sum: the paper's basis summed over the 8 centres nearest
chi's diagonal projection (basis.WindowedBasis, what paper_basis() and full.attitude_basis() give)
against the same centres summed one by one (basis.DiagonalBasis), for every configuration the
product offers: no answer may change beyond rounding.

    python benchmarks/basis_differential.py             # the covering rows + the CI rows (23), N = 64
    python benchmarks/basis_differential.py --full      # every configuration (132 rows)
    python benchmarks/basis_differential.py --n 256 --json out.json

The batches, tolerances and the rounding envelope are benchmarks/differential.py's (its module
docstring), the two formulas standing where it puts two XLA settings, both in this one process:
per configuration, the same seeded batch runs with each basis (the position basis through
simulate_batch's ``basis``, the full model's attitude basis by replacing full.attitude_basis for
the every-centre run); where they disagree beyond the tolerances, the windowed run is repeated with
every continuous input perturbed by a few ulps, and a sample whose answer moves under that
perturbation, or whose every-centre answer lies inside the range the perturbed runs span, is
rounding-sensitive (explained). Any other difference fails the configuration (exit status 1).

The NN term is tiny on most of these loops (the paper's chi stays far from the centres: S ~ 1e-12),
so the tolerances' absolute floor would let any S through; the column that carries S itself,
max_nn = max |gamma psi_hat S|, is therefore also compared relative only (no floor), at the same
relative tolerance. With that, a window of one centre (basis.WINDOW = 1) fails the paper's loop.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RELATIVE_ONLY = ("max_nn",)  # compared without the absolute floor (module docstring)


@contextlib.contextmanager
def every_centre_attitude_basis():
    """full.attitude_basis returning the same centres as a DiagonalBasis (summed one by one)."""
    from quavjax import basis as rbf
    from quavjax import full

    orig = full.attitude_basis

    def every(*a, **kw):
        b = orig(*a, **kw)
        return rbf.DiagonalBasis(b.centres, b.width)

    full.attitude_basis = every
    try:
        yield
    finally:
        full.attitude_basis = orig


def setup(c, n, t_final, dt, perturb=None, adjust=None):
    """(simulate_batch's keyword arguments, the seeded batch) of configuration c, as
    differential.py runs it; changed by adjust(batch, n) where given, then perturbed by
    PERTURB_ULPS with sign pattern ``perturb``. Call inside jax.enable_x64(c["dtype"] == "float64")."""
    import differential as D

    kw = dict(t_final=t_final, dt=dt, model=c["model"], law=c["law"], progress=False,
              integrator="dopri5" if c["integrator"] == "dopri5" else "rk4",
              compensated=c["integrator"] == "rk4_compensated", reference=D.REFERENCE.get(c["model"]))
    if c["integrator"] == "dopri5":
        kw.update(rtol=D.SOLVER_RTOL[c["dtype"]], max_steps=20_000)
    b = D.batch_for(c, n)
    b = b if adjust is None else adjust(b, n)
    return kw, (b if perturb is None else D.perturbed(b, perturb))


def table_within(c, n, t_final, dt, perturb=None, within=None, adjust=None):
    """The configuration's table (setup's batch), run inside the context manager ``within()``
    where given: the formula differentials that swap a function of quavjax for its reference.
    The compiled programs are cleared first (both runs trace the same function differently)."""
    import jax
    import numpy as np

    import quavjax as q

    with jax.enable_x64(c["dtype"] == "float64"):
        kw, b = setup(c, n, t_final, dt, perturb, adjust)
        jax.clear_caches()
        with within() if within is not None else contextlib.nullcontext():
            r = q.simulate_batch(b, **kw)
        return {k: np.asarray(v) for k, v in r.table.items()}


def swapped(within, names, adjust=None):
    """compare_row(c, n, t_final, dt) of a formula differential: one row scored by ``compare``,
    whose runs are the configuration's table with quavjax as it is (which = names[0]) and inside
    the context manager within() that swaps in the reference formula (names[1]). adjust(c): the
    batch adjustment of that row (``setup``), or None."""

    def run(c, n, t_final, dt, which, perturb=None):
        return table_within(c, n, t_final, dt, perturb, within=None if which == names[0] else within,
                            adjust=adjust(c) if adjust is not None else None)

    def compare_row(c, n, t_final, dt):
        return compare(c, n, t_final, dt, run=run, which=names, relative_only=())

    return compare_row


def run(c, n, t_final, dt, which, perturb=None):
    """The configuration's table with the window (which="window") or every centre ("every")."""
    import jax
    import numpy as np

    import quavjax as q
    from quavjax import basis as rbf

    with jax.enable_x64(c["dtype"] == "float64"):
        kw, b = setup(c, n, t_final, dt, perturb)
        window = rbf.paper_basis()
        assert type(window) is rbf.WindowedBasis
        if which == "window":
            r = q.simulate_batch(b, basis=window, **kw)
        else:
            with every_centre_attitude_basis():
                r = q.simulate_batch(b, basis=rbf.DiagonalBasis(window.centres, window.width), **kw)
        return {k: np.asarray(v) for k, v in r.table.items()}


def compare(c, n, t_final, dt, run=run, which=("window", "every"), relative_only=RELATIVE_ONLY):
    """One configuration's row: run(c, n, t_final, dt, which[0]) (the formula under test, also
    the one perturbed for the rounding envelope) against which[1], scored as differential.py
    scores two settings; the columns in relative_only also relative only (module docstring)."""
    import numpy as np

    import differential as D
    from quavjax.params import field_names

    n_steps = round(t_final / dt)
    args = (c["dtype"], set(field_names()), c["integrator"], n_steps)
    tw, te = run(c, n, t_final, dt, which[0]), run(c, n, t_final, dt, which[1])
    row = {"config": D.name_of(c), **c, "statuses": np.bincount(tw["status"], minlength=4).tolist()}
    p = D.compare_tables(tw, te, *args)
    seeds = []
    if p["unexplained"]:
        tabs = [tw]
        for seed in range(1, D.ESCALATE_TO + 1):
            seeds.append(seed)
            tabs.append(run(c, n, t_final, dt, which[0], perturb=seed))
            sensitive = np.zeros(len(tw["status"]), bool)
            for t in tabs[1:]:
                sensitive |= D.sample_differs(tw, t, *args)[0]
            inside = D.within_envelope(tabs, te, *args)
            p = D.compare_tables(tw, te, *args, sensitive=sensitive | inside)
            p["rounding_sensitive"] = int(sensitive.sum())
            if not p["unexplained"] and seed >= max(D.PERTURB_SEEDS):
                break
    # S itself: max_nn relative only, on the jointly ok samples that are not rounding-sensitive
    rtol = (D.RTOL_DOPRI5 if c["integrator"] == "dopri5" else D.RTOL)[c["dtype"]]
    ok = (tw["status"] == 0) & (te["status"] == 0)
    if seeds:
        ok &= ~sensitive
    s_bad = {}
    for k in relative_only:
        a, b = tw[k].astype(np.float64), te[k].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            bad = ok & ~(np.abs(a - b) <= rtol * np.maximum(np.abs(a), np.abs(b)))
        s_bad[k] = {"n": int(bad.sum()), "max_rel": float(np.max(np.abs(a - b)[ok] / np.maximum(np.abs(b[ok]), 1e-300),
                                                                initial=0.0))}
    row.update(p, perturb_seeds=seeds, relative_only=s_bad,
               ok=p["unexplained"] == 0 and not any(v["n"] for v in s_bad.values()))
    return row


def cli(argv, doc, select, compare_row, what="configurations", extra=lambda row: ""):
    """The command line shared by the formula differentials: parse --full / --n / --t-final /
    --dt / --only / --skip / --json, run compare_row(c, n, t_final, dt) for every configuration that
    select(configs) keeps, print a line per row and the summary, write the report; exit status
    1 if any row has a difference beyond rounding. extra(row): text added to a row's line."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="every configuration (differential.full_matrix)")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--only", default="", help="run the rows whose name contains this text")
    ap.add_argument("--skip", default="", help="comma-separated row names not to run (rows already run)")
    ap.add_argument("--json", default="", help="write the report here")
    ns = ap.parse_args(argv)
    if ns.n < 1:
        ap.error(f"--n must be >= 1, got {ns.n}")
    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import differential as D

    if ns.full:
        configs = D.full_matrix()
    else:  # every pair of factor values, and every (model, integrator) pair
        configs = D.covering_matrix()
        configs += [c for c in D.ci_matrix() if c not in configs]
    skip = {name for name in ns.skip.split(",") if name}
    configs = [c for c in select(configs) if ns.only in D.name_of(c) and D.name_of(c) not in skip]
    rows = []
    for c in configs:
        row = compare_row(c, ns.n, ns.t_final, ns.dt)
        rows.append(row)
        worst = max(row["metrics_differ"].items(), key=lambda kv: kv[1]["max_rel"], default=None)
        print(f"{'ok  ' if row['ok'] else 'FAIL'} {row['config']}: statuses {row['statuses']}, bitwise {row['bitwise']}, "
              f"samples beyond tolerance {row['samples_differ']} (rounding-sensitive "
              f"{row.get('rounding_sensitive', 0)}), unexplained {row['unexplained']}{extra(row)}"
              + (f"; largest metric change {worst[0]} {worst[1]['max_rel']:.1e}" if worst else ""), flush=True)
    bad = [r["config"] for r in rows if not r["ok"]]
    n_bit = sum(r["bitwise"] for r in rows)
    print(f"\n{len(rows)} {what}, N = {ns.n}, {ns.t_final} s at dt = {ns.dt}: {n_bit} bitwise identical, "
          f"{len(rows) - len(bad)} within rounding, {len(bad)} with unexplained differences" + (f": {bad}" if bad else ""))
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump({"n": ns.n, "t_final": ns.t_final, "dt": ns.dt, "rows": rows}, fh, indent=1, default=str)
    return 1 if bad else 0


def main(argv=None):
    return cli(argv, __doc__, lambda configs: configs, compare,
               extra=lambda row: (f"; max_nn relative change {row['relative_only']['max_nn']['max_rel']:.1e} "
                                  f"({row['relative_only']['max_nn']['n']} beyond)"))


if __name__ == "__main__":
    sys.exit(main())
