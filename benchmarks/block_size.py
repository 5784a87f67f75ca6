"""simulate_batch's throughput against its block size, and whether the tables change with it.

    python benchmarks/block_size.py                          # N = 16384, 1,000 steps, blocks 1024/2048/4096
    python benchmarks/block_size.py --sizes 1024,4096 --cases nominal,full --repeats 3

The API as imported (``import quavjax as q``: its CPU settings, its devices), ``q.simulate_batch``
with its default metrics, RK4 at dt = 1e-3, float32 unless --x64, on the batches of
benchmarks/disturbed_speed.py (nominal, gusts, noise, delay: the paper's Params broadcast, the
disturbance fields drawn as differential.py draws them) and the nominal batch on the
ideal_attitude and the full model (the full model about a hover point, as differential.py runs
it). Each (case, block size) is one call of ``simulate_batch(..., block_size=b)``: compiled once
(timed apart), then --repeats interleaved rounds of one call each (a noisy machine hits every
setting alike). Printed per case: the rate at each block size (min and median wall) as a ratio
to the first size, and whether every column of the table is bitwise equal to the first size's
(with NaN equal to NaN). Writes benchmarks/results/block-size-<UTC stamp>.json and .md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ("nominal", "gusts", "noise", "delay", "ideal_attitude", "full")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--sizes", default="1024,2048,4096", help="block sizes, the first is the reference")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ",".join(CASES))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--x64", action="store_true", help="float64 (jax_enable_x64)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)
    sizes = [int(s) for s in ns.sizes.split(",")]
    cases = ns.cases.split(",")
    bad = [c for c in cases if c not in CASES]
    if bad or len(set(sizes)) != len(sizes) or min(sizes) < 1:
        ap.error(f"--cases: a subset of {','.join(CASES)} (got {bad}); --sizes: distinct ints >= 1")

    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import jax

    if ns.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import quavjax as q
    import _rounds
    from disturbed_speed import batches
    from fusion_time import MODEL_CASES  # the attitude models' cases, as fusion_time.py runs them

    dt = 1e-3
    bts = batches(ns.n)
    kw = dict(t_final=ns.steps * dt, dt=dt, progress=False)
    settings = [(c, b) for c in cases for b in sizes]
    tables = {}

    def run(setting):
        case, bs = setting
        batch = bts["nominal" if case in MODEL_CASES else case]
        r = q.simulate_batch(batch, block_size=bs, **kw, **MODEL_CASES.get(case, {}))
        tables[setting] = {k: np.asarray(v) for k, v in r.table.items()}
        return {"counts": r.counts()}

    first, walls, _ = _rounds.interleaved(settings, run, ns.repeats)

    work = ns.n * ns.steps
    rows = {}
    for case in cases:
        ref = (case, sizes[0])
        for bs in sizes:
            s = (case, bs)
            same = [k for k in tables[ref] if not np.array_equal(tables[ref][k], tables[s][k], equal_nan=True)]
            rows[f"{case}@{bs}"] = {
                "case": case, "block_size": bs, "walls_s": walls[s], "first_call_s": first[s],
                "rate_min_wall": work / min(walls[s]), "rate_median_wall": work / statistics.median(walls[s]),
                "ratio_min": min(walls[ref]) / min(walls[s]),
                "ratio_median": statistics.median(walls[ref]) / statistics.median(walls[s]),
                "table_bitwise_equal_to_first_size": not same, "columns_differing": same}
    stamp = _rounds.stamp()
    dtype = "float64" if ns.x64 else "float32"
    commit = _rounds.git("rev-parse", "--short", "HEAD")
    dirty = bool(_rounds.git("status", "--porcelain", "--", "quavjax"))
    n_dev = jax.local_device_count()
    lines = [f"# Block size, {stamp}\n",
             f"simulate_batch with its default metrics, N = {ns.n}, {ns.steps} RK4 steps at dt = 1e-3, {dtype}; "
             f"{n_dev} CPU devices, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}; commit {commit}"
             f"{' + uncommitted changes under quavjax/' if dirty else ''}; {ns.repeats} interleaved warm rounds "
             f"(compile call not counted). `python benchmarks/block_size.py {' '.join(argv or sys.argv[1:])}`\n",
             f"| case | block size | M sample-steps/s (min wall) | x block {sizes[0]} (min) | x block {sizes[0]} (median) "
             f"| table bitwise equal to block {sizes[0]} | compile+first call [s] |",
             "|---|---|---|---|---|---|---|"]
    for key, r in rows.items():
        eq = "yes" if r["table_bitwise_equal_to_first_size"] else "no: " + ", ".join(r["columns_differing"])
        lines.append(f"| {r['case']} | {r['block_size']} | {r['rate_min_wall'] / 1e6:.2f} | {r['ratio_min']:.2f} "
                     f"| {r['ratio_median']:.2f} | {eq} | {r['first_call_s']:.1f} |")
    text = "\n".join(lines)
    print(text)
    if not ns.no_write:
        meta = {"n": ns.n, "steps": ns.steps, "dt": dt, "dtype": dtype, "sizes": sizes, "repeats": ns.repeats,
                "devices": n_dev, "cpus": os.cpu_count(), "load_avg_at_end": os.getloadavg(), "jax": jax.__version__,
                "commit": commit, "uncommitted_changes": dirty, "rows": rows}
        _rounds.write("block-size", stamp, text, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
