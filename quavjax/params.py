"""The parameter pytree: every numeric quantity of one closed loop, as traced leaves.

Shapes: scalars are (), vectors (3,). A batch is the same pytree with a leading sample
axis on every leaf, so ``jax.vmap(f, in_axes=(0,))(batch)`` sweeps any parameter.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

VECTOR_FIELDS = ("K", "p0", "v0", "wind")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Closed-loop parameters (EQUATIONS.md symbols; SI units).

    kappa1, kappa2: backstepping gains (3.6), (3.14). gamma, beta: scalar-law gains (3.15).
    K (3,): damping diag(Kx, Ky, Kz) [kg/s]. m [kg], g [m/s^2]. p0, v0 (3,): initial state.
    psi0: psi_hat(0). yaw: commanded yaw psi [rad] for (4.1).
    Gamma, sigma: the comparison weight-matrix law's gains.
    thrust_max [N], tilt_max [rad]: limits of the ideal_attitude model (inf = none).
    wind (3,): constant external acceleration disturbance [m/s^2] added to (2.3).
    """

    kappa1: Any = 18.0
    kappa2: Any = 12.0
    gamma: Any = 3.0
    beta: Any = 2.0
    K: Any = (0.25, 0.25, 0.25)
    m: Any = 0.5
    g: Any = 9.81
    p0: Any = (0.3, 0.3, 0.3)
    v0: Any = (0.5, 0.5, 0.5)
    psi0: Any = 0.6
    yaw: Any = math.pi / 4
    Gamma: Any = 3.0
    sigma: Any = 2.0
    thrust_max: Any = math.inf
    tilt_max: Any = math.inf
    wind: Any = (0.0, 0.0, 0.0)

    def replace(self, **changes) -> "Params":
        """A copy with the given fields changed (unknown names raise TypeError)."""
        unknown = set(changes) - set(field_names())
        if unknown:
            raise TypeError(
                f"Params has no field(s) {sorted(unknown)}; fields are {list(field_names())}"
            )
        return dataclasses.replace(self, **changes)

    def as_arrays(self, dtype=None) -> "Params":
        """Every leaf as a jnp array of the default float dtype (float32, or float64 with x64)."""
        dtype = dtype or jnp.result_type(float)
        return Params(**{f: jnp.asarray(getattr(self, f), dtype=dtype) for f in field_names()})

    def to_dict(self) -> dict:
        """Plain Python/NumPy values, for tables and JSON."""
        out = {}
        for f in field_names():
            v = np.asarray(getattr(self, f))
            out[f] = v.tolist() if v.ndim else float(v)
        return out


def field_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(Params))


def paper_params() -> Params:
    """The paper's Section 4 values (EQUATIONS.md), with its [choice]s: K = 0.25 per axis,
    p0 = 0.3·1, v0 = 0.5·1, yaw = pi/4, comparison law Gamma = 3, sigma = 2."""
    return Params().as_arrays()


def batch_size(params: Params) -> int:
    """Leading sample-axis length of a batched Params (scalars have shape (N,))."""
    return int(jnp.shape(params.kappa1)[0])


def broadcast_batch(params: Params, n: int) -> Params:
    """Give every leaf a leading axis of length n (scalars (n,), vectors (n, 3))."""
    p = params.as_arrays()

    def bc(name, x):
        target = (n, 3) if name in VECTOR_FIELDS else (n,)
        return jnp.broadcast_to(x, target)

    return Params(**{f: bc(f, getattr(p, f)) for f in field_names()})
