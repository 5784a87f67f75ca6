"""What the windowed S costs and changes: the closed loop with the paper's basis summed over the 8
centres nearest the diagonal projection of chi (basis.WindowedBasis, what paper_basis() gives)
against the same centres summed one by one (basis.DiagonalBasis), side by side in one process.

    python benchmarks/basis_window.py                  # N = 16384, 2,000 RK4 steps, float32
    python benchmarks/basis_window.py --x64 --repeats 5

The API as imported (``import quavjax as q``: its CPU settings and devices), the benchmark workload
(benchmarks/workload.py: the paper's loop with random gains, damping and initial conditions; helix,
scalar law, intermediary model), RK4 at dt = 1e-3. Cases, each timed once per round, rounds interleaved, the compile call first and apart:

- kernel_every / kernel_window: the bare closed loop as simulate_batch lays it out (benchmarks/
  bench.py's kernel: final states only), every centre / the window;
- batch_every / batch_window: ``q.simulate_batch`` with its default metrics, every centre / the window.

Printed: rates [sample-steps/s] and the window's speed-up over every centre (min and median walls),
and what the window changes in the answer: the largest difference of every table column between
batch_window and batch_every, absolute and relative to the column's scale, and whether the
statuses agree. Writes benchmarks/results/basis-window-<UTC stamp>.json and .md (--no-write: print only).
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ("kernel_every", "kernel_window", "batch_every", "batch_window")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--x64", action="store_true", help="float64 (jax_enable_x64)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)
    for name in ("n", "steps", "repeats"):
        if getattr(ns, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(ns, name)}")

    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import jax

    if ns.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import quavjax as q
    import _rounds
    import workload
    from bench import _blocked_kernel_fn
    from quavjax import basis as rbf
    from quavjax import sim

    dt = 1e-3
    n_dev = jax.local_device_count()
    window = rbf.paper_basis()
    if type(window) is not rbf.WindowedBasis:
        raise SystemExit("paper_basis() is not a WindowedBasis: nothing to compare")
    bases = {"every": rbf.DiagonalBasis(window.centres, window.width), "window": window}
    batch = workload.params_batch(ns.n)
    kw = dict(t_final=ns.steps * dt, dt=dt, progress=False)
    kern, block = _blocked_kernel_fn(jax, ns.steps, dt, 1, ns.n, n_dev, cap=1024)
    setups = {k: sim.make_setup(basis=b) for k, b in bases.items()}
    shares = {k: kern(jax.tree.map(jnp.asarray, batch), s) for k, s in setups.items()}
    tables = {}

    def run(case):
        kind, which = case.split("_")
        if kind == "kernel":
            out = kern(shares[which], setups[which])
            jax.block_until_ready(out)
            return {"final_p_mean": float(np.mean([np.asarray(o.p).mean() for o in out]))}
        r = q.simulate_batch(batch, basis=bases[which], **kw)
        tables[which] = r
        return {"counts": r.counts()}

    first, walls, info = _rounds.interleaved(list(CASES), run, ns.repeats)
    work = ns.n * ns.steps
    rows = _rounds.rate_rows(list(CASES), first, walls, info, work, "kernel_every")
    speed = {k: {"min": rows[f"{k}_window"]["rate_min_wall"] / rows[f"{k}_every"]["rate_min_wall"],
                 "median": rows[f"{k}_window"]["rate_median_wall"] / rows[f"{k}_every"]["rate_median_wall"]}
             for k in ("kernel", "batch")}
    a, b = tables["window"].table, tables["every"].table
    same_status = bool(np.array_equal(np.asarray(a["status"]), np.asarray(b["status"])))
    ok = np.asarray(a["status"]) == 0
    diffs = {}
    for col in a:
        if col in ("status", "fail_step") or not np.issubdtype(np.asarray(a[col]).dtype, np.floating):
            continue
        x, y = np.asarray(a[col], np.float64)[ok], np.asarray(b[col], np.float64)[ok]
        if x.size == 0:
            continue
        d = float(np.nanmax(np.abs(x - y))) if np.isfinite(x - y).any() else float("nan")
        scale = float(np.nanmax(np.abs(y))) or 1.0
        diffs[col] = {"max_abs": d, "max_rel_to_scale": d / scale}
    stamp = _rounds.stamp()
    dtype = "float64" if ns.x64 else "float32"
    commit = _rounds.git("rev-parse", "--short", "HEAD")
    dirty = bool(_rounds.git("status", "--porcelain", "--", "quavjax"))
    head = (f"# The windowed basis sum, {stamp}\n\n"
            f"The workload (random gains), N = {ns.n}, {ns.steps} RK4 steps at dt = 1e-3, {dtype}, blocks of {block}; "
            f"{n_dev} CPU devices, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; jax {jax.__version__}; "
            f"commit {commit}{' + uncommitted changes under quavjax/' if dirty else ''}; {ns.repeats} interleaved "
            f"warm rounds (compile call not counted). `python benchmarks/basis_window.py {' '.join(argv or sys.argv[1:])}`\n")
    worst = max(diffs.items(), key=lambda kv: kv[1]["max_rel_to_scale"]) if diffs else None
    lines = [head] + _rounds.table(list(CASES), rows, "kernel_every") + [
        "",
        f"Window over every centre: kernel {speed['kernel']['min']:.2f}x (min walls), {speed['kernel']['median']:.2f}x "
        f"(median); simulate_batch {speed['batch']['min']:.2f}x / {speed['batch']['median']:.2f}x.",
        f"Answers: statuses {'identical' if same_status else 'DIFFER'}; over the {int(ok.sum())} ok samples, the "
        f"largest change of a column relative to its largest value: "
        + (f"{worst[0]} {worst[1]['max_rel_to_scale']:.1e} ({worst[1]['max_abs']:.2e} absolute)" if worst else "none")
        + "."]
    text = "\n".join(lines)
    print(text)
    if not ns.no_write:
        meta = {"n": ns.n, "steps": ns.steps, "dt": dt, "dtype": dtype, "block": block, "repeats": ns.repeats,
                "devices": n_dev, "cpus": os.cpu_count(), "jax": jax.__version__, "commit": commit,
                "uncommitted_changes": dirty, "rows": rows, "speed_up": speed, "same_status": same_status,
                "column_changes": diffs}
        _rounds.write("basis-window", stamp, text, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
