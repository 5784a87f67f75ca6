"""Fixed-step classical RK4 over pytree states, scanned with lax.scan.

``compensated=True`` carries a Kahan compensation term for the state update, which keeps
float32 roundoff from growing with the number of steps (the paper material notes 3e-4 m at
dt = 1e-3 uncompensated over 20 s).

Also here: one Dormand-Prince 5(4) step with its error estimate and dense output, the
building block of the kernel's shared-step adaptive solver (quavjax/kernel.py).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


def _axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def stored(t, tree):
    """tree, written to memory once, on the CPU: a stage rate of an explicit Runge-Kutta step,
    the full model's attitude angles in each evaluation (sim.signals_and_rate passes it to the
    plant), or each step's gust sinusoids (disturbance._frame).

    XLA's CPU fusion copies cheap elementwise producers into every fusion that reads them, so
    the stage states y + c dt k, and a rate that is cheap in them (the Pade sensor's, the
    position's), were recomputed through every earlier stage, in every fusion and every column
    reading them (benchmarks/fusion_cost.py: the paper's loop with one metric, 1,357 -> 817
    width-weighted instructions per sample-step; with a delay 3,297 -> 1,405). It cannot copy
    across a conditional: this one branches on t >= 0 (unbatched in the time loops; a batched t
    gives a select of the two), and the branch taken is the identity, so no value changes; the
    other (x + 0, never taken) keeps the branches distinct. Other platforms: the identity."""

    def cpu(t, tree):
        return jax.lax.cond(t >= 0, lambda x: x, lambda x: jax.tree.map(lambda a: a + 0, x), tree)

    return jax.lax.platform_dependent(t, tree, cpu=cpu, default=lambda t, tree: tree)


def rk4_increment(f, t, y, dt, k1=None):
    """dt * (k1 + 2 k2 + 2 k3 + k4) / 6 for dy/dt = f(t, y); pass k1 = f(t, y) when the caller
    has already evaluated it (the Monte Carlo engine reads its signals for the metrics). The
    stages k2..k4 are ``stored`` (t >= 0)."""
    k1 = f(t, y) if k1 is None else k1
    k2 = stored(t, f(t + 0.5 * dt, _axpy(0.5 * dt, k1, y)))
    k3 = stored(t, f(t + 0.5 * dt, _axpy(0.5 * dt, k2, y)))
    k4 = stored(t, f(t + dt, _axpy(dt, k3, y)))
    return jax.tree.map(lambda a, b, c, d: (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), k1, k2, k3, k4)


def rk4_step(f, t, y, dt):
    return jax.tree.map(jnp.add, y, rk4_increment(f, t, y, dt))


def kahan_add(y, comp, dy):
    """y + dy with Kahan compensation; returns (new y, new compensation)."""
    d = jax.tree.map(jnp.subtract, dy, comp)
    s = jax.tree.map(jnp.add, y, d)
    new_comp = jax.tree.map(lambda si, yi, di: (si - yi) - di, s, y, d)
    return s, new_comp


def make_step(f, dt, *, compensated=False):
    """One RK4 step on the carry (k, y, comp): time t = k * dt from the integer index k, so
    no drift accumulates from repeated t += dt. comp is the Kahan term (zeros if unused)."""

    def step(k, y, comp):
        t = k.astype(jax.tree.leaves(y)[0].dtype) * dt
        dy = rk4_increment(f, t, y, dt)
        if compensated:
            y, comp = kahan_add(y, comp, dy)
        else:
            y = jax.tree.map(jnp.add, y, dy)
        return k + 1, y, comp

    return step


def integrate(f, y0, *, dt, n_steps, k0=0, compensated=False, unroll=1):
    """Advance y0 by n_steps RK4 steps from t = k0 * dt; returns the final state."""
    step = make_step(f, dt, compensated=compensated)

    def body(carry, _):
        return step(*carry), None

    comp = jax.tree.map(jnp.zeros_like, y0)
    carry = (jnp.asarray(k0, jnp.int32), y0, comp)
    (_, y, _), _ = jax.lax.scan(body, carry, None, length=n_steps, unroll=unroll)
    return y


# --- Dormand-Prince 5(4) with its 4th-order dense output (Hairer, Norsett & Wanner, dopri5) ----

_DP_C = (0.2, 0.3, 0.8, 8.0 / 9.0, 1.0)  # c2..c6 (c7 = 1)
_DP_A = (
    (0.2,),
    (3.0 / 40.0, 9.0 / 40.0),
    (44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0),
    (19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0),
    (9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0),
)
_DP_B = (35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0)  # 5th order
# b - b_hat (4th-order embedded solution), over k1..k7
_DP_E = (71.0 / 57600.0, 0.0, -71.0 / 16695.0, 71.0 / 1920.0, -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0)
# dense output (continuous extension of order 4), over k1..k7
_DP_D = (-12715105075.0 / 11282082432.0, 0.0, 87487479700.0 / 32700410799.0, -10690763975.0 / 1880347072.0,
         701980252875.0 / 199316789632.0, -1453857185.0 / 822651844.0, 69997945.0 / 29380423.0)


# the tableau as full (7, 7) rows (row i = the weights of stage i + 1; row 6 = b) and c (7,)
_A_FULL = [[0.0] * 7 for _ in range(7)]
for _i, _row in enumerate(_DP_A):
    _A_FULL[_i + 1][: len(_row)] = list(_row)
_A_FULL[6][:6] = list(_DP_B)
_C_FULL = (0.0,) + _DP_C + (1.0,)


class Dopri5Step(NamedTuple):
    y1: Any  # 5th-order solution at t + h
    k7: Any  # f(t + h, y1): the next step's k1 (first same as last)
    err: Any  # local error estimate y1 - y1_hat (4th order), a pytree like y
    dense: Any  # (r1, r2, r3, r4, r5) for dense_eval


def _combine(h, row, ks):
    """h * sum_j row_j k_j over pytrees, the zero weights of the tableau left out."""
    def one(*kk):
        terms = [w * k for w, k in zip(row, kk) if w != 0.0]
        acc = terms[0]
        for term in terms[1:]:
            acc = acc + term
        return h * acc

    return jax.tree.map(one, *ks)


def dopri5_step(f, t, y, h, k1, *, loop=False) -> Dopri5Step:
    """One Dormand-Prince 5(4) step from (t, y) with k1 = f(t, y) (FSAL: 6 new evaluations).
    h may be an array broadcasting against the state leaves (one step per sample or shared).

    The stages are written out, each stage rate ``stored`` (as RK4's): in the shared-step
    kernel 0.67-0.78x the wall time of the loop below on the paper's loop, 0.59-0.85x on
    ideal_attitude (in-process A/B rounds, simulate_batch, 2026-12-25), at 1.3-1.4x its compile
    time. loop=True: stages 2-6 as a lax.fori_loop over a stacked (7, ...) buffer of the k's, so
    the compiled step holds two evaluations of f instead of six: for a rate too large to
    compile six times (the full model's: written out it compiled 1.6x longer and ran 1.3x
    slower). The two differ by rounding only (benchmarks/stage_differential.py)."""
    if loop:
        return _dopri5_step_loop(f, t, y, h, k1)
    ks = [k1]
    for i in range(1, 6):
        yi = jax.tree.map(jnp.add, y, _combine(h, _DP_A[i - 1], ks))
        ks.append(stored(t, f(t + _DP_C[i - 1] * h, yi)))
    y1 = jax.tree.map(jnp.add, y, _combine(h, _DP_B, ks))
    k7 = stored(t, f(t + h, y1))
    ks.append(k7)
    return _finish(h, y, y1, k1, k7, _combine(h, _DP_E, ks), _combine(h, _DP_D, ks))


def _finish(h, y, y1, k1, k7, err, r5) -> Dopri5Step:
    """The step's output: its dense-output coefficients from y, y1, k1, k7 and r5."""
    r2 = jax.tree.map(jnp.subtract, y1, y)
    r3 = jax.tree.map(lambda a_, d: h * a_ - d, k1, r2)
    r4 = jax.tree.map(lambda d, b, c_: d - h * b - c_, r2, k7, r3)
    return Dopri5Step(y1, k7, err, (y, r2, r3, r4, r5))


def _dopri5_step_loop(f, t, y, h, k1) -> Dopri5Step:
    """dopri5_step(loop=True): stages 2-6 as a loop (lax.fori_loop over a stacked (7, ...)
    buffer of the k's), so the compiled loop body holds one evaluation of f."""
    dtype = jax.tree.leaves(y)[0].dtype
    a = jnp.asarray(_A_FULL, dtype)
    c = jnp.asarray(_C_FULL, dtype)
    K0 = jax.tree.map(lambda k: jnp.zeros((7,) + k.shape, k.dtype).at[0].set(k), k1)

    def comb(row, K):  # h * sum_j row_j K_j over the stage axis
        return jax.tree.map(lambda Kk: h * jnp.tensordot(row, Kk, axes=1), K)

    def stage(i, K):
        yi = jax.tree.map(jnp.add, y, comb(a[i], K))
        ki = f(t + c[i] * h, yi)
        return jax.tree.map(lambda Kk, kk: Kk.at[i].set(kk), K, ki)

    K = jax.lax.fori_loop(1, 6, stage, K0)
    y1 = jax.tree.map(jnp.add, y, comb(a[6], K))
    k7 = f(t + h, y1)
    K = jax.tree.map(lambda Kk, kk: Kk.at[6].set(kk), K, k7)
    return _finish(h, y, y1, k1, k7, comb(jnp.asarray(_DP_E, dtype), K), comb(jnp.asarray(_DP_D, dtype), K))


def dense_eval(dense, theta):
    """y(t + theta h), 0 <= theta <= 1, from Dopri5Step.dense (4th-order accurate)."""
    r1, r2, r3, r4, r5 = dense
    s = 1.0 - theta
    return jax.tree.map(lambda a, b, c, d, e: a + theta * (b + s * (c + theta * (d + s * e))), r1, r2, r3, r4, r5)
