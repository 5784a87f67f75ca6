"""The closed-loop kernel: the one loop that integrates a quavjax closed loop.

``_one_sample`` runs one sample: the scan of ``_make_body`` (the RK4 step of
``sim.signals_and_rate``, optionally Kahan-compensated, the disturbance frames of
quavjax.disturbance, per-sample health: status / fail step, a frozen state after a failure) with a
tuple of Metrics (quavjax.mc.metrics protocol) reduced in the carry, and optionally records of
(signals, state) every ``every`` steps from the same pass. Everything that integrates a loop with
fixed steps calls it:

- ``simulate`` (one run, a decimated Trajectory: no metrics, records every ``save_every``);
- ``quavjax.mc.engine.simulate_batch`` (vmapped over a block of samples; table and traces);
- ``quavjax.analysis.objective`` (the worst-case search, tuning and sensitivity: one Metric of the
  objective's quantities, the step checkpointed for reverse mode);
- ``quavjax.analysis.claims`` (the timing of the scalar and matrix laws).

The shared-step adaptive solver (integrator="dopri5") is quavjax.mc.shared_step: one step size
per block, so a block, not a sample, is its unit; it uses the same Signals, Metrics, status codes
and record protocol.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from . import disturbance as dist_mod
from . import sim
from .integrate import kahan_add, rk4_increment
from .mc.status import STATUS_DIVERGED, STATUS_NONFINITE, STATUS_OK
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
    leaves = [jnp.max(jnp.abs(x)) for x in jax.tree.leaves(tree)]
    return functools.reduce(jnp.maximum, leaves)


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

    def update_metrics(mc, k, t, sig, y, ok):
        new = tuple(m.update(c, k, t, sig, y, ctx) for m, c in zip(metrics, mc))
        return _tree_where(ok, new, mc)

    def observe(k, y, mc, status, stage=None):
        """Signals of state k fed to the metrics (while the sample is ok), and its rate k1."""
        t = k.astype(dtype) * dt
        sig, k1 = rate(t, y, stage)
        active = status == STATUS_OK
        # finiteness of the rate (computed anyway) stands for the signals: checking every
        # signal would keep signals no metric uses (arcsin, arctan of the attitude) alive
        sig_ok = _all_finite(k1)
        return t, sig, k1, active, sig_ok, update_metrics(mc, k, t, sig, y, active & sig_ok)

    def body(carry, _):
        k, y, comp, mc, status, fstep, dc = carry
        frame, dc = dist_mod.advance(prep, dc, k, p, dt)
        t, sig, k1, active, sig_ok, mc = observe(k, y, mc, status, dist_mod.stage(frame, 0))
        dy = rk4_increment(dist_mod.later_stages(f, frame), t, y, dt, k1=k1)  # RK4 from the k1 already evaluated
        if compensated:
            y_new, comp_new = kahan_add(y, comp, dy)
        else:
            y_new, comp_new = jax.tree.map(jnp.add, y, dy), comp
        y_ok = _all_finite(y_new)
        if blowup is None:  # no divergence threshold (simulate): the finiteness checks only
            code = jnp.where(~sig_ok | ~y_ok, STATUS_NONFINITE, STATUS_OK)
        else:
            small = _max_abs(y_new) <= blowup
            code = jnp.where(~sig_ok | ~y_ok, STATUS_NONFINITE, jnp.where(small, STATUS_OK, STATUS_DIVERGED))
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
        _, sig, _, active, sig_ok, mc = observe(k, y, mc, status)
        fail_now = active & ~sig_ok
        status = jnp.where(fail_now, STATUS_NONFINITE, status).astype(jnp.int32)
        fstep = jnp.where(fail_now, k, fstep).astype(jnp.int32)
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

