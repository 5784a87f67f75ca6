"""quavjax benchmark (issue 3, part 7): one command, every method side by side, one table.

    python benchmarks/bench.py --quick     # smoke version (~2-3 min)
    python benchmarks/bench.py             # full (~15-25 min on 2 cores)

Workload (benchmarks/workload.py): the paper's closed loop (scalar law, intermediary model,
helix, 16 diagonal centres) with kappa1 ~ U[1, 30], kappa2 ~ U[2, 20], K ~ U[0, 1]^3,
p0, v0 ~ U[-1, 1]^3, psi0 ~ U[0, 1].

a. kernel throughput, sample-steps/s, RK4 dt = 1e-3, 2000 steps (fewer where labelled):
   quavjax kernel (core `make_step` + `vector_field`, jit(vmap(scan)), sharded over the host
   devices), quavjax `simulate_batch` (the product: metrics in the scan carry), float32 and
   float64 (x64 in its own process); NumPy vectorised RK4 (benchmarks/numpy_rk4.py, written
   independently); SciPy solve_ivp per sample (a few samples, extrapolated); diffrax
   fixed-step RK4 vmapped; and the floor: FLOPs and exp per sample-step (XLA cost analysis of
   one step) at this machine's measured FMA and exp rates.
b. time to answer: N = 1e5, 20 s, max position error <= 1e-4 m (checked against SciPy DOP853
   rtol = atol = 1e-12 on a subsample of the stiffest, least damped and random samples, every
   step): quavjax at `choose_dt(tol)`, diffrax Tsit5 vmapped at the loosest rtol that meets the
   tolerance on the same subsample, NumPy RK4 at quavjax's dt (N = 1e4, scaled x10).

Every measurement runs in its own subprocess (clean XLA flags, clean peak RSS). Wall times are
best of a few repeats after compilation; the machine is shared, so the load average
(os.getloadavg) is recorded before and after each row and printed with the table.
Results: benchmarks/results/bench-<date>.md (+ .json).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TARGET_F32, TARGET_F64 = 36e6, 11e6
# Hand count of the minimal work per sample-step (numpy_rk4.rhs, exp not counted as flops):
# per right-hand side: errors and chi 18, ||chi||^2 and sum(chi) 16, 16 centres x (FMA, add,
# max) 64, the sum of 16 exp 15, gain 3, dv 13, dpsi 9 = ~138 (the reference is shared by the
# batch: 0 per sample); 4 stages = 552, plus the RK4 combinations ~100 = ~650 flops; 64 exp.
MIN_FLOPS_PER_SS, EXP_PER_SS = 650.0, 64.0


# --------------------------------------------------------------------------- worker helpers


def _setup_worker(dtype, devices, fast_flags=True):
    """XLA flags before JAX starts, then x64 if asked. Returns the jax module."""
    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if "XLA_FLAGS" not in os.environ:
        from quavjax import _xla

        _xla.configure(host_devices=devices, fast_flags=fast_flags)
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    return jax


def _peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _best(fn, reps):
    """(best wall, its cpu time, first result) of reps calls; fn returns something to block on."""
    best, cpu, out = float("inf"), 0.0, None
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        w = time.perf_counter() - w0
        if w < best:
            best, cpu = w, time.process_time() - c0
    return best, cpu, out


def _shard(jax, tree):
    n = len(jax.devices())
    if n == 1:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    mesh = jax.make_mesh((n,), ("s",))
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("s")))


def _kernel_fn(jax, steps, dt, unroll, compensated=False):
    import jax.numpy as jnp

    from quavjax import sim
    from quavjax.integrate import make_step

    def run_one(p, setup):
        f = sim.vector_field(p, setup, model="intermediary", law="scalar")
        step = make_step(f, dt, compensated=compensated)
        y0 = sim.initial_state(p, setup.basis, "scalar")
        c0 = (jnp.asarray(0, jnp.int32), y0, jax.tree.map(jnp.zeros_like, y0))
        (_, y, _), _ = jax.lax.scan(lambda c, _: (step(*c), None), c0, None, length=steps, unroll=unroll)
        return y

    return jax.jit(jax.vmap(run_one, in_axes=(0, None)))


def _block_for(n_local, cap=2048):
    """The largest divisor of the per-device sample count that is <= cap (cache-sized blocks)."""
    return max(d for d in range(1, min(n_local, cap) + 1) if n_local % d == 0)


def _blocked_kernel_fn(jax, steps, dt, unroll, n, n_dev, cap=2048):
    """The kernel as simulate_batch runs it: the sample axis split into one contiguous share per
    device, each share run on its device by the same single-device program (dispatched to the
    devices in turn, so they run together), which loops (lax.map) over blocks of a cache-sized
    number of samples (vmap of the scan), so a block's state and parameters stay in L2."""
    one = _kernel_fn(jax, steps, dt, unroll)
    block = _block_for(n // n_dev, cap)

    @jax.jit
    def local(pb, setup):
        m = jax.tree.leaves(pb)[0].shape[0]
        sp = jax.tree.map(lambda x: x.reshape((m // block, block) + x.shape[1:]), pb)
        out = jax.lax.map(lambda q: one(q, setup), sp)
        return jax.tree.map(lambda x: x.reshape((m,) + x.shape[2:]), out)

    devs = jax.devices()

    def fn(pb, setup):
        if not isinstance(pb, list):  # host batch -> one share per device (done once, before timing)
            share = n // n_dev
            return [jax.device_put((jax.tree.map(lambda x: x[d * share:(d + 1) * share], pb), setup), dev)
                    for d, dev in enumerate(devs)]
        return [local(*args) for args in pb]

    return fn, block


# --------------------------------------------------------------------------- workers


def w_kernel(a):
    jax = _setup_worker(a["dtype"], a["devices"], a.get("fast_flags", True))
    import workload

    from quavjax import sim

    n, steps = a["n"], a["steps"]
    n_dev = len(jax.devices())
    if a.get("unblocked") or n % n_dev:
        fn, block = _kernel_fn(jax, steps, 1e-3, a.get("unroll", 1)), None
    else:
        fn, block = _blocked_kernel_fn(jax, steps, 1e-3, a.get("unroll", 1), n, n_dev)
    setup = sim.make_setup()
    if block is None:
        pb = _shard(jax, workload.params_batch(n, seed=0))
    else:
        pb = fn(workload.params_batch(n, seed=0), setup)  # the per-device shares, placed once
    t0 = time.perf_counter()
    jax.block_until_ready(fn(pb, setup))
    compile_s = time.perf_counter() - t0
    wall, cpu, _ = _best(lambda: jax.block_until_ready(fn(pb, setup)), a.get("reps", 3))
    return {"rate": n * steps / wall, "wall_s": wall, "cpu_s": cpu, "compile_s": compile_s,
            "devices": len(jax.devices()), "xla_flags": os.environ.get("XLA_FLAGS", ""), "block": block}


def w_batch(a):
    jax = _setup_worker(a["dtype"], a["devices"])
    import workload

    from quavjax.mc import simulate_batch

    n, steps = a["n"], a["steps"]
    pb = workload.params_batch(n, seed=0)
    kw = dict(t_final=steps * 1e-3, dt=1e-3, progress=False, unroll=a.get("unroll", 1))
    if a.get("block_size"):
        kw["block_size"] = a["block_size"]
    t0 = time.perf_counter()
    simulate_batch(pb, **kw)
    first = time.perf_counter() - t0
    wall, cpu, res = _best(lambda: simulate_batch(pb, **kw), a.get("reps", 2))
    return {"rate": n * steps / wall, "wall_s": wall, "cpu_s": cpu, "compile_s": first,
            "devices": len(jax.devices()), "counts": res.counts()}


def w_numpy(a):
    sys.path.insert(0, HERE)
    import numpy_rk4
    import workload

    n, steps = a["n"], a["steps"]
    y0, k1, k2, K = numpy_rk4.from_workload(workload.sample_numpy(n, seed=0))
    wall, cpu, _ = _best(lambda: numpy_rk4.rk4(y0, k1, k2, K, dt=a.get("dt", 1e-3), n_steps=steps), a.get("reps", 1))
    return {"rate": n * steps / wall, "wall_s": wall, "cpu_s": cpu}


def w_scipy(a):
    sys.path.insert(0, HERE)
    import numpy_rk4
    import workload
    from scipy.integrate import solve_ivp

    n, t_final = a["n"], a["t_final"]
    d = workload.sample_numpy(n, seed=0)
    y0, k1, k2, K = numpy_rk4.from_workload(d)
    t0 = time.perf_counter()
    nfev = 0
    for i in range(n):
        f = numpy_rk4.scipy_rhs_one(k1[i], k2[i], K[:, i])
        sol = solve_ivp(f, (0.0, t_final), y0[:, i], method=a["method"], rtol=a["rtol"], atol=a["atol"])
        nfev += sol.nfev
    wall = time.perf_counter() - t0
    equiv_steps = t_final / 1e-3  # the RK4 dt = 1e-3 steps this stands in for
    return {"rate": n * equiv_steps / wall, "wall_s": wall, "nfev_per_sample": nfev / n}


def _diffrax_rk4_solver():
    """Classical RK4 as a diffrax explicit RK (diffrax ships no RK4): the same tableau as
    quavjax.integrate.rk4_increment."""
    import diffrax
    import numpy as np

    tab = diffrax.ButcherTableau(
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]), b_error=np.zeros(4), c=np.array([0.5, 0.5, 1.0]),
    )

    class RK4(diffrax.AbstractERK):  # plain class attributes (annotations would make them fields here)
        tableau = tab
        interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    return RK4()


def w_diffrax_rk4(a):
    jax = _setup_worker(a["dtype"], a["devices"])
    import diffrax
    import workload
    from jax.flatten_util import ravel_pytree

    from quavjax import sim

    n, steps = a["n"], a["steps"]
    setup = sim.make_setup()

    def one(p):
        f = sim.vector_field(p, setup, model="intermediary", law="scalar")
        y0, unravel = ravel_pytree(sim.initial_state(p, setup.basis, "scalar"))
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: ravel_pytree(f(t, unravel(y)))[0]), _diffrax_rk4_solver(),
            0.0, steps * 1e-3, 1e-3, y0, saveat=diffrax.SaveAt(t1=True), max_steps=steps + 1,
            stepsize_controller=diffrax.ConstantStepSize(),
        )
        return sol.ys

    fn = jax.jit(jax.vmap(one))
    pb = _shard(jax, workload.params_batch(n, seed=0))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(pb))
    compile_s = time.perf_counter() - t0
    wall, cpu, _ = _best(lambda: jax.block_until_ready(fn(pb)), a.get("reps", 2))
    return {"rate": n * steps / wall, "wall_s": wall, "cpu_s": cpu, "compile_s": compile_s}


