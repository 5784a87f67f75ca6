"""An independent NumPy implementation of the benchmark's closed loop (no JAX, no quavjax).

The paper's loop: scalar adaptive law (3.14)-(3.15), intermediary model (3.1)-(3.2) with
damping K and gravity, helix reference p_r = [5 sin t, 5 cos t, t], the 16 diagonal Gaussian
centres iota_i = c_i 1, c_i = linspace(-9, 9, 16), width 1, gamma = 3, beta = 2, m = 0.5,
g = 9.81. Written from EQUATIONS.md directly, structure-of-arrays: the state is 7 arrays of
shape (N,), so every operation is one vectorised NumPy call over the batch.

Used by benchmarks/bench.py (NumPy rows, SciPy rhs) and tests/test_accuracy_bench.py
(agreement with quavjax, so the benchmark compares like with like).
"""

from __future__ import annotations

import numpy as np

CENTRES = np.linspace(-9.0, 9.0, 16)
GAMMA, BETA, M, G = 3.0, 2.0, 0.5, 9.81
RADIUS, OMEGA, CLIMB = 5.0, 1.0, 1.0


def rhs(t, y, k1, k2, K):
    """dy/dt for y = (7, N): [px, py, pz, vx, vy, vz, psi]; k1, k2 (N,), K (3, N)."""
    s, c = np.sin(OMEGA * t), np.cos(OMEGA * t)
    pr = (RADIUS * s, RADIUS * c, CLIMB * t)
    dpr = (RADIUS * OMEGA * c, -RADIUS * OMEGA * s, CLIMB)
    ddpr = (-RADIUS * OMEGA**2 * s, -RADIUS * OMEGA**2 * c, 0.0)
    p, v, psi = y[0:3], y[3:6], y[6]
    out = np.empty_like(y)
    e2 = np.empty_like(p)
    chi_sq = np.zeros_like(psi)
    chi_sum = np.zeros_like(psi)
    for i in range(3):
        e1 = p[i] - pr[i]
        e2[i] = v[i] - (-k1 * e1 + dpr[i])  # (3.4)-(3.7)
        da = -k1 * (v[i] - dpr[i]) + ddpr[i]  # d alpha / dt
        chi_sq += v[i] * v[i] + da * da
        chi_sum += v[i] + da
    # ||chi - c 1||^2 = ||chi||^2 - 2 c sum(chi) + 6 c^2; S = sum_i exp(-that)   (2.6)
    d2 = chi_sq[:, None] - 2.0 * chi_sum[:, None] * CENTRES[None, :] + 6.0 * CENTRES[None, :] ** 2
    S = np.exp(-np.maximum(d2, 0.0)).sum(axis=1)
    gain = k2 + GAMMA * psi * S
    out[0:3] = v
    for i in range(3):
        out[3 + i] = -K[i] * v[i] / M - gain * e2[i]  # (2.3) with U = -(k2 + gamma psi S) e2 (3.14)
    out[5] -= G
    out[6] = GAMMA * S * (e2 * e2).sum(axis=0) - BETA * psi  # (3.15)
    return out


def initial_state(p0, v0, psi0):
    """p0, v0 (N, 3), psi0 (N,) -> y (7, N)."""
    return np.concatenate([np.asarray(p0, float).T, np.asarray(v0, float).T, np.asarray(psi0, float)[None]], axis=0)


def rk4(y0, k1, k2, K, *, dt, n_steps, record_every=0):
    """Classical RK4 with t = k dt; returns the final state (7, N) and, if record_every > 0,
    the positions every record_every steps (T, 3, N), T = n_steps // record_every + 1."""
    y = np.array(y0, dtype=float)
    K = np.asarray(K, float)
    rec = [y[0:3].copy()] if record_every else None
    for k in range(n_steps):
        t = k * dt
        a = rhs(t, y, k1, k2, K)
        b = rhs(t + 0.5 * dt, y + 0.5 * dt * a, k1, k2, K)
        c = rhs(t + 0.5 * dt, y + 0.5 * dt * b, k1, k2, K)
        d = rhs(t + dt, y + dt * c, k1, k2, K)
        y = y + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
        if record_every and (k + 1) % record_every == 0:
            rec.append(y[0:3].copy())
    return (y, np.stack(rec)) if record_every else y


def from_workload(draws: dict):
    """(y0, k1, k2, K(3, N)) from benchmarks.workload.sample_numpy()."""
    return (
        initial_state(draws["p0"], draws["v0"], draws["psi0"]),
        np.asarray(draws["kappa1"], float),
        np.asarray(draws["kappa2"], float),
        np.asarray(draws["K"], float).T,
    )


def scipy_rhs_one(k1, k2, K):
    """f(t, y) of one sample for scipy.integrate.solve_ivp (y (7,))."""
    k1a, k2a, Ka = np.array([k1]), np.array([k2]), np.asarray(K, float).reshape(3, 1)

    def f(t, y):
        return rhs(t, y.reshape(7, 1), k1a, k2a, Ka).ravel()

    return f
