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

VECTOR_FIELDS = (
    "K", "p0", "v0", "wind",
    "inertia", "gust_std", "noise_p", "noise_v", "noise_att", "noise_rate",  # full model, disturbance.py
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Closed-loop parameters (docs/equations.md symbols; SI units).

    kappa1, kappa2: backstepping gains (3.6), (3.14). gamma, beta: scalar-law gains (3.15).
    K (3,): damping diag(Kx, Ky, Kz) [kg/s]. m [kg], g [m/s^2]. p0, v0 (3,): initial state.
    psi0: psi_hat(0). yaw: commanded yaw psi [rad] for (4.1).
    Gamma, sigma: the comparison weight-matrix law's gains.
    thrust_max [N], tilt_max [rad]: limits of the ideal_attitude model (inf = none).
    uz_min [m/s^2]: ideal_attitude only: the vertical demand Uz is raised to at least uz_min
      before (4.1) (-inf = (4.1) as printed, whose arctan flips theta's branch when Uz < 0).
    wind (3,): constant external acceleration disturbance [m/s^2] added to (2.3).

    The `full` model (quavjax/full.py; docs/equations.md, Appendix (5.1)-(5.8) and (2.4)); no effect on
    the other models:
    inertia (3,): diag(Ix, Iy, Iz) [kg m^2]. rotor_b [N s^2], rotor_d [N m s^2], arm l [m]:
      rotor mixing (2.4). omega_max [rad/s]: rotor-speed limit (inf = none).
      motor_tau [s]: first-order motor lag on the rotor speeds (0 = none; else >= dt).
    kappa3, kappa4, gamma_a, beta_a, psi_a0: attitude-loop gains (5.5)-(5.8) and psi_hat_a(0)
      [choice: 100, 100 = 5-8x the position loop's kappa1, kappa2; gamma_a, beta_a, psi_a0 =
      the paper's position-loop 3, 2, 0.6].
    cmd_omega [rad/s], cmd_zeta: second-order command filter on (5.3) that gives eta_re and
      its first two derivatives [choice: 200 rad/s, 1.0 (critically damped)].
    Disturbances and sensing (quavjax/disturbance.py; all zero = off, the default):
    gust_std (3,): RMS gust acceleration per axis [m/s^2]; gust_omega [rad/s]: corner of the
      first-order (Dryden-type) spectrum the gust frequencies are drawn from.
    noise_p (3,) [m], noise_v (3,) [m/s]: measurement-noise std on p, v (what the position
      controller reads); noise_att (3,) [rad], noise_rate (3,) [rad/s]: on the attitude and
      body rates the full model's attitude controller reads. noise_period [s]: sensor sample
      period (samples linearly interpolated in time).
    delay [s]: latency of the p, v measurements (second-order Pade; 0 = none, else >= 2 dt).
    dist_seed: the integer-valued seed of the run's gusts and noise (a float leaf so that
      grad / as_arrays work over Params; exact below 2**24 in float32).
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
    uz_min: Any = -math.inf
    wind: Any = (0.0, 0.0, 0.0)
    # full model (quavjax/full.py)
    inertia: Any = (4.85e-3, 4.85e-3, 8.81e-3)
    rotor_b: Any = 2.98e-6
    rotor_d: Any = 1.14e-7
    arm: Any = 0.225
    omega_max: Any = math.inf
    motor_tau: Any = 0.0
    kappa3: Any = 100.0
    kappa4: Any = 100.0
    gamma_a: Any = 3.0
    beta_a: Any = 2.0
    psi_a0: Any = 0.6
    cmd_omega: Any = 200.0
    cmd_zeta: Any = 1.0
    # disturbances and sensing (quavjax/disturbance.py); zeros = off
    gust_std: Any = (0.0, 0.0, 0.0)
    gust_omega: Any = 1.0
    noise_p: Any = (0.0, 0.0, 0.0)
    noise_v: Any = (0.0, 0.0, 0.0)
    noise_att: Any = (0.0, 0.0, 0.0)
    noise_rate: Any = (0.0, 0.0, 0.0)
    noise_period: Any = 0.01
    delay: Any = 0.0
    dist_seed: Any = 0.0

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
    """The paper's Section 4 values (docs/equations.md), with its [choice]s: K = 0.25 per axis,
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