def w_floor(a):
    """FLOPs and exp per sample-step of the kernel (XLA cost analysis) and this machine's rates."""
    jax = _setup_worker(a["dtype"], a["devices"])
    import jax.numpy as jnp
    import numpy as np
    import workload

    from quavjax import sim
    from quavjax.integrate import make_step

    dtype = jnp.dtype(a["dtype"])
    n = 4096
    setup = sim.make_setup()

    def one_step(p):
        f = sim.vector_field(p, setup, model="intermediary", law="scalar")
        y0 = sim.initial_state(p, setup.basis, "scalar")
        return make_step(f, 1e-3)(jnp.int32(3), y0, y0)[1]

    pb = workload.params_batch(n, seed=0)
    ca = jax.jit(jax.vmap(one_step)).lower(pb).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    # per sample: subtract nothing for the shared reference (sin/cos of t are per step, not per sample)
    flops = float(ca.get("flops", 0.0)) / n
    trans = float(ca.get("transcendentals", 0.0)) / n
    m = 1 << 20
    x = _shard(jax, jnp.linspace(-3.0, 0.0, m, dtype=dtype))
    c = jnp.linspace(0.1, 1.0, 16, dtype=dtype)

    @jax.jit
    def exps(x):  # 16 exp per element in one fusion, reduced (the kernel's pattern)
        return jnp.sum(jnp.exp(x[:, None] * c[None, :]), axis=1)

    coef = [(1.0 + 1e-3 * i, 1e-4 * i) for i in range(64)]

    @jax.jit
    def fmas(x):  # 64 dependent multiply-adds per element in one fusion = 128 flops
        y = x
        for s, b in coef:
            y = y * jnp.asarray(s, dtype) + jnp.asarray(b, dtype)
        return y

    cs = [float(v) for v in np.asarray(c)]

    @jax.jit
    def exps_flat(x):  # 16 exp per element as 16 elementwise terms of one fusion (no row reduce)
        out = jnp.exp(x * cs[0])
        for ci in cs[1:]:
            out = out + jnp.exp(x * ci)
        return out

    for fn in (exps, exps_flat, fmas):
        jax.block_until_ready(fn(x))
    we_row, _, _ = _best(lambda: jax.block_until_ready(exps(x)), 5)
    we_flat, _, _ = _best(lambda: jax.block_until_ready(exps_flat(x)), 5)
    we = min(we_row, we_flat)  # the faster exp pattern sets the floor
    wf, _, _ = _best(lambda: jax.block_until_ready(fmas(x)), 5)
    exp_rate = 16 * m / we
    flop_rate = 128 * m / wf
    floor = 1.0 / (MIN_FLOPS_PER_SS / flop_rate + EXP_PER_SS / exp_rate)
    floor_xla = 1.0 / (flops / flop_rate + trans / exp_rate)
    return {"floor_xla_count": floor_xla, "flops_per_ss": flops, "transcendentals_per_ss": trans, "exp_rate": exp_rate,
            "exp_rate_row_reduce": 16 * m / we_row, "exp_rate_flat": 16 * m / we_flat,
            "flop_rate": flop_rate, "floor": floor, "devices": len(jax.devices())}


