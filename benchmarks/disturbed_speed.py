"""Throughput of the disturbed loops against the nominal one, side by side in one process.

    python benchmarks/disturbed_speed.py                      # N = 16384, 2,000 steps
    python benchmarks/disturbed_speed.py --n 4096 --steps 500 --repeats 2

The API as imported (``import quavjax as q``; its CPU settings), ``q.simulate_batch`` with its
defaults (block_size, chunk size, default metrics, disturbance="auto"), progress off, on the
paper's loop (``q.paper_params()`` broadcast to N samples, the helix, scalar law, intermediary
model), RK4 at dt = 1e-3, float32 unless --x64. Four batches, the disturbance fields set as the
test batch of benchmarks/differential.py (``batch_for``) sets them:

- nominal: no disturbance field set (the undisturbed loop is compiled);
- gusts: gust_std ~ U(0, 2) per axis and sample, gust_omega = 1 rad/s;
- noise: noise_p = 0.01 m, noise_v = 0.02 m/s, noise_period = 0.02 s (--noise-period; with
  --noise-spread s each sample's period is drawn from U((1 - s), (1 + s)) times it);
- delay: delay ~ U(0.02, 0.1) s;
each sample with its own dist_seed (run_seeds). One compile call per case first (timed apart),
then --repeats rounds, each round timing every case once (interleaved, so a noisy machine hits
every case alike). Rate = N x steps / wall [sample-steps/s]; ratio = rate / nominal rate, from
the min walls and from the median walls. Writes benchmarks/results/disturbed-speed-<UTC stamp>.json
and .md (--label names the run, e.g. baseline / final).
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = ("nominal", "gusts", "noise", "delay")
DIRTY = " + uncommitted changes to the loop's files"
LOOP_FILES = ("quavjax/disturbance.py", "quavjax/sim.py", "quavjax/integrate.py", "quavjax/kernel.py", "quavjax/mc/engine.py")


def batches(n, noise_period=0.02, seed=0, noise_spread=0.0):
    import jax.numpy as jnp
    import numpy as np

    import quavjax as q
    from quavjax import disturbance as D
    from quavjax import params as P

    dtype = jnp.result_type(float)
    base = P.broadcast_batch(q.paper_params(), n)
    seeds = jnp.asarray(D.run_seeds(n), dtype)
    rng = np.random.default_rng(seed + 1)
    return {
        "nominal": base,
        "gusts": base.replace(gust_std=jnp.asarray(rng.uniform(0.0, 2.0, (n, 3)), dtype),
                              gust_omega=jnp.full(n, 1.0, dtype), dist_seed=seeds),
        "noise": base.replace(noise_p=jnp.full((n, 3), 0.01, dtype), noise_v=jnp.full((n, 3), 0.02, dtype),
                              noise_period=jnp.asarray(noise_period * rng.uniform(1 - noise_spread, 1 + noise_spread, n)
                                                       if noise_spread else np.full(n, noise_period), dtype),
                              dist_seed=seeds),
        "delay": base.replace(delay=jnp.asarray(rng.uniform(0.02, 0.1, n), dtype)),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ",".join(CASES))
    ap.add_argument("--noise-period", type=float, default=0.02)
    ap.add_argument("--noise-spread", type=float, default=0.0,
                    help="noise_period ~ U((1 - s) p, (1 + s) p) per sample (default 0: one period for all)")
    ap.add_argument("--x64", action="store_true", help="float64 (jax_enable_x64)")
    ap.add_argument("--label", default="", help="a name for this run (baseline, final, ...)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)
    cases = [c for c in ns.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad or "nominal" not in cases:
        ap.error(f"--cases must include nominal and name only {CASES}; got {cases}")

    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    import _rounds
    import jax

    if ns.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import quavjax as q

    dt = 1e-3
    kw = dict(t_final=ns.steps * dt, dt=dt, progress=False)
    bs = batches(ns.n, ns.noise_period, noise_spread=ns.noise_spread)

    def run(c):
        r = q.simulate_batch(bs[c], **kw)
        return {"counts": r.counts(), "disturbance": r.metadata["config"]["disturbance"],
                "mean_max_e1_after": float(np.mean(r.table["max_e1_after"]))}

    first, walls, info = _rounds.interleaved(cases, run, ns.repeats)
    rows = _rounds.rate_rows(cases, first, walls, info, ns.n * ns.steps, "nominal")
    stamp = _rounds.stamp()
    dtype = "float64" if ns.x64 else "float32"
    commit = _rounds.git("rev-parse", "--short", "HEAD")
    dirty = bool(_rounds.git("status", "--porcelain", "--", *LOOP_FILES))
    head = (f"# Disturbed-loop speed{' (' + ns.label + ')' if ns.label else ''}, {stamp}\n\n"
            f"simulate_batch (API as imported), paper's loop, N = {ns.n}, {ns.steps} steps at dt = 1e-3, {dtype}, "
            f"default metrics and block size; {jax.local_device_count()} CPU devices, {os.cpu_count()} CPUs, load "
            f"{os.getloadavg()[0]:.2f}; commit {commit}{DIRTY if dirty else ''}; "
            f"{ns.repeats} interleaved warm rounds (compile call not counted); noise_period {ns.noise_period} s"
            f"{f' x U(1 -+ {ns.noise_spread})' if ns.noise_spread else ''}.\n")
    text = "\n".join([head] + _rounds.table(cases, rows, "nominal"))
    print(text)
    if not ns.no_write:
        meta = {"label": ns.label, "n": ns.n, "steps": ns.steps, "dt": dt, "dtype": dtype, "repeats": ns.repeats,
                "noise_period": ns.noise_period, "noise_spread": ns.noise_spread, "devices": jax.local_device_count(), "cpus": os.cpu_count(),
                "load_avg_at_end": os.getloadavg(), "jax": jax.__version__, "commit": commit,
                "uncommitted_loop_changes": dirty, "rows": rows}
        _rounds.write("disturbed-speed", stamp, text, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
