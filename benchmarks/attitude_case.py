"""The ideal_attitude batch on which the 512-bit vector flag corrupted the tables, under each XLA
setting, side by side (each setting in a fresh process).

    python benchmarks/attitude_case.py [N]      # default N = 4096 (about 4 min on 2 cores)

Batch: kappa1 ~ U[1, 30], kappa2 ~ U[2, 20], K ~ U[0, 1]^3, p0, v0 ~ U[-1, 1]^3 (random design,
seed 0), model ideal_attitude, t_final = 10 s, RK4 dt = 1e-3, float32, with uz_min = -inf ((4.1) as
printed) and uz_min = 0. Prints the status counts per setting, how many statuses differ from the
first setting, the largest relative metric difference on samples ok in both, and whether two
identical calls in one process gave identical bits.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SETTINGS = {"quavjax (as imported)": {}, "XLA defaults (QUAVJAX_XLA=0)": {"QUAVJAX_XLA": "0", "XLA_FLAGS": ""},
            "refused: 512-bit vectors": {"QUAVJAX_XLA": "0", "XLA_FLAGS": "--xla_cpu_prefer_vector_width=512 "
                                         "--xla_cpu_experimental_ynn_fusion_type="}}

WORKER = r"""
import json, sys, numpy as np, jax.numpy as jnp, quavjax as q
n, out = int(sys.argv[1]), sys.argv[2]
spec = q.UncertaintySpec.from_dict({"design": "random", "fields": {
    "kappa1": {"kind": "uniform", "low": 1, "high": 30}, "kappa2": {"kind": "uniform", "low": 2, "high": 20},
    "K": {"kind": "uniform", "low": 0, "high": 1}, "p0": {"kind": "uniform", "low": -1, "high": 1},
    "v0": {"kind": "uniform", "low": -1, "high": 1}}})
b = q.sample(spec, n, seed=0)
res = {}
for uz in ("-inf", "0"):
    bb = b if uz == "-inf" else b.replace(uz_min=jnp.zeros(n))
    kw = dict(t_final=10.0, dt=1e-3, model="ideal_attitude", progress=False)
    r1, r2 = q.simulate_batch(bb, **kw), q.simulate_batch(bb, **kw)
    np.savez(f"{out}_{uz}.npz", **r1.table)
    res[uz] = all(np.array_equal(r1.table[k], r2.table[k], equal_nan=True) for k in r1.table)
print(json.dumps(res))
"""


def main(n=4096):
    import numpy as np

    work = tempfile.mkdtemp(prefix="quavjax-attitude-")
    rep = {}
    for i, (name, env_over) in enumerate(SETTINGS.items()):
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "QUAVJAX_XLA", "JAX_NUM_CPU_DEVICES")}
        env.update(env_over, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""))
        p = subprocess.run([sys.executable, "-c", WORKER, str(n), os.path.join(work, str(i))], env=env,
                           capture_output=True, text=True, timeout=3600)
        if p.returncode:
            raise RuntimeError(p.stderr[-3000:])
        rep[name] = json.loads(p.stdout.strip().splitlines()[-1])
    print(f"ideal_attitude, N = {n}, t_final = 10 s, dt = 1e-3, float32")
    print("| uz_min | setting | ok / diverged / non-finite | statuses differing from the first row | "
          "max rel. metric difference (ok in both) | repeat bitwise |")
    print("|---|---|---|---|---|---|")
    for uz in ("-inf", "0"):
        tabs = [dict(np.load(os.path.join(work, f"{i}_{uz}.npz"))) for i in range(len(SETTINGS))]
        base = tabs[0]
        for (name, _), t in zip(SETTINGS.items(), tabs):
            counts = np.bincount(t["status"], minlength=3)[:3]
            both = (base["status"] == 0) & (t["status"] == 0)
            worst = 0.0
            for k in base:
                if k in ("status", "fail_step", "fail_time", "sample_index") or base[k].dtype.kind != "f":
                    continue
                a, b = base[k][both].astype(float), t[k][both].astype(float)
                fin = np.isfinite(a) & np.isfinite(b)
                if fin.any():
                    worst = max(worst, float(np.max(np.abs(a[fin] - b[fin]) / np.maximum(np.abs(a[fin]), 1e-30))))
            print(f"| {uz} | {name} | {' / '.join(map(str, counts))} | {int(np.sum(t['status'] != base['status']))} | "
                  f"{worst:.2g} | {rep[name][uz]} |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 4096)