_REF_CACHE = {}


def _subsample_error(jax, pb, idx, ys_p, ts, t_final):
    """Max over the subsample and grid of ||p - p_ref|| against SciPy DOP853 1e-12 (float64);
    the reference is solved once per (subsample, grid) and cached."""
    import numpy as np

    from quavjax.mc import accuracy

    key = (tuple(int(i) for i in idx), len(ts), float(t_final))
    if key not in _REF_CACHE:
        with jax.enable_x64(True):
            import jax.numpy as jnp

            sub = accuracy._take(accuracy._host(pb), idx, jnp.float64)
            _REF_CACHE[key] = accuracy._scipy_reference(
                sub, ts, t_final=t_final, model="intermediary", law="scalar",
                reference=None, basis=None, rtol=1e-12, atol=1e-12)[:, :, :3]  # positions of the states
    ref = _REF_CACHE[key]
    return float(np.max(np.linalg.norm(np.asarray(ys_p, np.float64) - ref, axis=-1)))


def w_answer_quavjax(a):
    jax = _setup_worker(a["dtype"], a["devices"])
    import workload

    from quavjax.mc import accuracy, simulate_batch

    n, t_final, tol = a["n"], a["t_final"], a["tol"]
    pb = workload.params_batch(n, seed=0)
    t0 = time.perf_counter()
    dt, info = accuracy.choose_dt(pb, tol, t_final=t_final, subsample=16, seed=0, return_info=True)
    choose_s = time.perf_counter() - t0
    comp = bool(a.get("compensated", False))
    chunk = min(n, 16384)
    kw = dict(t_final=t_final, dt=dt, progress=False, compensated=comp, chunk_size=chunk)
    t0 = time.perf_counter()
    simulate_batch(jax.tree.map(lambda x: x[:chunk], pb), **kw)  # compile (the same chunk shape as below)
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = simulate_batch(pb, **kw)
    run_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    chk = accuracy.check_accuracy(pb, dt, t_final=t_final, subsample=16, seed=0, compensated=comp)
    check_s = time.perf_counter() - t0
    return {"dt": dt, "n_steps": info.n_steps, "est_error": info.est_error, "achieved_error": chk["max_pos_error"],
            "t_at_max": chk["t_at_max"], "choose_s": choose_s, "run_s": run_s, "warm_s": warm_s, "check_s": check_s,
            "answer_s": choose_s + run_s, "counts": res.counts(), "compensated": comp}


