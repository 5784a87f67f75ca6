"""Time to an answer of stated accuracy: quavjax against diffrax, side by side in one process.

    python benchmarks/time_to_answer.py                       # N = 1e4, 1e5; float32, float64
    python benchmarks/time_to_answer.py --n 10000 --dtypes float32 --repeats 2

The answer: every sample's closed loop of the paper's workload (benchmarks/workload.py: scalar
law, intermediary model, helix, random gains) over 20 s, its final state, with positions within
--tol (1e-4 m) of a tight solve along the whole run. Each method runs at the loosest setting of
its ladder whose error on a 16-sample subsample (accuracy.pick_subsample: the stiffest, the
least damped and random ones) meets the tolerance: the max over the subsample and over a 0.01 s
grid (RK4: every step) of ||p - p_ref||, p_ref = SciPy DOP853 at rtol = atol = 1e-12 in float64. The achieved
error is printed beside each time.

Methods, all as imported (``import quavjax``: its CPU settings, one device per core) and given the
same devices (diffrax through ``jax.pmap``, one shard of the batch per device):
- quavjax Dopri5: ``simulate_batch(pb, Dopri5(dt=t_final, rtol), Output(metrics=["final_e1"]))``,
  one shared adaptive step per block of 1024 samples (the subsample is checked as one block);
- quavjax Dopri5, blocks of like stiffness: the same with ``Dopri5(group_by="stiffness")`` (the
  batch run in blocks of like stiffness, quavjax/mc/grouping.py); its error is measured on the
  subsample's members in the very blocks the timed run puts them in (each such block solved
  with its dense output on the 0.01 s grid), since a member's steps depend on its block mates;
- quavjax RK4: ``simulate_batch`` at the largest dt of the ladder t_final / n that meets the
  tolerance on the subsample (fixed-step RK4 at the dt chosen from the tolerance);
- diffrax Tsit5, shared step: each device's shard as ONE ODE (one step size, PID controller,
  max-norm error over the shard); and the whole batch as one ODE on one device (diffrax's own
  way; it ran 1.6-2.7x slower than the pmap in both recorded runs);
- diffrax Tsit5, per sample: ``vmap`` of one solve per sample (each its own steps).
Time = the warm call's wall (min over --repeats after one compile call, which is reported
apart); the ratio is each row's time over diffrax's best. One process per dtype (x64 is fixed at
start). Writes benchmarks/results/time-to-answer-<UTC stamp>.json and .md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
T_FINAL = 20.0
GRID = 0.01  # the grid the error is measured on [s]
FINE = 40000  # the reference is solved on t_final / FINE; every ladder step count divides it
RTOLS = (1e-3, 5e-4, 2e-4, 1e-4, 8e-5, 6e-5, 5e-5, 4e-5, 3e-5, 2e-5, 1e-5, 5e-6, 2e-6)  # loosest first
RK4_STEPS = (1000, 1250, 1600, 2000, 2500, 4000, 5000, 8000)  # n: dt = t_final / n


def worker(dtype, ns, tol, repeats):
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np
    import jax.numpy as jnp

    sys.path.insert(0, HERE)
    import diffrax
    from jax.flatten_util import ravel_pytree

    import quavjax as q
    import workload
    from quavjax import sim
    from quavjax.mc import accuracy

    devices = jax.local_devices()
    nd = len(devices)
    setup = sim.make_setup()
    rows = []

    def timed(fn):
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            walls.append(time.perf_counter() - t0)
        return first, min(walls)

    def ref_positions(sub, ts):
        with jax.enable_x64(True):
            sub64 = accuracy._take(accuracy._host(sub), np.arange(int(np.shape(sub.kappa1)[0])), jnp.float64)
            return accuracy._scipy_reference(sub64, ts, t_final=T_FINAL, model="intermediary", law="scalar",
                                             reference=None, basis=None, rtol=1e-12, atol=1e-12)[:, :, :3]

    def err_of(ps, ref):
        return float(np.max(np.linalg.norm(np.asarray(ps, np.float64) - ref, axis=-1)))

    def ladder(values, error):
        tried = []
        for v in values:
            e = error(v)
            tried.append((v, e))
            if e <= tol:
                return v, e, tried
        return None, None, tried

    # diffrax: the batch's flat state, f of a shard (in_axes: params per sample, t shared)
    def f_of(pb_):
        y0, unravel = ravel_pytree(jax.vmap(lambda p: sim.initial_state(p, setup.basis, "scalar"))(pb_))
        fb = jax.vmap(lambda p, t, y: sim.vector_field(p, setup, model="intermediary", law="scalar")(t, y),
                      in_axes=(0, None, 0))
        return y0, lambda t, y, args: ravel_pytree(fb(pb_, t, unravel(y)))[0], unravel

    def diffrax_shared(pb_, rtol, saveat):
        y0, f, unravel = f_of(pb_)
        sol = diffrax.diffeqsolve(diffrax.ODETerm(f), diffrax.Tsit5(), 0.0, T_FINAL, 1e-3, y0, saveat=saveat,
                                  max_steps=100_000, throw=False,
                                  stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol,
                                                                            norm=lambda x: jnp.max(jnp.abs(x))))
        n_st = sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"]
        return jax.vmap(unravel)(sol.ys).p, n_st  # (T, n, 3)

    def diffrax_one(p, rtol, saveat):
        fv = sim.vector_field(p, setup, model="intermediary", law="scalar")
        y0, unravel = ravel_pytree(sim.initial_state(p, setup.basis, "scalar"))
        sol = diffrax.diffeqsolve(diffrax.ODETerm(lambda t, y, args: ravel_pytree(fv(t, unravel(y)))[0]),
                                  diffrax.Tsit5(), 0.0, T_FINAL, 1e-3, y0, saveat=saveat, max_steps=100_000,
                                  throw=False, stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol))
        return sol.ys[..., :3], sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"]

    grid = np.linspace(0.0, T_FINAL, int(round(T_FINAL / GRID)) + 1)
    pb_all = workload.params_batch(max(ns), seed=0)
    for n in ns:
        pb = jax.tree.map(lambda x: x[:n], pb_all)
        idx = accuracy.pick_subsample(pb, 16, 0)
        sub = jax.tree.map(lambda x: x[idx], pb)
        fine = ref_positions(sub, np.linspace(0.0, T_FINAL, FINE + 1))  # one tight solve per N
        ref = fine[:, ::FINE // (len(grid) - 1)]
        base = dict(dtype=dtype, n=n, devices=nd)
        runner = q.Runner(progress=False)
        out = q.Output(metrics=["final_e1"])

        # quavjax Dopri5: the subsample as one block, positions on the grid from the dense output
        def dp_err(rtol):
            ps = accuracy._positions_adaptive(sub, t_final=T_FINAL, dt=GRID, model="intermediary", law="scalar",
                                                 reference=None, basis=None, rtol=rtol, atol=rtol, max_steps=100_000)[0]
            return err_of(ps, ref)

        rtol, e, tried = ladder(RTOLS, dp_err)
        if rtol is not None:
            res = {}
            first, wall = timed(lambda: res.update(r=q.simulate_batch(pb, solver=q.Dopri5(dt=T_FINAL, rtol=rtol), output=out,
                                                                      runner=runner)))
            steps = res["r"].table["n_accepted"] + res["r"].table["n_rejected"]
            rows.append(dict(base, method="quavjax Dopri5 (shared step per block of 1024)", setting=f"rtol = atol = {rtol:g}",
                             error=e, wall=wall, first=first, steps=f"median {int(np.median(steps))} per block",
                             tried=tried))
        else:
            rows.append(dict(base, method="quavjax Dopri5", error=None, tried=tried))

        # quavjax Dopri5 with the batch in blocks of like stiffness (Dopri5(group_by="stiffness")):
        # the subsample's error measured in the blocks the timed run puts its members in
        from quavjax.mc import engine, grouping

        host = engine._host_batch(pb)[0]
        blocks, home = grouping.home_blocks(host, idx, setup, model="intermediary", law="scalar",
                                            dtype=jnp.result_type(float), block=runner.block_size)

        def dpg_err(rtol):
            ps = accuracy._positions_in_blocks(host, blocks, home, idx, dtype=jnp.result_type(float), t_final=T_FINAL,
                                               dt=GRID, model="intermediary", law="scalar", reference=None, basis=None,
                                               rtol=rtol, atol=rtol, max_steps=100_000)[0]
            return err_of(ps, ref)

        rtol, e, tried = ladder(RTOLS, dpg_err)
        if rtol is not None:
            res = {}
            solver = q.Dopri5(dt=T_FINAL, rtol=rtol, group_by="stiffness")
            first, wall = timed(lambda: res.update(r=q.simulate_batch(pb, solver=solver, output=out, runner=runner)))
            steps = res["r"].table["n_accepted"] + res["r"].table["n_rejected"]
            rows.append(dict(base, method="quavjax Dopri5, blocks of like stiffness (group_by)",
                             setting=f"rtol = atol = {rtol:g}", error=e, wall=wall, first=first,
                             steps=f"mean {float(np.mean(steps)):.0f} per block", tried=tried))
        else:
            rows.append(dict(base, method="quavjax Dopri5, group_by stiffness", error=None, tried=tried))

        # quavjax RK4 at the dt chosen from the tolerance (its positions at every step)
        def rk_err(n_steps):
            ps = accuracy._positions(sub, t_final=T_FINAL, dt=T_FINAL / n_steps, save_every=1, model="intermediary",
                                     law="scalar", reference=None, basis=None, compensated=False)
            return err_of(ps, fine[:, ::FINE // n_steps])

        n_steps, e, tried = ladder(RK4_STEPS, rk_err)
        if n_steps is not None:
            first, wall = timed(lambda: q.simulate_batch(pb, solver=q.RK4(dt=T_FINAL / n_steps), output=out, runner=runner))
            rows.append(dict(base, method="quavjax RK4 (fixed step)", setting=f"dt = {T_FINAL / n_steps:.4g} ({n_steps} steps)",
                             error=e, wall=wall, first=first, steps=f"{n_steps}", tried=tried))
        else:
            rows.append(dict(base, method="quavjax RK4", error=None, tried=tried))

        # diffrax, one shard per device (pmap); the subsample check as one shard (shared: one ODE)
        shard = jax.tree.map(lambda x: x.reshape((nd, n // nd) + x.shape[1:]), pb)
        for kind in ("shared", "shared, one device", "per sample"):
            if kind.startswith("shared"):
                check = jax.jit(lambda s, r: diffrax_shared(s, r, diffrax.SaveAt(ts=jnp.asarray(grid, s.kappa1.dtype)))[0])
                if kind == "shared":
                    run = jax.pmap(lambda s, r: diffrax_shared(s, r, diffrax.SaveAt(t1=True)), in_axes=(0, None))
                else:  # the whole batch as one ODE on the default device
                    run = jax.jit(lambda s, r: diffrax_shared(
                        jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), s), r, diffrax.SaveAt(t1=True)))

                def d_err(rtol):
                    return err_of(np.swapaxes(np.asarray(check(sub, rtol)), 0, 1), ref)
            else:
                check = jax.jit(jax.vmap(lambda p, r: diffrax_one(p, r, diffrax.SaveAt(ts=jnp.asarray(grid, p.kappa1.dtype)))[0],
                                         in_axes=(0, None)))
                run = jax.pmap(jax.vmap(lambda p, r: diffrax_one(p, r, diffrax.SaveAt(t1=True)), in_axes=(0, None)),
                               in_axes=(0, None))

                def d_err(rtol):
                    return err_of(check(sub, rtol), ref)

            rtol, e, tried = ladder(RTOLS, d_err)
            if rtol is None:
                rows.append(dict(base, method=f"diffrax Tsit5 {kind}", error=None, tried=tried))
                continue
            res = {}
            r_ = jnp.asarray(rtol, pb.kappa1.dtype)
            first, wall = timed(lambda: res.update(o=jax.block_until_ready(run(shard, r_))))
            st = np.asarray(res["o"][1])
            where = "1 device" if kind.endswith("one device") else f"pmap over {nd} devices"
            rows.append(dict(base, method=f"diffrax Tsit5 {kind.split(',')[0]} (PID, {where})",
                             setting=f"rtol = atol = {rtol:g}", error=e, wall=wall, first=first,
                             steps=f"median {int(np.median(st))}" + (" per sample" if kind == "per sample" else
                                                                     " per shard" if kind == "shared" else ""),
                             tried=tried))
        print(f"  {dtype} N = {n}: done", file=sys.stderr, flush=True)
    print("RESULT " + json.dumps(rows, default=float), flush=True)


def table(rows):
    out = ["| dtype | N | method | setting | achieved error [m] | answer wall [s] | first call [s] | steps | "
           "ratio to diffrax's best |", "|---|---|---|---|---|---|---|---|---|"]
    for key in sorted({(r["dtype"], r["n"]) for r in rows}):
        group = [r for r in rows if (r["dtype"], r["n"]) == key]
        best_d = min((r["wall"] for r in group if r["method"].startswith("diffrax") and r.get("error") is not None),
                     default=None)
        for r in group:
            if r.get("error") is None:
                out.append(f"| {r['dtype']} | {r['n']:,} | {r['method']} | none of the ladder met the tolerance: "
                           f"{r['tried']} | | | | | |")
                continue
            ratio = f"{r['wall'] / best_d:.2f}" if best_d else ""
            out.append(f"| {r['dtype']} | {r['n']:,} | {r['method']} | {r['setting']} | {r['error']:.3g} | "
                       f"{r['wall']:.3f} | {r['first']:.2f} | {r['steps']} | {ratio} |")
    out += ["", "Target (issue 14, item 1): quavjax's fastest route <= 0.43x diffrax's best, per dtype and N:"]
    for key in sorted({(r["dtype"], r["n"]) for r in rows}):
        group = [r for r in rows if (r["dtype"], r["n"]) == key and r.get("error") is not None]
        best_d = min((r["wall"] for r in group if r["method"].startswith("diffrax")), default=None)
        best_q = min(group, key=lambda r: r["wall"] if r["method"].startswith("quavjax") else math.inf, default=None)
        if best_d is None or best_q is None or not best_q["method"].startswith("quavjax"):
            out.append(f"- {key[0]}, N = {key[1]:,}: no ratio (a side met no rung of its ladder)")
            continue
        ratio = best_q["wall"] / best_d
        out.append(f"- {key[0]}, N = {key[1]:,}: {best_q['method']} {ratio:.2f}x: {'met' if ratio <= 0.43 else 'NOT MET'}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="10000,100000", help="comma-separated batch sizes")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--tol", type=float, default=1e-4, help="position tolerance [m]")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    sizes = [int(x) for x in ns.n.split(",")]
    if ns.worker:
        return worker(ns.worker, sizes, ns.tol, ns.repeats)
    rows = []
    for dtype in ns.dtypes.split(","):
        p = subprocess.run([sys.executable, __file__, "--worker", dtype, "--n", ns.n, "--tol", str(ns.tol),
                            "--repeats", str(ns.repeats)], capture_output=True, text=True, cwd=ROOT)
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        if p.returncode or not lines:
            print(f"{dtype}: worker failed\n{p.stderr[-3000:]}", file=sys.stderr)
            continue
        rows += json.loads(lines[-1][7:])
    import platform

    import jax

    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    head = [f"# Time to answer {stamp}", "",
            f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}; "
            f"tolerance {ns.tol:g} m on a 16-sample subsample, 20 s horizon, the final state of every sample; "
            f"warm wall min of {ns.repeats}. Command: `python benchmarks/time_to_answer.py "
            f"{' '.join(argv if argv is not None else sys.argv[1:])}`.", ""]
    text = "\n".join(head + table(rows)) + "\n"
    print(text)
    if not ns.no_write:
        os.makedirs(ns.out, exist_ok=True)
        base = os.path.join(ns.out, f"time-to-answer-{stamp}")
        with open(base + ".json", "w") as fh:
            json.dump(rows, fh, indent=1, default=float)
        with open(base + ".md", "w") as fh:
            fh.write(text)
        print(f"wrote {base}.md")


if __name__ == "__main__":
    main()
