"""The closed-loop kernel: where every quavjax closed loop is integrated.

What a closed loop means is written once here: ``observe`` (the Signals of a grid state fed to
the Metrics of quavjax.mc.metrics while the sample is ok, the rate's finiteness standing for the
signals), ``health`` (the status code after a step: ok / diverged past blowup / non-finite),
``fail_if_nonfinite`` and ``finalize`` (the metric columns). Two solvers step it:

- fixed-step RK4, ``_one_sample``: one sample, the scan of ``_make_body`` (the RK4 step of
  ``sim.signals_and_rate``, optionally Kahan-compensated, the disturbance frames of
  quavjax.disturbance, optionally a frozen state after a failure), metrics reduced in the carry, and
  optionally records of (signals, state) every ``every`` steps from the same pass;
- shared-step Dormand-Prince 5(4), ``_shared_step_block``: one adaptive step size per block of
  samples (so a block, not a sample, is its unit), the grid states from the dense output.

``block_fn`` is the entry for a block of samples by solver name; ``simulate_batch``'s table, its
trace re-runs and the dopri5 accuracy check (quavjax.mc.accuracy) call it. ``simulate`` (one
run, a decimated Trajectory), ``quavjax.analysis.objective`` (the worst-case search, tuning and
sensitivity: one Metric of the objective's quantities, the step checkpointed for reverse mode)
and ``quavjax.analysis.claims`` (the timing of the scalar and matrix laws) call ``_one_sample``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from . import disturbance as dist_mod
from . import sim
from .integrate import dense_eval, dopri5_step, kahan_add, rk4_increment
from .mc.status import STATUS_DIVERGED, STATUS_NONFINITE, STATUS_OK, STATUS_UNFINISHED
from .options import RK4, ClosedLoop, field_names, flat_keywords, from_flat
from .params import Params


class Ctx(NamedTuple):
    """What a Metric sees of its sample besides the signals and the state."""

    params: Any  # this sample's Params
    extras: Any  # this sample's extras pytree, or None
    dt: float  # static
    n_steps: int  # static


def _tree_where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def _all_finite(tree) -> jnp.ndarray:
    """True if every element of every float leaf is finite. One reduction: XLA CPU does not copy
    it into each consumer, as it did the cheap tail of the isfinite-of-a-sum this replaced (and
    large finite values whose sum overflows are finite)."""
    leaves = [jnp.ravel(x) for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.floating)]
    return jnp.all(jnp.isfinite(jnp.concatenate(leaves)))


def _max_abs(tree) -> jnp.ndarray:
    """The largest |element| of the tree. Not a finiteness test: a NaN need not propagate through
    it (vmapped, XLA CPU's vectorised max drops it); the dopri5 error norm, its one caller, checks
    finiteness apart."""
    leaves = [jnp.max(jnp.abs(x)) for x in jax.tree.leaves(tree)]
    return functools.reduce(jnp.maximum, leaves)


def _finite_max_abs(tree) -> jnp.ndarray:
    """The largest |element| of the float leaves, +inf if any element is NaN or +-inf: a
    finiteness test and the blow-up size in one reduction (a non-finite element becomes +inf
    before the max, so the max never meets a NaN it could drop)."""
    leaves = [jnp.ravel(jnp.where(jnp.isfinite(x), jnp.abs(x), jnp.inf))
              for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.floating)]
    return jnp.max(jnp.concatenate(leaves))


def health(finite, y, blowup):
    """A sample's status code after a step to state y: non-finite unless ``finite`` (what else
    the caller knows to be finite) and every element of y is finite, else diverged when some
    |element of y| > blowup (None: no threshold), else ok. One reduction over y either way."""
    if blowup is None:
        return jnp.where(finite & _all_finite(y), STATUS_OK, STATUS_NONFINITE)
    m = _finite_max_abs(y)
    return jnp.where(finite & (m < jnp.inf), jnp.where(m <= blowup, STATUS_OK, STATUS_DIVERGED), STATUS_NONFINITE)


def observe(rate, metrics, ctx, k, t, y, mc, status, stage=None):
    """The signals of state y at grid index k (time t) fed to the metrics while the sample is ok:
    (sig, k1 = the rate, active, sig_ok, metric carries). The finiteness of the rate (computed
    anyway) stands for the signals: checking every signal would keep signals no metric uses
    (arcsin, arctan of the attitude) alive. Both solvers observe their grid states with it."""
    sig, k1 = rate(t, y, stage)
    active = status == STATUS_OK
    sig_ok = _all_finite(k1)
    new = tuple(m.update(c, k, t, sig, y, ctx) for m, c in zip(metrics, mc))
    return sig, k1, active, sig_ok, _tree_where(active & sig_ok, new, mc)


def fail_if_nonfinite(active, sig_ok, status, fstep, k):
    """(status, fail step) after observing grid state k: an active sample whose signals are not
    finite fails there, non-finite."""
    fail_now = active & ~sig_ok
    return (jnp.where(fail_now, STATUS_NONFINITE, status).astype(jnp.int32),
            jnp.where(fail_now, k, fstep).astype(jnp.int32))


def finalize(metrics, mc, ctx) -> dict:
    """One sample's metric columns from its carries (each column name once; status and
    fail_step are the loop's own)."""
    out = {}
    for m, c in zip(metrics, mc):
        for key, val in m.finalize(c, ctx).items():
            if key in out or key in ("status", "fail_step"):
                raise ValueError(f"metrics: output column {key!r} is produced twice")
            out[key] = jnp.asarray(val)
    return out


