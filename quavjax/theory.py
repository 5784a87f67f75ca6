"""The pure math of Theorem 1 (3.16)-(3.27): L2, the rate a, the constant c, the envelope.

Shared by the streaming metrics inside the scan and by the analyses on tables.
"""

from __future__ import annotations

import jax.numpy as jnp


def lyapunov(e1, e2, adapt_err_sq):
    """L2 = 1/2 ||e1||^2 + 1/2 ||e2||^2 + 1/2 (psi_hat - psi*)^2   (3.16), (3.22)

    adapt_err_sq is (psi_hat - psi*)^2 for the scalar law; for the matrix law the
    standard ||W_hat - W*||_F^2 / Gamma (with W* = 0 unless given).
    """
    return 0.5 * (jnp.sum(e1 * e1, -1) + jnp.sum(e2 * e2, -1) + adapt_err_sq)


def rate_a(kappa1, kappa2, beta):
    """a = min{2 kappa1 - 1, 2 kappa2 - 2, beta}   (3.26); no bound exists when a <= 0."""
    return jnp.minimum(jnp.minimum(2.0 * kappa1 - 1.0, 2.0 * kappa2 - 2.0), beta)


def constant_c(psi_star, sup_eps, beta, gamma):
    """c = (beta/2) psi*^2 + 1/2 sup||eps||^2 + 1/gamma   (3.26)"""
    return 0.5 * beta * psi_star**2 + 0.5 * sup_eps**2 + 1.0 / gamma


def envelope(t, L2_0, a, c):
    """L2(t) <= e^{-a t} L2(0) + (c/a)(1 - e^{-a t})   (3.27)"""
    decay = jnp.exp(-a * t)
    return decay * L2_0 + (c / a) * (1.0 - decay)
