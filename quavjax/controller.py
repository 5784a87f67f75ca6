"""Backstepping errors (3.4)-(3.13) and the two adaptive laws, as objects (``LAWS``: name -> law).

ScalarLaw ("scalar"): the paper's law, one adaptive scalar psi_hat     (3.14), (3.15)
MatrixLaw ("matrix"): the comparison weight-matrix law (Figs 6-7), W_hat (P, 3), sigma-modification.
Each law holds its equations: init_state(params, basis) -> adaptive state,
control(params, basis, err, state) -> (U, d state/dt, S, nn_term), size(state) (psi_hat or
||W_hat||_F) and adapt_error_sq (the adaptive term of L2). Laws are static (compile-time).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax.numpy as jnp

from . import basis as rbf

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


@dataclasses.dataclass(frozen=True)
class ScalarLaw:
    """The paper's law: one adaptive scalar psi_hat, the norm of the NN weight matrix."""

    name: ClassVar[str] = "scalar"

    def init_state(self, params, basis: rbf.Basis):
        return jnp.asarray(params.psi0)

    def control(self, params, basis: rbf.Basis, err: Errors, adapt):
        """(U, d psi_hat/dt, S = ||varpi||^2, NN term gamma psi_hat S)."""
        e2 = err.e2
        S = rbf.sq_norm(basis, err.chi)
        gain = params.gamma * adapt * S  # gamma psi_hat ||varpi||^2, compared with kappa2
        U = -params.kappa2 * e2 - gain * e2  # (3.14)
        dpsi = params.gamma * S * _dot3(e2, e2) - params.beta * adapt  # (3.15)
        return U, dpsi, S, gain

    def size(self, adapt):
        """psi_hat."""
        return adapt

    def adapt_error_sq(self, adapt, psi_star, params):
        """(psi_hat - psi*)^2, the adaptive term of L2 (3.16)."""
        return (adapt - psi_star) ** 2


@dataclasses.dataclass(frozen=True)
class MatrixLaw:
    """The comparison law (Figs 6-7): the weight matrix W_hat (P, 3), sigma-modification."""

    name: ClassVar[str] = "matrix"

    def init_state(self, params, basis: rbf.Basis):
        return jnp.zeros((basis.size, 3), dtype=jnp.result_type(params.kappa2))  # W_hat(0) = 0

    def control(self, params, basis: rbf.Basis, err: Errors, adapt):
        """(U, d W_hat/dt, S = ||varpi||^2, NN term ||W^T varpi||)."""
        e2 = err.e2
        phi = rbf.features(basis, err.chi)
        # W^T varpi and ||varpi||^2 as elementwise sums, not dot ops: XLA's CPU fusion (ynn, on by
        # default) compiles small dots differently per program, which changed the last bits
        nn = jnp.sum(adapt * phi[:, None], axis=0)
        U = -params.kappa2 * e2 - nn  # U = -kappa2 e2 - W^T varpi
        dW = params.Gamma * (jnp.outer(phi, e2) - params.sigma * adapt)  # Gamma (varpi e2^T - sigma W)
        return U, dW, jnp.sum(phi * phi), jnp.sqrt(_dot3(nn, nn))

    def size(self, adapt):
        """||W_hat||_F."""
        return jnp.sqrt(jnp.sum(adapt * adapt))

    def adapt_error_sq(self, adapt, psi_star, params):
        """tr(W^T W) / Gamma, the matrix law's adaptive term of its L2."""
        return jnp.sum(adapt * adapt) / params.Gamma


LAWS = {law.name: law for law in (ScalarLaw(), MatrixLaw())}  # the one registry: name -> law


def law_of(law):
    """The law object of a name in LAWS (or the object itself)."""
    if isinstance(law, (ScalarLaw, MatrixLaw)):
        return law
    if law not in LAWS:
        raise ValueError(f"law must be one of {list(LAWS)}, got {law!r}")
    return LAWS[law]