def _make_body(p, ex, setup, *, dt, n_steps, model, law, metrics, blowup, compensated, freeze=True):
    """The scan body of one sample: (carry) -> (carry, (sig_k, k)) and the final-state update.
    blowup None: no divergence threshold (finiteness only); freeze=False: a failed sample's state
    is not held at its last good value (for a caller that reads no metric after the failure)."""
    ctx = Ctx(p, ex, dt, n_steps)
    dtype = jnp.result_type(p.kappa1)
    # disturbances: per-run constants here, one frame of values per step (disturbance.advance)
    prep = dist_mod.prepare(p, setup.disturbance, dt)

    def rate(t, y, stage=None):
        return sim.signals_and_rate(t, y, p, setup, model=model, law=law, stage=stage)

    def f(t, y, stage=None):
        return rate(t, y, stage)[1]

    def body(carry, _):
        k, y, comp, mc, status, fstep, dc = carry
        frame, dc = dist_mod.advance(prep, dc, k, p, dt)
        t = k.astype(dtype) * dt
        sig, k1, active, sig_ok, mc = observe(rate, metrics, ctx, k, t, y, mc, status, dist_mod.stage(frame, 0))
        dy = rk4_increment(dist_mod.later_stages(f, frame), t, y, dt, k1=k1)  # RK4 from the k1 already evaluated
        if compensated:
            y_new, comp_new = kahan_add(y, comp, dy)
        else:
            y_new, comp_new = jax.tree.map(jnp.add, y, dy), comp
        code = health(sig_ok, y_new, blowup)
        fail_now = active & (code != STATUS_OK)
        status = jnp.where(fail_now, code, status).astype(jnp.int32)
        fstep = jnp.where(fail_now, jnp.where(sig_ok, k + 1, k), fstep).astype(jnp.int32)
        if freeze:
            keep = status == STATUS_OK
            y = _tree_where(keep, y_new, y)
            comp = _tree_where(keep, comp_new, comp)
        else:
            y, comp = y_new, comp_new
        return (k + 1, y, comp, mc, status, fstep, dc), sig

    def final(carry):
        k, y, comp, mc, status, fstep, dc = carry
        sig, _, active, sig_ok, mc = observe(rate, metrics, ctx, k, k.astype(dtype) * dt, y, mc, status)
        status, fstep = fail_if_nonfinite(active, sig_ok, status, fstep, k)
        return (k, y, comp, mc, status, fstep, dc), sig

    def init():
        y0 = sim.initial_state(p, setup.basis, law, model=model, setup=setup)
        # init gets zeros of the right shapes (it must not count state 0: update does)
        shapes = jax.eval_shape(lambda y: rate(jnp.zeros((), dtype), y)[0], y0)
        sig_z = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        mc0 = tuple(m.init(sig_z, y0, ctx) for m in metrics)
        zero = jnp.zeros((), jnp.int32)
        dc0 = dist_mod.init_carry(prep, p, zero, dt, model=model)
        return (zero, y0, jax.tree.map(jnp.zeros_like, y0), mc0, zero, zero - 1, dc0)

    return init, body, final, ctx


