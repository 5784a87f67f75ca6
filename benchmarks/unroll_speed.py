"""What RK4(unroll=k) buys: simulate_batch with the scan unrolled k times against unroll=1, on the
nominal, disturbed and attitude loops, side by side in one process.

    python benchmarks/unroll_speed.py                    # unroll 2, N = 8192, 1,000 steps
    python benchmarks/unroll_speed.py --unroll 4 --cases nominal,gusts --repeats 5

The API as imported (``import quavjax as q``: its CPU settings, its devices), ``q.simulate_batch``
with its defaults (default metrics, block_size, disturbance="auto"), progress off, RK4 at
dt = 1e-3, float32, on benchmarks/disturbed_speed.py's batches: nominal, gusts, noise, delay, and
the nominal batch on the ideal_attitude model and on the full model (about a hover point). Per
case and unroll: one compile call (timed apart: the unrolled body compiles longer), then
--repeats interleaved rounds. Printed: compile+first call, min wall, the ratios unroll k / 1 of
the min and median walls, and whether the two tables are bitwise equal (the unroll may change
the rounding of fused sums: benchmarks/unroll_differential.py scores it). Writes
benchmarks/results/unroll-speed-<UTC stamp>.json and .md (--no-write: print only).
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ("nominal", "gusts", "noise", "delay", "ideal_attitude", "full")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=8192)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--unroll", type=int, default=2)
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)
    loops = [c for c in ns.cases.split(",") if c]
    bad = [c for c in loops if c not in CASES]
    if bad or ns.unroll < 2 or ns.n < 1 or ns.steps < 1 or ns.repeats < 1:
        ap.error(f"unknown case(s) {bad}" if bad else "--unroll must be >= 2; --n, --steps, --repeats >= 1")

    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import jax
    import numpy as np

    import quavjax as q
    import _rounds
    from disturbed_speed import batches
    from fusion_time import MODEL_CASES  # the attitude models on the nominal batch, as fusion_time runs them

    bs = batches(ns.n)
    kw = dict(t_final=ns.steps * 1e-3, progress=False)
    cases = [f"{c}@{u}" for c in loops for u in (1, ns.unroll)]
    tables = {}

    def run(case):
        loop, u = case.split("@")
        batch = bs[loop] if loop in bs else bs["nominal"]
        r = q.simulate_batch(batch, **kw, **MODEL_CASES.get(loop, {}), solver=q.RK4(dt=1e-3, unroll=int(u)))
        tables[case] = {k: np.asarray(v) for k, v in r.table.items()}
        return {"counts": r.counts()}

    first, walls, info = _rounds.interleaved(cases, run, ns.repeats)
    rows = {}
    for loop in loops:
        a, b = f"{loop}@1", f"{loop}@{ns.unroll}"
        same = all(np.array_equal(tables[a][k], tables[b][k], equal_nan=True) for k in tables[a])
        rows[loop] = {"first_s": [first[a], first[b]], "min_wall_s": [min(walls[a]), min(walls[b])],
                      "ratio_min": min(walls[b]) / min(walls[a]),
                      "ratio_median": float(np.median(walls[b]) / np.median(walls[a])), "bitwise_equal": same,
                      "walls": {"1": walls[a], str(ns.unroll): walls[b]}, "counts": info[b]["counts"]}
    stamp = _rounds.stamp()
    commit = _rounds.git("rev-parse", "--short", "HEAD")
    dirty = bool(_rounds.git("status", "--porcelain", "--", "quavjax"))
    k = ns.unroll
    lines = [f"# RK4 unroll {k} against 1, {stamp}\n",
             f"simulate_batch as imported, N = {ns.n}, {ns.steps} RK4 steps at dt = 1e-3, float32, default metrics; "
             f"{jax.local_device_count()} CPU devices, {os.cpu_count()} CPUs, jax {jax.__version__}, commit {commit}"
             f"{' + uncommitted changes under quavjax/' if dirty else ''}; "
             f"{ns.repeats} interleaved warm rounds. `python benchmarks/unroll_speed.py {' '.join(argv or sys.argv[1:])}`\n",
             f"| loop | compile + first call, unroll 1 / {k} [s] | min wall, unroll 1 / {k} [s] | wall x, min | "
             "wall x, median | tables bitwise equal |", "|---|---|---|---|---|---|"]
    for loop, r in rows.items():
        lines.append(f"| {loop} | {r['first_s'][0]:.1f} / {r['first_s'][1]:.1f} | {r['min_wall_s'][0]:.3f} / "
                     f"{r['min_wall_s'][1]:.3f} | {r['ratio_min']:.2f} | {r['ratio_median']:.2f} | {r['bitwise_equal']} |")
    text = "\n".join(lines)
    print(text)
    if not ns.no_write:
        _rounds.write("unroll-speed", stamp, text, {"n": ns.n, "steps": ns.steps, "unroll": k, "repeats": ns.repeats,
                                                    "commit": commit, "uncommitted_changes": dirty, "jax": jax.__version__,
                                                    "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
