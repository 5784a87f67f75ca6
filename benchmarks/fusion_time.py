"""Where the loop's time goes, measured: XLA CPU's time per op of simulate_batch's time loop,
from a JAX profiler trace (issue 14, items 2 and 3; beside fusion_cost.py's static counts).

    python benchmarks/fusion_time.py                     # every case, N = 4096, 200 steps
    python benchmarks/fusion_time.py --cases nominal,delay --top 8

Each case runs ``q.simulate_batch`` as imported (float32, RK4 at dt = 1e-3, blocks of 1024, ONE
CPU device so the ops run on one thread in order) on the batches of benchmarks/disturbed_speed.py
(nominal with the default metrics, nominal with one metric, gusts, noise, delay) and the nominal
batch on the ideal_attitude and full models (the full model about a hover point): one warm-up
call, then --repeats interleaved rounds of one call per case under ``jax.profiler.trace`` (per
case the round with the least total time is kept). XLA's CPU runtime marks every op it runs (a
fusion, a copy, a conditional, a loop ...) in the trace. Printed per case, per sample-step [ns]:
the ops' time (each op by its self time: a conditional's or a loop's own ops are counted under
their own names, not twice) and the runtime's time between ops (the self time of its executors);
their sum against the nominal case; the ops run per step and block; the heaviest ops.
A noisy machine: compare the rows of one run, not across runs.
Writes benchmarks/results/fusion-time-<UTC stamp>.json and .md (--no-write: print only).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ("nominal", "one_metric", "gusts", "noise", "delay", "ideal_attitude", "full")
# the attitude models on the nominal batch (the full model about a hover point, as differential.py runs it)
MODEL_CASES = {"ideal_attitude": dict(model="ideal_attitude"),
               "full": dict(model="full", reference={"kind": "hover", "point": [0.0, 0.0, 1.0]})}


def _events(trace_dir):
    (path,) = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    with gzip.open(path) as fh:
        ev = json.load(fh)
    return [e for e in (ev["traceEvents"] if isinstance(ev, dict) else ev) if e.get("ph") == "X"]


def self_times(events):
    """{name: (self time [us], count)}: each event's duration less that of the events nested in it
    on its thread (a conditional's or a loop's ops are counted once, under their own names)."""
    tot, cnt = collections.Counter(), collections.Counter()
    by_tid = collections.defaultdict(list)
    for e in events:
        by_tid[(e.get("pid"), e.get("tid"))].append(e)
    for evs in by_tid.values():
        evs.sort(key=lambda e: (e["ts"], -e.get("dur", 0)))
        stack = []  # [end, name, time of its children, duration]
        for e in evs + [None]:
            while stack and (e is None or e["ts"] >= stack[-1][0]):
                end, name, child, dur = stack.pop()
                tot[name] += dur - child
                cnt[name] += 1
                if stack:
                    stack[-1][2] += dur
            if e is not None:
                stack.append([e["ts"] + e.get("dur", 0), e["name"], 0.0, e.get("dur", 0)])
    return {k: (tot[k], cnt[k]) for k in tot}


def profile(q, batch, *, steps, block, metrics=None, **extra):
    """{ops: {name: (self us, count)}, runtime_us, per_step}: one profiled call. ops: what XLA's
    CPU runtime ran (fusions, copies, conditionals, loops ...), each by its self time; runtime_us:
    the self time of its executors (the work between ops)."""
    import jax

    kw = dict(t_final=steps * 1e-3, dt=1e-3, progress=False, devices=1, block_size=block, **extra)
    if metrics is not None:
        kw["metrics"] = metrics
    q.simulate_batch(batch, **kw)  # compile and warm up
    out = tempfile.mkdtemp(prefix="quavjax-trace-")
    try:
        with jax.profiler.trace(out, create_perfetto_trace=True):
            q.simulate_batch(batch, **kw)
        times = self_times(_events(out))
    finally:
        shutil.rmtree(out, ignore_errors=True)
    n_blocks = -(-int(batch.kappa1.shape[0]) // block)
    ops = {k: v for k, v in times.items() if not k.startswith("$") and "ThunkExecutor" not in k}
    return {"ops": ops, "runtime_us": times.get("ThunkExecutor::Execute", (0.0, 0))[0], "per_step": steps * n_blocks}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--block-size", type=int, default=1024)
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ",".join(CASES))
    ap.add_argument("--top", type=int, default=4, help="heaviest ops listed per case")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved profiled rounds (the least total kept)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)
    cases = [c for c in ns.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"--cases must name only {CASES}; got {bad}")

    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import jax

    import quavjax as q
    from disturbed_speed import batches

    data = batches(ns.n)
    samples = ns.n * ns.steps
    rows = {}
    best = {}
    for rnd in range(ns.repeats):  # interleaved rounds; per case, the round with the least total time
        for c in cases:
            batch = data["nominal" if c == "one_metric" or c in MODEL_CASES else c]
            r = profile(q, batch, steps=ns.steps, block=ns.block_size,
                        metrics=["final_e1"] if c == "one_metric" else None, **MODEL_CASES.get(c, {}))
            total = sum(v[0] for v in r["ops"].values()) + r["runtime_us"]
            if c not in best or total < best[c][0]:
                best[c] = (total, r)
    for c in cases:
        r = best[c][1]
        op_us = sum(v[0] for v in r["ops"].values())
        top = sorted(r["ops"].items(), key=lambda kv: -kv[1][0])[: ns.top]
        rows[c] = {"ops_ns": 1e3 * op_us / samples, "runtime_ns": 1e3 * r["runtime_us"] / samples,
                   "ops_per_step": sum(v[1] for v in r["ops"].values()) / r["per_step"],
                   "top": [(k, 1e3 * v[0] / samples, v[0] / op_us) for k, v in top]}
        print(f"{c}: ops {rows[c]['ops_ns']:.1f} ns, runtime between them {rows[c]['runtime_ns']:.1f} ns per sample-step",
              flush=True)

    base = rows.get("nominal")
    lines = ["| case | ops [ns / sample-step] | runtime between ops [ns / sample-step] | ops + runtime, x nominal | "
             "ops run per step and block | heaviest ops (ns / sample-step, share of the ops' time) |",
             "|---|---|---|---|---|---|"]
    for c, r in rows.items():
        rel = f"{(r['ops_ns'] + r['runtime_ns']) / (base['ops_ns'] + base['runtime_ns']):.2f}" if base else ""
        top = "; ".join(f"{k} {ns_:.1f} ({100 * sh:.0f} %)" for k, ns_, sh in r["top"])
        lines.append(f"| {c} | {r['ops_ns']:.1f} | {r['runtime_ns']:.1f} | {rel} | {r['ops_per_step']:.0f} | {top} |")
    print("\n".join(lines))
    if ns.no_write:
        return 0
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    res = os.path.join(HERE, "results")
    os.makedirs(res, exist_ok=True)
    head = (f"# Fused-op time of the time loop, {stamp}\n\n`python benchmarks/fusion_time.py "
            f"{' '.join(argv if argv is not None else sys.argv[1:])}`: simulate_batch as imported, N = {ns.n}, "
            f"{ns.steps} RK4 steps at dt = 1e-3, float32, blocks of {ns.block_size}, 1 CPU device, jax "
            f"{jax.__version__}; {ns.repeats} interleaved profiled rounds, the least total per case (JAX profiler trace).\n\n")
    with open(os.path.join(res, f"fusion-time-{stamp}.md"), "w") as fh:
        fh.write(head + "\n".join(lines) + "\n")
    with open(os.path.join(res, f"fusion-time-{stamp}.json"), "w") as fh:
        json.dump({"n": ns.n, "steps": ns.steps, "block_size": ns.block_size, "jax": jax.__version__, "rows": rows}, fh,
                  indent=1)
    print(f"wrote benchmarks/results/fusion-time-{stamp}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