def _one_sample(p, ex, setup, blowup, *, dt, n_steps, model, law, metrics, compensated, unroll, every=None,
                record=None, checkpoint=False, freeze=True):
    """One sample's metrics, status and fail step; with ``every``, also record(sig, y) of the
    states 0, every, 2 every, ..., n_steps (the same steps: an outer scan of inner scans whose
    body is the table pass's scan body). checkpoint: wrap the step in jax.checkpoint (the
    gradients of the analyses' objective: memory O(n_steps x state))."""
    init, body, final, ctx = _make_body(
        p, ex, setup, dt=dt, n_steps=n_steps, model=model, law=law, metrics=metrics,
        blowup=blowup, compensated=compensated, freeze=freeze,
    )

    def step(carry, _):
        return body(carry, _)[0], None

    if checkpoint:  # reverse mode stores the per-step carry only; inside scan CSE is safe and faster
        step = jax.checkpoint(step, prevent_cse=False)

    recs = None
    if every is None:
        carry, _ = jax.lax.scan(step, init(), None, length=n_steps, unroll=unroll)
    else:
        dtype = jnp.result_type(p.kappa1)

        def rec_of(k, y):
            return record(sim.signals_and_rate(k.astype(dtype) * dt, y, p, setup, model=model, law=law)[0], y)

        # the records are computed beside the stepping loop from the carried states, so the loop
        # body is the table pass's body op for op (XLA fuses, and so rounds, it the same way)
        if every == 1:  # an inner loop of one step would be inlined into the outer body: emit states
            carry, (ks, ys) = jax.lax.scan(lambda c, _: (step(c, _)[0], (c[0], c[1])), init(), None,
                                           length=n_steps, unroll=unroll)
            recs = jax.vmap(rec_of)(ks, ys)
        else:
            def outer(carry, _):
                rec = rec_of(carry[0], carry[1])
                carry, _ = jax.lax.scan(step, carry, None, length=every, unroll=unroll)
                return carry, rec

            carry, recs = jax.lax.scan(outer, init(), None, length=n_steps // every)
    carry, sig = final(carry)
    _, y, _, mc, status, fstep, _ = carry
    out = finalize(metrics, mc, ctx)
    out["status"] = status
    out["fail_step"] = fstep
    if every is None:
        return out
    recs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), recs, record(sig, y))
    return out, recs


# --- the shared-step Dormand-Prince 5(4) solver: one adaptive step per block of samples ---------
#
# Each fixed block of samples (engine._blocked) is ONE adaptive Dormand-Prince 5(4) solve: one step
# size for the block, accepted when the largest scaled error over its live samples is <= 1, so the
# most demanding sample of the block sets the step (as it sets the usable dt of fixed-step RK4), but
# only while it is demanding. The metrics observe exactly what the RK4 solver gives them (observe,
# the same function): the Signals of every state on the grid t_k = k dt, k = 0 .. n_steps (dt is
# the metric grid here, not the step), the state at t_k from the step's 4th-order dense output.
# Per sample: status as the RK4 solver's (health, fail_if_nonfinite), plus "unfinished" when the
# block ran out of max_steps before t_final; fail_step is the first grid index the sample did not
# reach in good health. A failed sample is frozen and leaves the error norm, so it cannot stall
# the others. Cost per accepted step: 6 right-hand sides (first same as last), plus one per grid
# point for the signals; a rejected step costs 6.

SAFETY, FAC_MIN, FAC_MAX = 0.9, 0.2, 10.0  # step controller (Hairer's dopri5 defaults)


def _where_each(c, a, b):
    """Per-sample select over pytrees with a leading block axis."""
    return jax.tree.map(lambda x, y: jnp.where(c.reshape(c.shape + (1,) * (x.ndim - 1)), x, y), a, b)


# (B,) per sample of a block: the health check and the largest |element|
_finite_each = jax.vmap(_all_finite)
_max_abs_each = jax.vmap(_max_abs)


