"""The pure math of Theorem 1 (3.16)-(3.27): L2, the rate a, the constant c, the envelope.

Shared by the streaming metrics inside the scan and by the analyses on tables. Each function
takes JAX or NumPy arrays and returns the same kind (NumPy stays NumPy, so a float64 host
computation is not rounded to JAX's float32 default).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*xs):
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def lyapunov(e1, e2, adapt_err_sq):
    """L2 = 1/2 ||e1||^2 + 1/2 ||e2||^2 + 1/2 (psi_hat - psi*)^2   (3.16), (3.22)

    adapt_err_sq is (psi_hat - psi*)^2 for the scalar law; for the matrix law the
    standard ||W_hat - W*||_F^2 / Gamma (with W* = 0 unless given).
    """
    xp = _xp(e1, e2, adapt_err_sq)
    return 0.5 * (xp.sum(e1 * e1, -1) + xp.sum(e2 * e2, -1) + adapt_err_sq)


def rate_a(kappa1, kappa2, beta):
    """a = min{2 kappa1 - 1, 2 kappa2 - 2, beta}   (3.26); no bound exists when a <= 0."""
    xp = _xp(kappa1, kappa2, beta)
    return xp.minimum(xp.minimum(2.0 * kappa1 - 1.0, 2.0 * kappa2 - 2.0), beta)


def c_base(psi_star, beta, gamma):
    """(beta/2) psi*^2 + 1/gamma: the part of c (3.26) that does not depend on the NN error."""
    return 0.5 * beta * psi_star**2 + 1.0 / gamma


def constant_c(psi_star, sup_eps, beta, gamma):
    """c = (beta/2) psi*^2 + 1/2 sup||eps||^2 + 1/gamma   (3.26)"""
    return c_base(psi_star, beta, gamma) + 0.5 * sup_eps**2


def envelope_gain(t, a):
    """(1 - e^{-a t}) / a, the factor of c in (3.27) (expm1: exact for small a t)."""
    return -_xp(t, a).expm1(-a * t) / a


def envelope(t, L2_0, a, c):
    """L2(t) <= e^{-a t} L2(0) + (c/a)(1 - e^{-a t})   (3.27)"""
    return _xp(t, L2_0, a, c).exp(-a * t) * L2_0 + c * envelope_gain(t, a)


def ultimate_e1_bound(c, a):
    """lim sup ||e1|| <= sqrt(2 c / a): L2 >= 1/2 ||e1||^2 and lim sup L2 <= c/a   (3.27)."""
    return _xp(c, a).sqrt(2.0 * c / a)