def w_answer_quavjax_dopri5(a):
    """simulate_batch(integrator="dopri5") at the loosest rtol (of a["rtols"]) whose
    check_accuracy on the 16-sample subsample (as one block, metric grid a["grid_dt"]) meets tol."""
    jax = _setup_worker(a["dtype"], a["devices"])
    import workload

    from quavjax.mc import accuracy, simulate_batch

    n, t_final, tol, gdt = a["n"], a["t_final"], a["tol"], a["grid_dt"]
    final_only = gdt is None  # the same output as the diffrax rows: the state at t_final only
    pb = workload.params_batch(n, seed=0)
    chosen, tried = None, []
    t0 = time.perf_counter()
    for rtol in a["rtols"]:
        chk = accuracy.check_accuracy(pb, 0.01 if final_only else gdt, t_final=t_final, subsample=16, seed=0, integrator="dopri5",
                                      rtol=rtol)
        tried.append((rtol, chk["max_pos_error"]))
        if chk["max_pos_error"] <= tol:
            chosen = (rtol, chk["max_pos_error"])
            break
    search_s = time.perf_counter() - t0
    if chosen is None:
        return {"error": f"no rtol in {a['rtols']} met {tol}", "tried": tried}
    chunk = min(n, 16384)
    kw = dict(t_final=t_final, dt=t_final if final_only else gdt, progress=False, chunk_size=chunk,
              integrator="dopri5", rtol=chosen[0], block_size=a.get("block_size", 1024))
    if final_only:
        kw["metrics"] = ["final_e1"]
    t0 = time.perf_counter()
    simulate_batch(jax.tree.map(lambda x: x[:chunk], pb), **kw)  # compile
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = simulate_batch(pb, **kw)
    run_s = time.perf_counter() - t0
    import numpy as np

    return {"rtol": chosen[0], "achieved_error": chosen[1], "tried": tried, "search_s": search_s, "warm_s": warm_s,
            "run_s": run_s, "answer_s": run_s, "counts": res.counts(),
            "steps_median": float(np.median(res.table["n_accepted"] + res.table["n_rejected"])),
            "steps_max": int(np.max(res.table["n_accepted"] + res.table["n_rejected"]))}


