"""Before / after timing of two source trees on the paths users take, interleaved in one run.

    python benchmarks/revisions.py OLD_TREE NEW_TREE [--repeats 3] [--out FILE.md]

Each tree is a checkout of quavjax (e.g. ``git worktree add /tmp/old <rev>``). Every workload is
timed in a fresh subprocess with that tree first on PYTHONPATH, the two trees alternating
(old, new, old, new, ...), so machine noise falls on both alike; the table gives each tree's
median warm wall time and the ratio new / old. Workloads (float32, the import's XLA settings):

  simulate        quavjax.simulate(paper_params()), 20 s at dt = 1e-4, trace every 100 steps
  simulate_batch  the benchmark workload (benchmarks/workload.py), N = 4096, 5 s at dt = 1e-3,
                  default metrics, one device block loop per core
  dopri5          the same batch by the shared-step dopri5, 20 s, rtol = 1e-4, metrics on a 0.1 s
                  grid, default metrics
  ideal_attitude  simulate_batch of that batch on model="ideal_attitude" ((4.1) as printed), N = 4096,
                  2 s at dt = 1e-3, default metrics
  ideal_limits    the same with tilt_max = 0.6 rad, thrust_max = 2 m g and uz_min = 0
  full            simulate_batch of that batch on model="full" about a hover point (as
                  benchmarks/differential.py runs it), N = 2048, 0.5 s at dt = 1e-3, default metrics
  objective       analysis.objective.batch_metrics, N = 8192, 5 s at dt = 1e-2
  gradient        jax.grad of the tuning cost of one run, 5 s at dt = 1e-2 (checkpointed)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))

CHILD = r'''
import json, sys, time
sys.path.insert(0, {bench!r})
import jax, jax.numpy as jnp
import quavjax as qj
from quavjax.analysis import objective as ob
from workload import params_batch
name = {name!r}
p = qj.paper_params()
if name == "simulate":
    run = lambda: qj.simulate(p, t_final=20.0, dt=1e-4, save_every=100).p
elif name == "simulate_batch":
    pb = params_batch(4096, seed=0)
    run = lambda: qj.simulate_batch(pb, t_final=5.0, dt=1e-3, progress=False).table["rms_e1"]
elif name == "dopri5":
    pb = params_batch(4096, seed=0)
    run = lambda: qj.simulate_batch(pb, t_final=20.0, dt=0.1, integrator="dopri5", rtol=1e-4,
                                    progress=False).table["rms_e1"]
elif name in ("ideal_attitude", "ideal_limits"):
    pb = params_batch(4096, seed=0)
    if name == "ideal_limits":
        pb = pb.replace(tilt_max=jnp.full(4096, 0.6), thrust_max=2 * pb.m * pb.g, uz_min=jnp.zeros(4096))
    run = lambda: qj.simulate_batch(pb, t_final=2.0, dt=1e-3, model="ideal_attitude",
                                    progress=False).table["rms_e1"]
elif name == "full":
    pb = params_batch(2048, seed=0)
    run = lambda: qj.simulate_batch(pb, t_final=0.5, dt=1e-3, model="full", progress=False,
                                    reference={{"kind": "hover", "point": [0.0, 0.0, 1.0]}}).table["rms_e1"]
elif name == "objective":
    pb = params_batch(8192, seed=0)
    cfg, ctx = ob.SimConfig(t_final=5.0, dt=1e-2), ob.make_context()
    run = lambda: ob.batch_metrics(pb, ctx, cfg).rms_e1
else:
    cfg, ctx, w = ob.SimConfig(t_final=5.0, dt=1e-2), ob.make_context(), ob.make_weights()
    g = jax.jit(jax.grad(lambda q: ob.cost(ob.metrics(q, ctx, cfg), w)))
    pa = p.as_arrays()
    run = lambda: g(pa).kappa1
t0 = time.perf_counter(); jax.block_until_ready(run()); first = time.perf_counter() - t0
walls = []
for _ in range(7):
    t0 = time.perf_counter(); jax.block_until_ready(run()); walls.append(time.perf_counter() - t0)
print(json.dumps({{"quavjax": qj.__file__, "first": first, "warm": min(walls)}}))
'''

WORKLOADS = ("simulate", "simulate_batch", "dopri5", "ideal_attitude", "ideal_limits", "full", "objective", "gradient")


def time_one(tree: str, name: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.path.abspath(tree)}
    out = subprocess.run([sys.executable, "-c", CHILD.format(bench=HERE, name=name)], env=env, check=True,
                         capture_output=True, text=True, cwd="/")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if not res["quavjax"].startswith(os.path.abspath(tree)):
        raise RuntimeError(f"{tree}: imported {res['quavjax']} instead")
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=list(WORKLOADS), choices=WORKLOADS)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    rows = []
    for name in a.only:
        warm = {"old": [], "new": []}
        for _ in range(a.repeats):
            for which in ("old", "new"):
                warm[which].append(time_one(getattr(a, which), name)["warm"])
                print(f"{name:15s} {which}: {warm[which][-1]:.3f} s", file=sys.stderr, flush=True)
        mo, mn = statistics.median(warm["old"]), statistics.median(warm["new"])
        spread = max(max(v) / min(v) for v in warm.values())
        rows.append(f"| {name} | {mo:.3f} | {mn:.3f} | {mn / mo:.2f} | {spread:.2f} |")
    text = "\n".join([
        f"old = {a.old}, new = {a.new}; median of {a.repeats} interleaved fresh processes, each the best of "
        "7 warm calls",
        "",
        "| workload | old [s] | new [s] | new / old | max/min within a tree |",
        "|---|---|---|---|---|",
        *rows,
    ])
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
