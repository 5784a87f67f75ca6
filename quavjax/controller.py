"""Backstepping errors (3.4)-(3.13) and the two adaptive laws, selectable by name.

"scalar": the paper's law, one adaptive scalar psi_hat     (3.14), (3.15)
"matrix": the comparison weight-matrix law (Figs 6-7), W_hat (P, 3), sigma-modification.
Each law is an init/update pair: init(params, basis) -> adaptive state,
control(params, basis, e2, chi, state) -> (U, d state/dt, S, nn_term).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import basis as rbf

LAWS = ("scalar", "matrix")


def _dot3(a, b):
    """a . b over the leading component axis, written out (stays in one fusion under vmap)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class Errors(NamedTuple):
    e1: jnp.ndarray  # (3,)
    e2: jnp.ndarray  # (3,)
    chi: jnp.ndarray  # (6,) NN input [v, d alpha_e / dt]


def errors(p, v, ref_t, params) -> Errors:
    pr, dpr, ddpr = ref_t
    e1 = p - pr  # (3.4)
    alpha = -params.kappa1 * e1 + dpr  # (3.6) virtual control
    e2 = v - alpha  # (3.7)
    dalpha = -params.kappa1 * (v - dpr) + ddpr  # exact d alpha_e/dt
    return Errors(e1, e2, jnp.concatenate([v, dalpha]))  # chi (3.13)


def init_state(law: str, params, basis: rbf.Basis):
    if law == "scalar":
        return jnp.asarray(params.psi0)
    if law == "matrix":
        return jnp.zeros((basis.size, 3), dtype=jnp.result_type(params.kappa2))  # W_hat(0) = 0
    raise ValueError(f"law must be one of {LAWS}, got {law!r}")


def control(law: str, params, basis: rbf.Basis, err: Errors, adapt):
    """(U, d adapt/dt, S = ||varpi||^2, NN term magnitude)."""
    e2 = err.e2
    if law == "scalar":
        S = rbf.sq_norm(basis, err.chi)
        gain = params.gamma * adapt * S  # gamma psi_hat ||varpi||^2, compared with kappa2
        U = -params.kappa2 * e2 - gain * e2  # (3.14)
        dpsi = params.gamma * S * _dot3(e2, e2) - params.beta * adapt  # (3.15)
        return U, dpsi, S, gain
    if law == "matrix":
        phi = rbf.features(basis, err.chi)
        # W^T varpi and ||varpi||^2 as elementwise sums, not dot ops: XLA's CPU fusion (ynn, on by
        # default) compiles small dots differently per program, which changed the last bits
        nn = jnp.sum(adapt * phi[:, None], axis=0)
        U = -params.kappa2 * e2 - nn  # U = -kappa2 e2 - W^T varpi
        dW = params.Gamma * (jnp.outer(phi, e2) - params.sigma * adapt)  # Gamma (varpi e2^T - sigma W)
        return U, dW, jnp.sum(phi * phi), jnp.sqrt(_dot3(nn, nn))
    raise ValueError(f"law must be one of {LAWS}, got {law!r}")


def adapt_size(law: str, adapt):
    """psi_hat for the scalar law; ||W_hat||_F for the matrix law."""
    return adapt if law == "scalar" else jnp.sqrt(jnp.sum(adapt * adapt))