def w_answer_diffrax(a):
    jax = _setup_worker(a["dtype"], a["devices"])
    import diffrax
    import jax.numpy as jnp
    import numpy as np
    import workload
    from jax.flatten_util import ravel_pytree

    from quavjax import sim
    from quavjax.mc import accuracy

    n, t_final, tol = a["n"], a["t_final"], a["tol"]
    pb = workload.params_batch(n, seed=0)
    setup = sim.make_setup()
    grid = np.linspace(0.0, t_final, int(round(t_final / a["grid_dt"])) + 1)

    def make_shared(saveat):
        """The whole batch as one ODE: one step size, the max-norm error over every sample."""
        def run(pb_, rtol):
            y0, unravel = ravel_pytree(jax.vmap(lambda p: sim.initial_state(p, setup.basis, "scalar"))(pb_))
            f = jax.vmap(lambda p, t, y: sim.vector_field(p, setup, model="intermediary", law="scalar")(t, y),
                         in_axes=(0, None, 0))
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(lambda t, y, args: ravel_pytree(f(pb_, t, unravel(y)))[0]), diffrax.Tsit5(),
                0.0, t_final, 1e-3, y0, saveat=saveat, max_steps=100_000, throw=False,
                stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol, norm=lambda x: jnp.max(jnp.abs(x))),
            )
            nst = sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"]
            if sol.ys.ndim == 2:  # (T, flat) -> (N, T, 3) positions (State flattens p first)
                ys = jax.vmap(unravel)(sol.ys)
                return jnp.swapaxes(ys.p, 0, 1), jnp.broadcast_to(nst, pb_.kappa1.shape)
            return sol.ys, jnp.broadcast_to(nst, pb_.kappa1.shape)

        return jax.jit(run)

    def make(saveat):
        if a.get("shared"):
            return make_shared(saveat)

        def one(p, rtol):
            f = sim.vector_field(p, setup, model="intermediary", law="scalar")
            y0, unravel = ravel_pytree(sim.initial_state(p, setup.basis, "scalar"))
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(lambda t, y, args: ravel_pytree(f(t, unravel(y)))[0]), diffrax.Tsit5(),
                0.0, t_final, 1e-3, y0, saveat=saveat, max_steps=100_000, throw=False,
                stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol),
            )
            return sol.ys, sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"]

        return jax.jit(jax.vmap(one, in_axes=(0, None)))  # rtol traced: one compile for the search

    idx = accuracy.pick_subsample(pb, 16, 0)
    sub = jax.tree.map(lambda x: x[idx], pb)
    chosen, tried = None, []
    t0 = time.perf_counter()
    search = make(diffrax.SaveAt(ts=jnp.asarray(grid, pb.kappa1.dtype)))
    for rtol in a["rtols"]:  # loosest first
        ys, _ = search(sub, jnp.asarray(rtol, pb.kappa1.dtype))
        err = _subsample_error(jax, pb, idx, np.asarray(ys)[:, :, :3], grid, t_final)
        tried.append((rtol, err))
        if err <= tol:
            chosen = (rtol, err)
            break
    search_s = time.perf_counter() - t0
    if chosen is None:
        return {"error": f"no rtol in {a['rtols']} met {tol}", "tried": tried}
    fn = make(diffrax.SaveAt(t1=True))
    r = jnp.asarray(chosen[0], pb.kappa1.dtype)
    pbs = pb  # not sharded: diffrax's loops fail to partition over a host mesh here
    t0 = time.perf_counter()
    _, nst = jax.block_until_ready(fn(pbs, r))
    run_s = time.perf_counter() - t0  # includes the compile
    t0 = time.perf_counter()
    _, nst = jax.block_until_ready(fn(pbs, r))
    run2_s = time.perf_counter() - t0
    nst = np.asarray(nst)
    return {"rtol": chosen[0], "achieved_error": chosen[1], "tried": tried, "search_s": search_s,
            "run_s": run2_s, "first_run_s": run_s, "answer_s": run2_s,
            "steps_median": float(np.median(nst)), "steps_max": int(nst.max())}


def w_answer_numpy(a):
    sys.path.insert(0, HERE)
    import numpy_rk4
    import workload

    n, dt, t_final = a["n"], a["dt"], a["t_final"]
    steps = int(round(t_final / dt))
    y0, k1, k2, K = numpy_rk4.from_workload(workload.sample_numpy(n, seed=0))
    t0 = time.perf_counter()
    numpy_rk4.rk4(y0, k1, k2, K, dt=dt, n_steps=steps)
    return {"run_s": time.perf_counter() - t0}


WORKERS = {k[2:]: v for k, v in globals().items() if k.startswith("w_")}


# --------------------------------------------------------------------------- orchestration


def run_worker(name, args, timeout=1800):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None) if args.get("clean_flags", True) else None
    if args.get("xla_flags") is not None:
        env["XLA_FLAGS"] = args["xla_flags"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, __file__, "--worker", name, "--args", json.dumps(args)],
                       capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    out = {"worker": name, "args": args, "load_before": load0, "load_after": os.getloadavg()[0],
           "process_s": time.perf_counter() - t0}
    lines = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        out["error"] = (p.stderr or p.stdout)[-2000:]
    else:
        out.update(json.loads(lines[-1][7:]))
    tag = out.get("error", "").splitlines()[-1:] if "error" in out else ""
    print(f"  {name} {json.dumps({k: v for k, v in args.items() if k not in ('rtols',)})}: "
          + (f"ERROR {tag}" if "error" in out else ", ".join(f"{k}={_fmt(v)}" for k, v in out.items()
                                                         if k in ("rate", "wall_s", "answer_s", "achieved_error", "dt", "rtol", "peak_rss_mb", "floor"))),
          flush=True)
    return out


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _cpu_ns(r):
    a = r["args"]
    if "cpu_s" not in r or not a.get("steps"):
        return ""
    return f"{r['cpu_s'] / (a['n'] * a['steps']) * 1e9:.0f}"


def _m(rate):
    return f"{rate / 1e6:.2f} M" if rate is not None else "—"


