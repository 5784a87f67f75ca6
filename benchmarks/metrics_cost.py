"""What the table costs: simulate_batch with its default metrics against the bare kernel,
side by side in one process (issue 14, item 3: default metrics >= 90 % of the bare kernel).

    python benchmarks/metrics_cost.py                  # N = 16384, 2,000 steps, float32
    python benchmarks/metrics_cost.py --x64 --repeats 5

The API as imported (``import quavjax as q``: its CPU settings, its devices), on the paper's
loop (``q.paper_params()`` broadcast to N samples, helix, scalar law, intermediary model), RK4
at dt = 1e-3. Cases, each timed once per round, rounds interleaved (a noisy machine hits every
case alike), the compile call first and apart:

- kernel: the bare closed loop as simulate_batch lays it out (one share per device, a loop
  over blocks of block_size samples, vmap of lax.scan over sim.vector_field + RK4): final
  states only; no signals, no status, no blow-up check (benchmarks/bench.py's kernel);
- one_metric: simulate_batch(metrics=["final_e1"]): the engine's own work (signals of each
  state, finiteness and blow-up status, fail step) with the cheapest metric;
- default: simulate_batch with its default metrics (13 Metric objects, 14 columns);
- with --each, also "+<name>": final_e1 and one more default metric, for each of the other 12
  (what each metric costs on its own).

Rate = N x steps / wall [sample-steps/s]; ratio = rate / kernel rate (min walls and median
walls). Writes benchmarks/results/metrics-cost-<UTC stamp>.json and .md.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ("kernel", "one_metric", "default")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--block-size", type=int, default=1024, help="simulate_batch's block_size (its default: 1024)")
    ap.add_argument("--x64", action="store_true", help="float64 (jax_enable_x64)")
    ap.add_argument("--label", default="", help="a name for this run (baseline, final, ...)")
    ap.add_argument("--each", action="store_true", help="also time final_e1 + each other default metric")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)

    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import jax

    if ns.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import quavjax as q
    import _rounds
    from bench import _blocked_kernel_fn
    from quavjax import params as P
    from quavjax import sim
    from quavjax.mc.metrics import default_metrics

    dt = 1e-3
    n_dev = jax.local_device_count()
    batch = P.broadcast_batch(q.paper_params(), ns.n)
    kw = dict(t_final=ns.steps * dt, dt=dt, progress=False, block_size=ns.block_size)
    kern, block = _blocked_kernel_fn(jax, ns.steps, dt, 1, ns.n, n_dev, cap=ns.block_size)
    setup = sim.make_setup()  # the paper's helix and basis, no disturbance
    shares = kern(jax.tree.map(jnp.asarray, batch), setup)

    cases = list(CASES)
    if ns.each:
        cases += ["+" + m.name for m in default_metrics() if m.name != "final_e1"]

    def run(case):
        if case == "kernel":
            out = kern(shares, setup)
            jax.block_until_ready(out)
            return {"final_p_mean": float(np.mean([np.asarray(o.p).mean() for o in out]))}
        metrics = {"one_metric": ["final_e1"], "default": "default"}.get(case) or ["final_e1", case[1:]]
        r = q.simulate_batch(batch, metrics=metrics, **kw)
        return {"counts": r.counts(), "columns": len(r.table)}

    first, walls, info = _rounds.interleaved(cases, run, ns.repeats)
    rows = _rounds.rate_rows(cases, first, walls, info, ns.n * ns.steps, "kernel")
    stamp = _rounds.stamp()
    dtype = "float64" if ns.x64 else "float32"
    commit = _rounds.git("rev-parse", "--short", "HEAD")
    dirty = bool(_rounds.git("status", "--porcelain", "--", "quavjax"))
    head = (f"# Metric cost{' (' + ns.label + ')' if ns.label else ''}, {stamp}\n\n"
            f"Paper's loop, N = {ns.n}, {ns.steps} RK4 steps at dt = 1e-3, {dtype}, blocks of {block}; "
            f"{n_dev} CPU devices, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; commit {commit}"
            f"{' + uncommitted changes under quavjax/' if dirty else ''}; {ns.repeats} interleaved warm rounds "
            f"(compile call not counted). `python benchmarks/metrics_cost.py {' '.join(argv or sys.argv[1:])}`\n")
    met = rows["default"]["ratio_median"] >= 0.9
    lines = [head] + _rounds.table(cases, rows, "kernel") + [
        f"\nTarget (issue 14, item 3): default >= 0.90 x kernel: {'MET' if met else 'NOT MET'} "
        f"({rows['default']['ratio_median']:.2f} median, {rows['default']['ratio_min']:.2f} min)."]
    text = "\n".join(lines)
    print(text)
    if not ns.no_write:
        meta = {"label": ns.label, "n": ns.n, "steps": ns.steps, "dt": dt, "dtype": dtype, "block": block,
                "repeats": ns.repeats, "devices": n_dev, "cpus": os.cpu_count(), "load_avg_at_end": os.getloadavg(),
                "jax": jax.__version__, "commit": commit, "uncommitted_changes": dirty, "rows": rows}
        _rounds.write("metrics-cost", stamp, text, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