def _shared_step_block(params, extras, setup, blowup, rtol, atol, *, dt, n_steps, model, law, metrics, max_steps,
                       every=None, record=None):
    """One block (leading axis B on params / extras) -> per-sample outputs (as _one_sample:
    metric columns, status, fail_step) plus n_accepted / n_rejected, the block's step counts.

    every / record: if set, also return record(sig, y) at grid indices 0, every, 2 every, ...
    (decimated traces), a pytree with leading axes (B, n_steps // every + 1). The loop only stores
    the grid states (which it computes anyway); the records are computed from them after it, so
    the loop is the table pass's loop but for one buffer write (XLA fuses, and rounds, it alike).
    """
    dtype = jnp.result_type(params.kappa1)
    t_final = n_steps * dt
    B = params.kappa1.shape[0]
    loop_stages = sim.plant_of(model).loop_stages

    def rate_one(p, t, y, stage=None):
        return sim.signals_and_rate(t, y, p, setup, model=model, law=law)

    def f(t, y):
        return jax.vmap(rate_one, in_axes=(0, None, 0))(params, t, y)[1]

    y0 = jax.vmap(lambda p: sim.initial_state(p, setup.basis, law, model=model, setup=setup))(params)
    t0 = jnp.zeros((), dtype)
    sig0, k1 = jax.vmap(rate_one, in_axes=(0, None, 0))(params, t0, y0)
    mc0 = jax.vmap(lambda p, ex, s, y: tuple(m.init(s, y, Ctx(p, ex, dt, n_steps)) for m in metrics))(
        params, extras, jax.tree.map(jnp.zeros_like, sig0), y0)
    n_rec = None if every is None else n_steps // every + 1
    rec0 = None
    if every is not None:
        rec0 = jax.tree.map(lambda a: jnp.zeros((a.shape[0], n_rec) + a.shape[1:], a.dtype), y0)

    def emit(j, t_j, y_j, mc, status, fstep, rec):
        """Grid point j observed for the block's samples: metrics, health, trace record."""
        def one(p, ex, y, c, st, fs):
            rate = functools.partial(rate_one, p)
            _, _, active, sig_ok, c = observe(rate, metrics, Ctx(p, ex, dt, n_steps), j, t_j, y, c, st)
            st, fs = fail_if_nonfinite(active, sig_ok, st, fs, j)
            return c, st, fs, active & sig_ok

        mc, status, fstep, took = jax.vmap(one)(params, extras, y_j, mc, status, fstep)
        if rec is not None:
            slot = j // every
            take = (j % every == 0) & took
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
        st = dopri5_step(f, t, y, h, k1, loop=loop_stages)
        live = status == STATUS_OK
        scale = jax.tree.map(lambda a, b: atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)), y, st.y1)
        err = _max_abs_each(jax.tree.map(lambda e, s: jnp.abs(e) / s, st.err, scale))
        trial_ok = _finite_each(st.y1) & _finite_each(st.k7)
        err = jnp.where(trial_ok & jnp.isfinite(err), err, jnp.inf)
        E = jnp.max(jnp.where(live, err, 0.0))
        forced = h <= h_min  # cannot shrink further: accept, fail the samples still in error
        accept = (E <= 1.0) | forced
        fac = SAFETY * jnp.where(E > 0, E, 1e-10) ** -0.2
        fac = jnp.clip(fac, FAC_MIN, jnp.where(was_rej, 1.0, FAC_MAX))

        def on_accept(_):
            t1 = jnp.where(last, jnp.asarray(t_final, dtype), t + h)
            # a sample still in error after a forced step has diverged
            code = jnp.where(trial_ok & (err > 1.0), STATUS_DIVERGED,
                             jax.vmap(health, in_axes=(0, 0, None))(trial_ok, st.y1, blowup))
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
            y1 = _where_each(keep, st.y1, y)
            k7 = _where_each(keep, st.k7, k1)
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


# --- the kernel's entry for a block of samples -----------------------------------------------------

