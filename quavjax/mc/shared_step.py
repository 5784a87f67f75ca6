"""Shared-step adaptive integration of one block of samples, metrics streamed on a fixed grid.

``simulate_batch(..., integrator="dopri5")`` runs each fixed block of samples (see
engine._blocked) as ONE adaptive Dormand-Prince 5(4) solve: one step size for the block,
accepted when the largest scaled error over its live samples is <= 1, so the most demanding
sample of the block sets the step (as it sets the usable dt of fixed-step RK4), but only while
it is demanding. Metrics see exactly what the RK4 path gives them: the Signals of every state
on the grid t_k = k dt, k = 0 .. n_steps (here dt is the metric grid, not the step), the state
at t_k taken from the step's 4th-order dense output, so every Metric works unchanged.

Per sample: status ok / diverged / non-finite as in the RK4 path, plus "unfinished" when the
block ran out of max_steps before t_final. fail_step is the first grid index the sample did
not reach in good health. A failed sample is frozen and leaves the error norm, so it cannot
stall the others.

Cost per accepted step: 6 right-hand sides (first same as last), plus one per grid point for
the signals; a rejected step costs 6. Compare with 4 per RK4 step at the dt that meets the
same tolerance (benchmarks/bench.py, part b).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp

from .. import sim
from ..integrate import dense_eval, dopri5_step
from ..kernel import Ctx, _all_finite, _max_abs, finalize
from .status import STATUS_DIVERGED, STATUS_NONFINITE, STATUS_OK, STATUS_UNFINISHED

SAFETY, FAC_MIN, FAC_MAX = 0.9, 0.2, 10.0  # step controller (Hairer's dopri5 defaults)


def _where(c, a, b):
    """Per-sample select over pytrees with a leading block axis."""
    return jax.tree.map(lambda x, y: jnp.where(c.reshape(c.shape + (1,) * (x.ndim - 1)), x, y), a, b)


# (B,) per sample of the block: the kernel's health check and largest |element|
_finite = jax.vmap(_all_finite)
_max_abs_each = jax.vmap(_max_abs)


def block_solve(params, extras, setup, blowup, rtol, atol, *, dt, n_steps, model, law, metrics, max_steps,
                every=None, record=None):
    """One block (leading axis B on params / extras) -> per-sample outputs (as engine._one_sample:
    metric columns, status, fail_step) plus n_accepted / n_rejected, the block's step counts.

    every / record: if set, also return record(sig, y) at grid indices 0, every, 2 every, ...
    (decimated traces), a pytree with leading axes (B, n_steps // every + 1). The loop only stores
    the grid states (which it computes anyway); the records are computed from them after it, so
    the loop is the table pass's loop but for one buffer write (XLA fuses, and rounds, it alike).
    """
    dtype = jnp.result_type(params.kappa1)
    t_final = n_steps * dt
    B = params.kappa1.shape[0]

    def rate_one(p, t, y):
        return sim.signals_and_rate(t, y, p, setup, model=model, law=law)

    rate = jax.vmap(rate_one, in_axes=(0, None, 0))

    def f(t, y):
        return rate(params, t, y)[1]

    def m_init(sig, y):
        def one(p, ex, s, yy):
            c = Ctx(p, ex, dt, n_steps)
            return tuple(m.init(s, yy, c) for m in metrics)

        return jax.vmap(one)(params, extras, sig, y)

    def m_update(mc, k, t, sig, y, ok):
        def one(c_, p, ex, s, yy):
            c = Ctx(p, ex, dt, n_steps)
            return tuple(m.update(ci, k, t, s, yy, c) for m, ci in zip(metrics, c_))

        new = jax.vmap(one)(mc, params, extras, sig, y)
        return _where(ok, new, mc)

    y0 = jax.vmap(lambda p: sim.initial_state(p, setup.basis, law, model=model, setup=setup))(params)
    t0 = jnp.zeros((), dtype)
    sig0, k1 = rate(params, t0, y0)
    mc0 = m_init(jax.tree.map(jnp.zeros_like, sig0), y0)
    n_rec = None if every is None else n_steps // every + 1
    rec0 = None
    if every is not None:
        rec0 = jax.tree.map(lambda a: jnp.zeros((a.shape[0], n_rec) + a.shape[1:], a.dtype), y0)

    def emit(j, t_j, y_j, mc, status, fstep, rec):
        """Signals at grid point j for the live samples: metrics, health, trace record."""
        sig, dy = rate(params, t_j, y_j)
        live = status == STATUS_OK
        good = _finite(dy)  # the rate stands for the signals (as in the RK4 path)
        mc = m_update(mc, j, t_j, sig, y_j, live & good)
        bad = live & ~good
        status = jnp.where(bad, STATUS_NONFINITE, status)
        fstep = jnp.where(bad, j, fstep)
        if rec is not None:
            slot = j // every
            take = (j % every == 0) & live & good
            rec = jax.tree.map(
                lambda buf, v: jnp.where(
                    take.reshape((B,) + (1,) * (buf.ndim - 1)),
                    jax.lax.dynamic_update_slice_in_dim(buf, v[:, None], slot, axis=1), buf),
                rec, y_j)
        return mc, status, fstep, rec

    zero_i = jnp.zeros((B,), jnp.int32)
    mc, status, fstep, rec = emit(jnp.int32(0), t0, y0, mc0, zero_i, zero_i - 1, rec0)
    h0 = jnp.asarray(min(dt, 1e-3 * t_final), dtype)
    h_min = jnp.asarray(1e-12 * t_final, dtype)
    #        t,  h,  y,  k1, next grid j,     mc, status, fstep, n_acc, n_rej, last rejected, rec
    carry = (t0, h0, y0, k1, jnp.int32(1), mc, status, fstep, jnp.int32(0), jnp.int32(0), jnp.bool_(False), rec)

    def cond(c):
        t, _, _, _, j, _, status, _, n_acc, n_rej = c[:10]
        return (j <= n_steps) & (n_acc + n_rej < max_steps) & jnp.any(status == STATUS_OK)

    def body(c):
        t, h, y, k1, j, mc, status, fstep, n_acc, n_rej, was_rej, rec = c
        last = t_final - t <= h * (1.0 + 1e-6)  # this step reaches t_final (exactly)
        h = jnp.where(last, t_final - t, h)
        st = dopri5_step(f, t, y, h, k1)
        live = status == STATUS_OK
        scale = jax.tree.map(lambda a, b: atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)), y, st.y1)
        err = _max_abs_each(jax.tree.map(lambda e, s: jnp.abs(e) / s, st.err, scale))
        trial_ok = _finite(st.y1) & _finite(st.k7)
        err = jnp.where(trial_ok & jnp.isfinite(err), err, jnp.inf)
        E = jnp.max(jnp.where(live, err, 0.0))
        forced = h <= h_min  # cannot shrink further: accept, fail the samples still in error
        accept = (E <= 1.0) | forced
        fac = SAFETY * jnp.where(E > 0, E, 1e-10) ** -0.2
        fac = jnp.clip(fac, FAC_MIN, jnp.where(was_rej, 1.0, FAC_MAX))

        def on_accept(_):
            t1 = jnp.where(last, jnp.asarray(t_final, dtype), t + h)
            small = _max_abs_each(st.y1) <= blowup
            code = jnp.where(~trial_ok, STATUS_NONFINITE,
                             jnp.where(err > 1.0, STATUS_DIVERGED, jnp.where(small, STATUS_OK, STATUS_DIVERGED)))
            fail = live & (code != STATUS_OK)

            def g_cond(gc):
                jj = gc[0]
                return (jj <= n_steps) & ((jj.astype(dtype) * dt <= t1) | last)

            def g_body(gc):
                jj, mc_, status_, fstep_, rec_ = gc
                tj = jnp.minimum(jj.astype(dtype) * dt, t1)
                yj = dense_eval(st.dense, (tj - t) / h)
                # samples that fail in this step see no grid point inside it
                s_in = jnp.where(fail, STATUS_DIVERGED, status_)
                mc_, s_out, fstep_, rec_ = emit(jj, tj, yj, mc_, s_in, fstep_, rec_)
                s_out = jnp.where(fail, status_, s_out)
                return jj + 1, mc_, s_out, fstep_, rec_

            j1, mc1, status1, fstep1, rec1 = jax.lax.while_loop(g_cond, g_body, (j, mc, status, fstep, rec))
            status1 = jnp.where(fail, code, status1).astype(jnp.int32)
            fstep1 = jnp.where(fail, j, fstep1).astype(jnp.int32)
            keep = status1 == STATUS_OK
            y1 = _where(keep, st.y1, y)
            k7 = _where(keep, st.k7, k1)
            return (t1, h * fac, y1, k7, j1, mc1, status1, fstep1, n_acc + 1, n_rej, jnp.bool_(False), rec1)

        def on_reject(_):
            return (t, h * fac, y, k1, j, mc, status, fstep, n_acc, n_rej + 1, jnp.bool_(True), rec)

        return jax.lax.cond(accept, on_accept, on_reject, None)

    t, h, y, k1, j, mc, status, fstep, n_acc, n_rej, _, rec = jax.lax.while_loop(cond, body, carry)
    unfinished = (status == STATUS_OK) & (j <= n_steps)
    status = jnp.where(unfinished, STATUS_UNFINISHED, status).astype(jnp.int32)
    fstep = jnp.where(unfinished, j, fstep).astype(jnp.int32)

    out = jax.vmap(lambda mc_, p, ex: finalize(metrics, mc_, Ctx(p, ex, dt, n_steps)))(mc, params, extras)
    out["status"] = status
    out["fail_step"] = fstep
    out["n_accepted"] = jnp.broadcast_to(n_acc, (B,))
    out["n_rejected"] = jnp.broadcast_to(n_rej, (B,))
    if every is None:
        return out
    t_rec = (jnp.arange(n_rec) * every).astype(dtype) * dt

    def records(p, ys):  # one sample's stored grid states -> its records
        return jax.vmap(lambda t, y: record(rate_one(p, t, y)[0], y))(t_rec, ys)

    return out, jax.vmap(records)(params, rec)
