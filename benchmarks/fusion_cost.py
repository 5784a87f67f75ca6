"""Where the loop's time goes on XLA CPU: fusions per RK4 step and width-weighted instructions,
read from the optimised HLO of simulate_batch's time loop (issue 14, items 2 and 3).

    python benchmarks/fusion_cost.py            # the paper's loop: one metric, default metrics; one metric under delay, gusts, noise

Each case runs ``q.simulate_batch`` once (N = 1024 = one block, one CPU device, 100 steps) in
its own process with ``--xla_dump_to``, finds the body of the time loop in the dumped
``*_run_local.cpu_after_optimizations.txt`` (the while loop whose body is the scan step) and
prints, for that body:
- fusions: the number of fused loops XLA CPU runs per step (each one pass over the block);
- weighted instructions: sum over the fusions of (instructions in the fused computation) x
  (output elements per sample), a proxy for the arithmetic per sample-step: a per-sample value
  computed inside a fusion whose output is 3 or 6 wide is computed 3 or 6 times;
- the heaviest fusions.
A static count, not a timing: read it beside benchmarks/metrics_cost.py and disturbed_speed.py.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
N = 1024
CASES = {
    "one_metric": ("none", '["final_e1"]'),
    "default_metrics": ("none", '"default"'),
    "delay_one_metric": ("delay", '["final_e1"]'),
    "gusts_one_metric": ("gusts", '["final_e1"]'),
    "noise_one_metric": ("noise", '["final_e1"]'),
}
RUN = """
import jax.numpy as jnp, quavjax as q
from quavjax import params as P
b = P.broadcast_batch(q.paper_params(), {n})
f = jnp.result_type(float)
if "{dist}" == "delay":
    b = b.replace(delay=jnp.full({n}, 0.05, f))
elif "{dist}" == "gusts":
    b = b.replace(gust_std=jnp.full(({n}, 3), 0.5, f), gust_omega=jnp.ones({n}, f), dist_seed=jnp.arange({n}, dtype=f))
elif "{dist}" == "noise":
    b = b.replace(noise_p=jnp.full(({n}, 3), 0.01, f), noise_v=jnp.full(({n}, 3), 0.02, f),
                  noise_period=jnp.full({n}, 0.02, f), dist_seed=jnp.arange({n}, dtype=f))
q.simulate_batch(b, metrics={metrics}, t_final=0.1, dt=1e-3, progress=False)
"""


def _dump(dist, metrics, out):
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="1", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               XLA_FLAGS=f"--xla_cpu_experimental_ynn_fusion_type= --xla_dump_to={out} --xla_dump_hlo_as_text")
    subprocess.run([sys.executable, "-c", RUN.format(n=N, dist=dist, metrics=metrics)], env=env, check=True)
    (path,) = glob.glob(os.path.join(out, "*_run_local.cpu_after_optimizations.txt"))
    return open(path).read()


def _computations(hlo):
    """name -> its text, for every computation of the module."""
    return {m.group(1): m.group(2) for m in re.finditer(r"^(%[\w.\-]+) \([^\n]*\{\n(.*?)\n\}", hlo, re.S | re.M)}


def analyse(hlo):
    comps = _computations(hlo)
    bodies = re.findall(r"while\(.*?body=(%[\w.\-]+)", hlo)
    body = comps[bodies[-1]]  # the innermost loop is emitted last: the scan over the time steps
    size = {k: sum(1 for ln in v.splitlines() if "=" in ln and not re.search(r"parameter\(|constant\(|bitcast\(", ln))
            for k, v in comps.items()}
    rows = []
    for ln in body.splitlines():
        m = re.search(r"%([\w.\-]+) = \w+\[([\d,]*)\][^ ]* fusion\(.*calls=(%[\w.\-]+)", ln)
        if not m:
            continue
        el = 1
        for d in (int(x) for x in m.group(2).split(",") if x):
            el *= d
        per_sample = max(el // N, 1)
        rows.append((size.get(m.group(3), 0) * per_sample, size.get(m.group(3), 0), per_sample, m.group(1)))
    rows.sort(reverse=True)
    return {"fusions": len(rows), "weighted": sum(r[0] for r in rows), "top": rows[:5]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ",".join(CASES))
    ns = ap.parse_args(argv)
    print("| case | fusions per step | weighted instructions per sample-step | heaviest fusions (weighted = instructions x width) |")
    print("|---|---|---|---|")
    for c in ns.cases.split(","):
        with tempfile.TemporaryDirectory() as out:
            r = analyse(_dump(*CASES[c], out))
        top = "; ".join(f"{name} {w} = {n} x {k}" for w, n, k, name in r["top"][:3])
        print(f"| {c} | {r['fusions']} | {r['weighted']} | {top} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
