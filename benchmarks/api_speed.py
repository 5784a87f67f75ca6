"""The speed a user gets, on the paths users take, side by side in one run.

    python benchmarks/api_speed.py              # N = 1e5, 2,000 steps (about 4 min on 2 cores)
    python benchmarks/api_speed.py --quick      # N = 1e4, 500 steps

Rows, each in a fresh process (XLA settings are fixed when a backend starts), on the paper's
loop of benchmarks/workload.py (scalar law, intermediary model, helix, random gains), float32,
RK4 at dt = 1e-3, simulate_batch with its default metrics:

- API as imported: ``import quavjax; quavjax.simulate_batch(...)`` with nothing set (quavjax
  applies its CPU settings at import: ynn fusion off, one CPU device per core);
- API with XLA's defaults: the same with QUAVJAX_XLA=0 (what the API gave before);
- the command as typed: ``quavjax experiment=robustness mc.n_samples=N ...`` (its own sampling
  spec around the paper's case), the steady rate simulate_batch logged in its results;
- NumPy: the independent NumPy RK4 of the same loop (benchmarks/numpy_rk4.py), vectorised.

Each rate is sample-steps per second of the warm call (best of 2; the command: its steady rate
over chunks after the first). Writes benchmarks/results/api-speed-<stamp>.json and .md.
"""

from __future__ import annotations

import argparse
import datetime
import glob
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

API = r"""
import json, sys, time
sys.path.insert(0, {here!r})
import quavjax as q, workload, jax
n, steps = {n}, {steps}
pb = workload.params_batch(n, seed=0)
kw = dict(t_final=steps * 1e-3, dt=1e-3, progress=False)
t0 = time.perf_counter(); q.simulate_batch(pb, **kw); first = time.perf_counter() - t0
best = 1e30
for _ in range(2):
    t0 = time.perf_counter(); r = q.simulate_batch(pb, **kw); best = min(best, time.perf_counter() - t0)
print(json.dumps(dict(rate=n * steps / best, wall_s=best, first_s=first, devices=jax.local_device_count(),
                      xla=r.metadata["xla"], counts=r.counts())))
"""

NUMPY = r"""
import json, sys, time
sys.path.insert(0, {here!r})
import numpy_rk4, workload
n, steps = {n}, {steps}
y0, k1, k2, K = numpy_rk4.from_workload(workload.sample_numpy(n, seed=0))
t0 = time.perf_counter(); numpy_rk4.rk4(y0, k1, k2, K, dt=1e-3, n_steps=steps); wall = time.perf_counter() - t0
print(json.dumps(dict(rate=n * steps / wall, wall_s=wall)))
"""


def _env(**over):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "QUAVJAX_XLA", "JAX_NUM_CPU_DEVICES")}
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.update(over)
    return env


def _run_py(code, **env):
    p = subprocess.run([sys.executable, "-c", code], env=_env(**env), capture_output=True, text=True, timeout=3600)
    if p.returncode:
        raise RuntimeError(p.stderr[-3000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def _run_command(n, steps, work):
    out = os.path.join(work, "cmd")
    cmd = ["quavjax", "experiment=robustness", f"mc.n_samples={n}", f"integrator.t_final={steps * 1e-3:g}",
           "integrator.dt=0.001", "mc.check_accuracy=0", "mc.worst_traces=0", "mc.save_traces=0",
           f"hydra.run.dir={out}"]
    exe = os.path.join(os.path.dirname(sys.executable), "quavjax")
    p = subprocess.run([exe] + cmd[1:], env=_env(), capture_output=True, text=True, timeout=3600, cwd=work)
    if p.returncode:
        raise RuntimeError(p.stderr[-3000:])
    sys.path.insert(0, ROOT)
    from quavjax.mc import load_results

    res = load_results(glob.glob(os.path.join(out, "**", "mc_results.npz"), recursive=True)[0])
    t = res.metadata["timing"]
    return {"rate": t["steady_sample_steps_per_s"], "wall_s": t["wall_s"], "command": " ".join(cmd[:-1]),
            "xla": res.metadata.get("xla"), "devices": res.metadata["n_devices"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ns = ap.parse_args(argv)
    n, steps = (10_000, 500) if ns.quick else (100_000, 2000)
    rows = {}
    with tempfile.TemporaryDirectory() as work:
        rows["API as imported"] = _run_py(API.format(here=HERE, n=n, steps=steps))
        rows["API, XLA defaults (QUAVJAX_XLA=0)"] = _run_py(API.format(here=HERE, n=n, steps=steps), QUAVJAX_XLA="0")
        rows["command as typed"] = _run_command(n, steps, work)
        rows["NumPy RK4 (N = 1e4, 200 steps)"] = _run_py(NUMPY.format(here=HERE, n=10_000, steps=200))
    base = rows["NumPy RK4 (N = 1e4, 200 steps)"]["rate"]
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    lines = [f"# API speed, {stamp}", "", f"paper's loop (benchmarks/workload.py), float32, RK4 dt = 1e-3, N = {n}, "
             f"{steps} steps, default metrics; {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}", "",
             "| path | M sample-steps/s | x NumPy | devices | XLA_FLAGS |", "|---|---|---|---|---|"]
    for k, r in rows.items():
        xla = (r.get("xla") or {}).get("xla_flags", "")
        lines.append(f"| {k} | {r['rate'] / 1e6:.1f} | {r['rate'] / base:.1f} | {r.get('devices', '')} | `{xla}` |")
    text = "\n".join(lines)
    print(text)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    path = os.path.join(HERE, "results", f"api-speed-{stamp}")
    with open(path + ".json", "w") as fh:
        json.dump({"n": n, "steps": steps, "rows": rows}, fh, indent=1, default=str)
    with open(path + ".md", "w") as fh:
        fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