def plan(quick):
    ndev = 2
    if quick:
        Ns, Ns64, steps = [1000, 10000], [1000, 10000], 500
        ans = dict(n=10000, t_final=5.0)
    else:
        Ns, Ns64, steps = [1000, 10000, 100000, 1000000], [1000, 10000, 100000, 1000000], 2000
        ans = dict(n=100000, t_final=20.0)
    kern = []
    for dtype, ns in (("float32", Ns), ("float64", Ns64)):
        for n in ns:
            st = steps if n < 1_000_000 else 200
            kern.append(("kernel", dict(dtype=dtype, n=n, steps=st, devices=ndev, reps=3 if n <= 100000 else 1)))
    return kern, ans, steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke version: small N, short horizons")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--skip-answer", action="store_true", help="only part a")
    ap.add_argument("--skip-kernel", action="store_true", help="only part b")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--args", help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.worker:
        res = WORKERS[ns.worker](json.loads(ns.args))
        res["peak_rss_mb"] = _peak_rss_mb()
        print("RESULT " + json.dumps(res), flush=True)
        return 0

    quick = ns.quick
    kern, ans, steps = plan(quick)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    print(f"quavjax benchmark ({'quick' if quick else 'full'}), {stamp}, load {os.getloadavg()}", flush=True)
    rows = []
    if ns.skip_kernel:
        kern = []
    else:
        print("a. kernel throughput", flush=True)
    for name, args in kern:
        rows.append(run_worker(name, args))
    big = 10000 if quick else 100000
    bsteps = steps if quick else 500  # simulate_batch rows: fewer steps at N = 1e5 (labelled)
    extra = [
        ("kernel", dict(dtype="float32", n=big, steps=steps, devices=1, reps=1, label="1 device")),
        ("kernel", dict(dtype="float32", n=big, steps=steps, devices=2, reps=1, unblocked=True,
                        label="unblocked: one vmap(scan) over the device's whole share")),
        ("kernel", dict(dtype="float32", n=10000, steps=steps, devices=1, reps=1, fast_flags=False,
                        label="1 device, default XLA flags")),
        ("batch", dict(dtype="float32", n=big, steps=bsteps, devices=2, reps=1)),
        ("batch", dict(dtype="float64", n=big, steps=bsteps, devices=2, reps=1)),
        ("numpy", dict(n=10000, steps=50 if quick else 200, reps=1)),
        ("scipy", dict(n=2 if quick else 4, t_final=2.0, method="RK45", rtol=1e-6, atol=1e-9)),
        ("diffrax_rk4", dict(dtype="float32", n=10000, steps=steps, devices=1, reps=1)),
        ("floor", dict(dtype="float32", devices=2)),
        ("floor", dict(dtype="float64", devices=2)),
    ]
    for name, args in ([] if ns.skip_kernel else extra):
        rows.append(run_worker(name, args))
    answers = []
    if not ns.skip_answer:
        print("b. time to answer", flush=True)
        tol = 1e-4
        q32 = run_worker("answer_quavjax", dict(dtype="float32", devices=2, tol=tol, **ans))
        q64 = run_worker("answer_quavjax", dict(dtype="float64", devices=2, tol=tol, **ans))
        answers += [q32, q64]
        if q32.get("achieved_error", 0) > tol:
            answers.append(run_worker("answer_quavjax", dict(dtype="float32", devices=2, tol=tol, compensated=True, **ans)))
        for gdt in (0.01, 0.05, None):  # None: the final state only (diffrax's output below)
            answers.append(run_worker("answer_quavjax_dopri5", dict(dtype="float32", devices=2, tol=tol, grid_dt=gdt,
                                                                    rtols=[1e-4, 3e-5, 1e-5, 3e-6], **ans)))
        answers.append(run_worker("answer_diffrax", dict(dtype="float32", devices=1, tol=tol, grid_dt=0.005,
                                                         rtols=[1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7], **ans)))
        answers.append(run_worker("answer_diffrax", dict(dtype="float32", devices=1, tol=tol, grid_dt=0.005, shared=True,
                                                         rtols=[1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7], **ans)))
        dt = q64.get("dt") or q32.get("dt") or 1 / 120
        nn = 1000 if quick else 10000
        answers.append(run_worker("answer_numpy", dict(n=nn, dt=dt, t_final=ans["t_final"])))
        answers[-1]["scale"] = ans["n"] / nn
    text = render(rows, answers, quick, stamp, ans)
    os.makedirs(ns.out, exist_ok=True)
    base = os.path.join(ns.out, f"bench-{'quick-' if quick else ''}{stamp}")
    with open(base + ".md", "w") as f:
        f.write(text)
    with open(base + ".json", "w") as f:
        json.dump({"rows": rows, "answers": answers, "machine": machine()}, f, indent=1)
    print(text)
    print(f"written {base}.md / .json")
    return 0


def machine():
    info = {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count()}
    try:
        import jax

        info["jax"] = jax.__version__
    except Exception:
        pass
    info["cpu"] = cpu_model()
    return info