def block_fn(*, integrator, dt, n_steps, model, law, metrics, compensated=False, unroll=1, max_steps=None,
             every=None, record=None):
    """The closed loop of one block of samples solved by the named solver (options.SOLVERS):
    (params, extras, setup, blowup, (rtol, atol)) of the block (leading axis B) -> per-sample
    output dict (and, with ``every``, the records of every sample: traces). "rk4": _one_sample
    vmapped (compensated, unroll; tol unused); "dopri5": _shared_step_block (max_steps). The table,
    the trace re-runs and the accuracy check all call this, so they run the same block code."""
    if integrator == "dopri5":
        def adaptive(p, ex, setup, blowup, tol):
            return _shared_step_block(p, ex, setup, blowup, tol[0], tol[1], dt=dt, n_steps=n_steps, model=model,
                                      law=law, metrics=metrics, max_steps=max_steps, every=every, record=record)

        return adaptive
    if integrator != "rk4":
        raise ValueError(f"integrator must be one of 'rk4', 'dopri5'; got {integrator!r}")
    # freeze=False: a failed sample's state is not held at its last good value. Nothing of the
    # block's output reads it (its metric updates stop at the failure, its trace records are NaN
    # from fail_step on), and the hold cost a select per state leaf per step (README "Speed";
    # benchmarks/answers_diff.py: 692 of 692 columns bitwise the same, float32 and float64). The
    # analyses' objective was left with the hold (not measured): its reverse mode differentiates
    # through the metrics' where, which a diverged state's NaN would reach.
    fn = functools.partial(
        _one_sample, dt=dt, n_steps=n_steps, model=model, law=law, metrics=metrics,
        compensated=compensated, unroll=unroll, every=every, record=record, freeze=False,
    )
    return lambda p, ex, setup, blowup, tol: jax.vmap(fn, in_axes=(0, 0, None, None))(p, ex, setup, blowup)


_SIMULATE_FLAT = field_names(ClosedLoop) + field_names(RK4)  # the fields simulate takes by name


class Trajectory(NamedTuple):
    """A decimated run: T = n_steps // save_every + 1 samples, t[0] = 0."""

    t: jnp.ndarray  # (T,)
    p: jnp.ndarray  # (T, 3)
    v: jnp.ndarray  # (T, 3)
    e1: jnp.ndarray  # (T, 3)
    e2: jnp.ndarray  # (T, 3)
    chi: jnp.ndarray  # (T, 6) NN input (3.13)
    U: jnp.ndarray  # (T, 3)
    accel_in: jnp.ndarray  # (T, 3)
    thrust: jnp.ndarray  # (T,)
    attitude: jnp.ndarray  # (T, 3)
    psi_hat: Optional[jnp.ndarray]  # (T,) scalar law, else None
    W: Optional[jnp.ndarray]  # (T, P, 3) matrix law, else None
    adapt_norm: jnp.ndarray  # (T,) psi_hat or ||W_hat||_F
    S: jnp.ndarray  # (T,)
    nn_term: jnp.ndarray  # (T,)
    L2: jnp.ndarray  # (T,)
    inner: Any = None  # Inner trace (T, ...) of the full model / sensor states, else None
    status: Any = None  # () int32: 0 ok, 2 non-finite (quavjax.mc.status); records from fail_step on are NaN
    fail_step: Any = None  # () int32: the step whose state failed, -1 if none


@functools.partial(jax.jit, static_argnames=("dt", "n_steps", "save_every", "model", "law", "compensated", "unroll"))
def _simulate(params, setup, *, dt, n_steps, save_every, model, law, compensated, unroll=1):
    dtype = jnp.result_type(params.kappa1)
    # the loop records the states only; their signals are evaluated after it, all at once (in the
    # loop they would cost a serial evaluation per record: twice the run's time on one sample)
    out, ys = _one_sample(params, None, setup, None, dt=dt, n_steps=n_steps, model=model, law=law, metrics=(),
                          compensated=compensated, unroll=unroll, every=save_every, record=lambda sig, y: y,
                          freeze=False)
    n_rec = n_steps // save_every + 1
    steps = jnp.arange(n_rec) * save_every
    t = steps.astype(dtype) * dt  # the times the kernel evaluates the states at (k dt)
    sig = jax.vmap(lambda ti, yi: sim.signals_and_rate(ti, yi, params, setup, model=model, law=law)[0])(t, ys)
    # a failed run's records from the failed step on are NaN (its state is not frozen here: no
    # metric reads it, and holding it cost a select per step)
    bad = (out["status"] != STATUS_OK) & (steps >= out["fail_step"])

    def mask(a):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            return a
        return jnp.where(bad.reshape((n_rec,) + (1,) * (a.ndim - 1)), jnp.nan, a)

    ys, sig = jax.tree.map(mask, (ys, sig))
    scalar = law == "scalar"
    return Trajectory(
        t=t, p=ys.p, v=ys.v, e1=sig.e1, e2=sig.e2, chi=sig.chi, U=sig.U, accel_in=sig.accel_in, thrust=sig.thrust,
        attitude=sig.attitude, psi_hat=ys.adapt if scalar else None, W=None if scalar else ys.adapt,
        adapt_norm=sig.adapt_norm, S=sig.S, nn_term=sig.nn_term, L2=sig.L2,
        inner=ys.inner if isinstance(ys.inner, sim.Inner) else None,
        status=out["status"], fail_step=out["fail_step"],
    )


