"""Fixed-step classical RK4 over pytree states, scanned with lax.scan.

``compensated=True`` carries a Kahan compensation term for the state update, which keeps
float32 roundoff from growing with the number of steps (EQUATIONS notes: 3e-4 m at
dt = 1e-3 uncompensated over 20 s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_increment(f, t, y, dt, k1=None):
    """dt * (k1 + 2 k2 + 2 k3 + k4) / 6 for dy/dt = f(t, y); pass k1 = f(t, y) when the caller
    has already evaluated it (the Monte Carlo engine reads its signals for the metrics)."""
    k1 = f(t, y) if k1 is None else k1
    k2 = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, y))
    k3 = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, y))
    k4 = f(t + dt, _axpy(dt, k3, y))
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