def cpu_model():
    """The CPU's model name from /proc/cpuinfo (None where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def render(rows, answers, quick, stamp, ans):
    mi = machine()
    loads = [r["load_before"] for r in rows + answers] + [r["load_after"] for r in rows + answers]
    out = [f"# quavjax benchmark ({'quick smoke run' if quick else 'full run'}) {stamp}", "",
           f"Machine: {mi.get('cpu', '?')}, {mi['cpus']} CPUs, Python {mi['python']}, jax {mi.get('jax', '?')}.",
           f"Shared machine: 1-min load average during the rows {min(loads):.2f}–{max(loads):.2f} "
           f"(2 cores; a load above ~2 means other work competed for the cores and wall-clock rates are lower).",
           "", "## a. Kernel throughput (RK4 dt = 1e-3; sample-steps/s; wall, best of repeats after compile)", "",
           "cpu ns/ss = process CPU time per sample-step (all threads): less sensitive to other users of the "
           "machine than wall time; 2e9 / (cpu ns/ss) is what two free cores would give at that efficiency.", "",
           "| method | dtype | N | steps | devices | sample-steps/s | wall [s] | cpu [s] | cpu ns/ss | first call (compile + 1 run) [s] | peak RSS [MB] | load before/after |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    floors = {}
    best_big = {}
    for r in rows:
        a = r["args"]
        if r["worker"] == "floor":
            if "error" not in r:
                floors[a["dtype"]] = r
            continue
        name = {"kernel": "quavjax kernel (core step; per device a loop over blocks of vmap(scan))", "batch": "quavjax simulate_batch (metrics in carry)",
                "numpy": "NumPy vectorised RK4 (independent)", "scipy": "SciPy solve_ivp per sample",
                "diffrax_rk4": "diffrax RK4 fixed step, vmapped"}[r["worker"]]
        if r["worker"] == "kernel" and r.get("block") and not a.get("unblocked"):
            name += f" [blocks of {r['block']}]"
        if a.get("label"):
            name += f" [{a['label']}]"
        if r["worker"] == "scipy":
            name += f" ({a['method']} rtol {a['rtol']:g}, {a['n']} samples, {a['t_final']} s; rate = samples x 2000 RK4-equivalent steps / wall)"
        if r["worker"] == "kernel" and a["n"] >= 1_000_000:
            name += " [200 steps]"
        if "error" in r:
            out.append(f"| {name} | {a.get('dtype', 'float64')} | {a.get('n')} | {a.get('steps', '')} | | ERROR: {r['error'].splitlines()[-1][:80]} | | | | | | |")
            continue
        dtype = a.get("dtype", "float64")
        out.append(f"| {name} | {dtype} | {a['n']:,} | {a.get('steps', '')} | {r.get('devices', 1)} | {_m(r['rate'])} | "
                   f"{r['wall_s']:.3f} | {r.get('cpu_s', float('nan')):.2f} | {_cpu_ns(r)} | {r.get('compile_s', float('nan')):.1f} | "
                   f"{r['peak_rss_mb']:.0f} | {r['load_before']:.1f}/{r['load_after']:.1f} |")
        if r["worker"] in ("kernel", "batch") and a["n"] >= (10000 if quick else 100000) and not a.get("label"):
            key = (r["worker"], dtype)
            best_big[key] = max(best_big.get(key, 0), r["rate"])
    out += ["", "### Floor", "",
            "Floor = 1 / (650 flops / flop rate + 64 exp / exp rate): the hand count of the minimal work per "
            "sample-step (see MIN_FLOPS_PER_SS in bench.py) at this machine's rates, measured with the same XLA flags "
            "on 2^20 elements in one fusion (64 dependent multiply-adds; 16 exp + sum). XLA's cost analysis of the "
            "compiled step counts every elementwise op (max, select, negation, the per-stage state updates) and gives "
            "the larger 'XLA flops' figure; the floor with that count is shown too. The exp rate measured here "
            "(exp + row sum in one XLA fusion) may be below what a hand-vectorised exp loop reaches "
            "(NOTES-ON-THE-FIELD quotes 4-5 G/s float32 for this machine type, a floor near 46 M): "
            "read the fraction as an upper bound on the kernel's efficiency.", "",
            "| dtype | XLA flops / sample-step | exp / sample-step | measured flop rate | measured exp rate | floor (650 flops) | floor (XLA count) | quavjax kernel (N >= %s) | fraction of floor | simulate_batch fraction |" % ("1e4" if quick else "1e5"),
            "|---|---|---|---|---|---|---|---|---|---|"]
    for dtype in ("float32", "float64"):
        fl = floors.get(dtype)
        if not fl:
            out.append(f"| {dtype} | ERROR | | | | | | | | |")
            continue
        k = best_big.get(("kernel", dtype))
        b = best_big.get(("batch", dtype))
        out.append(f"| {dtype} | {fl['flops_per_ss']:.0f} | {fl['transcendentals_per_ss']:.0f} | {fl['flop_rate'] / 1e9:.1f} G/s | "
                   f"{fl['exp_rate'] / 1e9:.2f} G/s | {_m(fl['floor'])} | {_m(fl['floor_xla_count'])} | {_m(k)} | "
                   f"{(k / fl['floor'] * 100 if k else float('nan')):.0f} % | {(b / fl['floor'] * 100 if b else float('nan')):.0f} % |")
    out += ["", "Targets (issue 3): kernel >= 36 M sample-steps/s float32 and >= 11 M float64 at N >= 1e5."]
    for dtype, target in (("float32", TARGET_F32), ("float64", TARGET_F64)):
        k = best_big.get(("kernel", dtype))
        b = best_big.get(("batch", dtype))
        verdict = "no measurement" if k is None else ("MET" if k >= target else "NOT MET")
        out.append(f"- {dtype}: kernel {_m(k)} vs target {_m(target)}: {verdict}"
                   + (f"; simulate_batch {_m(b)} ({'met' if b >= target else 'not met'})" if b else "")
                   + ("" if not quick else " (quick run: N = 1e4, not the target's N >= 1e5)"))
    if answers:
        out += ["", f"## b. Time to answer: N = {ans['n']:,}, {ans['t_final']} s horizon, max position error <= 1e-4 m", "",
                "Error: max over a 16-sample subsample (4 stiffest, 4 least damped, 8 random) and over every step "
                "(quavjax dopri5: its metric grid, states from the dense output; diffrax: a 0.005 s grid of its dense output) of ||p - p_ref||, p_ref = SciPy DOP853 rtol = atol = 1e-12 (float64).", "",
                "| method | dtype | setting | achieved error [m] | answer wall [s] | notes | peak RSS [MB] | load |",
                "|---|---|---|---|---|---|---|---|"]
        for r in answers:
            a = r["args"]
            if "error" in r:
                out.append(f"| {r['worker']} | {a.get('dtype', '')} | | | | ERROR: {r['error'].splitlines()[-1][:100] if r['error'] else ''} | | |")
                continue
            if r["worker"] == "answer_quavjax":
                out.append(f"| quavjax choose_dt + simulate_batch{' (Kahan)' if r['compensated'] else ''} | {a['dtype']} | dt = {r['dt']:.5g} ({r['n_steps']} steps), est {r['est_error']:.2g} | "
                           f"{r['achieved_error']:.3g} | {r['answer_s']:.1f} | choose_dt {r['choose_s']:.1f} s + run {r['run_s']:.1f} s (compile: one chunk warmed first, {r['warm_s']:.1f} s); check {r['check_s']:.0f} s | {r['peak_rss_mb']:.0f} | {r['load_before']:.1f}/{r['load_after']:.1f} |")
            elif r["worker"] == "answer_diffrax":
                kind = "whole batch as one ODE (one shared step)" if a.get("shared") else "vmapped (per-sample steps)"
                out.append(f"| diffrax Tsit5 {kind} | {a['dtype']} | rtol = atol = {r['rtol']:g} (loosest of {[t[0] for t in r['tried']]} meeting 1e-4) | "
                           f"{r['achieved_error']:.3g} | {r['answer_s']:.1f} | steps median {r['steps_median']:.0f}, max {r['steps_max']}; final state only; rtol search {r['search_s']:.0f} s | {r['peak_rss_mb']:.0f} | {r['load_before']:.1f}/{r['load_after']:.1f} |")
            elif r["worker"] == "answer_quavjax_dopri5":
                grid = ("the final state only (as diffrax below), error checked on a 0.01 s grid" if a["grid_dt"] is None
                        else f"metrics on a {a['grid_dt']} s grid")
                what = "final_e1 only" if a["grid_dt"] is None else "all default metrics"
                out.append(f"| quavjax simulate_batch(integrator='dopri5'), shared step per block of {a.get('block_size', 1024)} | {a['dtype']} | rtol = atol = {r['rtol']:g} (loosest of {[t[0] for t in r['tried']]} meeting 1e-4 by check_accuracy), {grid} | "
                           f"{r['achieved_error']:.3g} | {r['answer_s']:.1f} | steps per block median {r['steps_median']:.0f}, max {r['steps_max']}; {what}; rtol search {r['search_s']:.0f} s; compile {r['warm_s']:.1f} s | {r['peak_rss_mb']:.0f} | {r['load_before']:.1f}/{r['load_after']:.1f} |")
            elif r["worker"] == "answer_numpy":
                out.append(f"| NumPy vectorised RK4 | float64 | quavjax's dt = {a['dt']:.5g} | (same RK4 as quavjax f64) | "
                           f"≈ {r['run_s'] * r['scale']:.0f} (scaled) | measured {r['run_s']:.1f} s at N = {a['n']:,}, x{r['scale']:.0f} | {r['peak_rss_mb']:.0f} | {r['load_before']:.1f}/{r['load_after']:.1f} |")
    flags = " ".join(a for a in sys.argv[1:] if a in ("--quick", "--skip-answer", "--skip-kernel"))
    out += ["", "Each row ran in its own process. Command: `" + " ".join(["python benchmarks/bench.py"] + ([flags] if flags else [])) + "`.", ""]
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