@flat_keywords(_SIMULATE_FLAT)
def simulate(
    params: Params,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    *,
    t_final: float = 20.0,
    save_every: int = 10,
    **flat,
) -> Trajectory:
    """One closed-loop run by fixed-step RK4; returns the trace every `save_every` steps.

    loop: a ``quavjax.ClosedLoop`` (model, law, reference, basis, psi_star, disturbance; default
    the paper's); solver: ``quavjax.RK4(dt, compensated, unroll)`` (default dt = 1e-3). Their fields may
    also be given by name (``dt=``, ``model=`` ...), as earlier versions took them, not both.
    reference: None (the paper's helix), a dict such as {"kind": "hover", "point": [1, -1, 2]}
    (kinds: helix, hover, step, figure8; see quavjax.reference), or any callable
    ``reference(t) -> (p_r, dp_r, ddp_r)`` (each (3,)), e.g. a lambda: one that is not a pytree of
    arrays is compiled in as a constant (a new one compiles anew).
    Every concrete Params value must lie in its range (quavjax.params.RANGES; ValueError naming
    the field, the value and the range); NaN is refused.
    basis: a quavjax.basis.Basis (default: the paper's 16 diagonal centres, width 1).
    psi_star: the psi* used in L2 (default 0, the Psi = 0 choice of Theorem 1).
    compensated: Kahan-compensated state update (useful in float32 with small dt).
    disturbance: "auto" (default: gusts / noise / delay compiled in iff a Params field of theirs
    is nonzero; all zero = the undisturbed loop, bit for bit; under jit / vmap, where params are
    traced, "auto" means off: pass True or a Spec there), True, False/None (off, their
    fields ignored), a dict of disturbance.Spec fields, or a Spec. See quavjax.disturbance.
    model "full": the cascaded quadrotor of quavjax.full (attitude loop, rotors); its trace of
    extra states is Trajectory.inner (Inner(plant=FullState, sensor=...), else None).
    Float dtype: float32, or float64 when jax_enable_x64 is on.
    The run is the Monte Carlo table's kernel (``_one_sample``) with no metrics: a sample of
    ``simulate_batch`` with the same arguments gives the same states (to the rounding of its
    vmapped, fused code). A run whose state or signals go non-finite has status 2 and NaN records
    from its fail_step on.
    """
    loop, solver, _, _ = from_flat("simulate", flat, loop=loop, solver=solver, allowed=_SIMULATE_FLAT)
    if not isinstance(solver, RK4):
        raise ValueError(f"simulate integrates by fixed-step RK4 (quavjax.RK4); got {type(solver).__name__} "
                         "(the shared-step Dopri5 is simulate_batch's)")
    n_steps, setup = sim.check_simulate(params, t_final=t_final, dt=solver.dt, save_every=save_every,
                                        model=loop.model, law=loop.law, reference=loop.reference, basis=loop.basis,
                                        psi_star=loop.psi_star, disturbance=loop.disturbance)
    return _simulate(params.as_arrays(), setup, dt=float(solver.dt), n_steps=n_steps, save_every=save_every,
                     model=loop.model, law=loop.law, compensated=solver.compensated, unroll=solver.unroll)

