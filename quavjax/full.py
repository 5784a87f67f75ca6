"""The `full` cascaded quadrotor: attitude dynamics, the appendix's adaptive NN attitude
controller, a command filter, rotor mixing with limits and optional motor lag.

docs/equations.md, Appendix (5.1)-(5.8) and rotor mixing (2.4). One evaluation, given the position
controller's request U (3.14):

1. Commands (5.3) = (4.1): eta_re = [phi_re, theta_re, yaw] and u_cmd = m ||U|| (3.3), shaped
   exactly as the ideal_attitude model shapes them (uz_min floor, tilt_max clip, thrust_max):
   ``plant.realised_input("ideal_attitude", ...)`` is reused so the two models stay in step.
2. eta_re's derivatives [choice]: a second-order command filter per angle,
       d2 eta_c/dt2 = omega_n^2 (eta_re - eta_c) - 2 zeta omega_n d eta_c/dt,
   whose states give eta_c, d eta_c/dt and d2 eta_c/dt2 exactly (command-filtered
   backstepping); the attitude loop tracks eta_c. Exact forward-mode differentiation of (5.3)
   (jax.jvp along the closed loop) is used only for the initial state (``init_state``); during
   the run it is NOT implemented: d2 eta_re/dt2 needs d/dt of the realised thrust, which under
   rotor clipping depends on the torque being computed (an algebraic loop).
3. Attitude controller (5.5)-(5.8) on the measured attitude eta1 and body rates Omega:
       e_eta1 = eta1 - eta_c, alpha_eta = -kappa3 e_eta1 + d eta_c/dt, eta2 = Phi(eta1) Omega,
       e_eta2 = eta2 - alpha_eta, d alpha_eta/dt = -kappa3 (eta2 - d eta_c/dt) + d2 eta_c/dt2,
       tau = -I Phi^-1(eta1) (kappa4 + gamma_a psi_a ||varpi_a||^2) e_eta2          (5.7)
       d psi_a/dt = gamma_a ||varpi_a||^2 ||e_eta2||^2 - beta_a psi_a              (5.8)
   with varpi_a the RBF vector of x_a = [eta1, eta2, d alpha_eta/dt] in R^9 [choice: 16
   centres c_i * ones(9), c_i evenly spaced in [-9, 9], width 1: the paper's position-loop
   layout carried over to R^9; see ``attitude_basis``]. The controller uses the plant's
   inertia (no inertia mismatch).
4. Rotor mixing (2.4) solved for the squared rotor speeds w_i = omega_i^2, clipped to
   [0, omega_max^2]; with motor_tau > 0 the rotor speeds follow sqrt(w_i) through a
   first-order lag d omega_i/dt = (sqrt(w_i) - omega_i) / motor_tau.
5. Rigid body (5.1)-(5.2): I dOmega/dt = -Omega x (I Omega) + tau, d eta1/dt = Phi(eta1) Omega,
   and the translational plant (2.3) receives R(eta1) e3 u_p / m with the realised
   u_p = b sum_i w_i.

Initial state [choice]: the ideal_attitude model's attitude and attitude rate at t = 0 (the
rate by forward-mode differentiation of (5.3) along the closed loop), shifted by the command
filter's steady ramp lag; see ``init_state``.

Euler angles: Phi(eta1) has 1/cos(theta); a run whose pitch reaches +-pi/2 returns non-finite
numbers for that sample only (no exception under vmap).

Default attitude gains [choice]: kappa3 = kappa4 = 100, omega_n = 200 rad/s, zeta = 1: inner
poles 5-8x faster than the paper's kappa1 = 18, kappa2 = 12. Measured (hover step, kappa1 = 3,
kappa2 = 4, float64): the distance to ideal_attitude halves each time the inner loop's speed
doubles (7.0e-3 m at the defaults). Rotors cannot reverse, so clipping w at 0 raises the
realised thrust; with it these gains diverge for motor_tau >= 0.02 s or 100 Hz position noise
of 1 cm, while kappa3 = kappa4 = 50, omega_n = 100 tolerate 10 ms and 1 cm.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import basis as rbf
from . import plant

MODELS = ("full",)

_TINY = 1e-30


class FullState(NamedTuple):
    """The full model's extra states (sim.State.inner.plant)."""

    eta: jnp.ndarray  # (3,) [phi, theta, psi]  eta1
    omega: jnp.ndarray  # (3,) body rates Omega [rad/s]
    psi_a: jnp.ndarray  # () attitude adaptive scalar psi_hat_a (5.8)
    cmd: jnp.ndarray  # (3,) command-filter output eta_c
    cmd_rate: jnp.ndarray  # (3,) d eta_c / dt
    rotor: jnp.ndarray  # (4,) rotor speeds [rad/s] (motor-lag state; frozen when motor_tau = 0)


class Actuation(NamedTuple):
    """What one evaluation of the full model produced besides the state rate."""

    accel_in: jnp.ndarray  # (3,) realised R(eta1) e3 u_p / m
    thrust: jnp.ndarray  # () realised u_p
    torque: jnp.ndarray  # (3,) realised body torque
    w: jnp.ndarray  # (4,) realised squared rotor speeds
    S_a: jnp.ndarray  # () ||varpi_a||^2


def attitude_basis(count: int = 16, low: float = -9.0, high: float = 9.0, width: float = 1.0) -> rbf.Basis:
    """varpi_a's centres [choice]: c_i * ones(9), c_i evenly spaced in [low, high], width 1."""
    if count < 1:
        raise ValueError(f"attitude basis count must be >= 1, got {count}")
    if not width > 0:
        raise ValueError(f"attitude basis width must be > 0, got {width}")
    c = np.linspace(low, high, count) if count > 1 else np.array([(low + high) / 2])
    dtype = jnp.result_type(float)
    cls = getattr(rbf, "DiagonalBasis", rbf.Basis)  # the diagonal fast path of basis._log_features
    return cls(jnp.asarray(np.repeat(c[:, None], 9, axis=1), dtype), jnp.asarray(width, dtype))


def euler_rate_matrix(eta):
    """Phi(eta1): d eta1/dt = Phi Omega   (5.2)  (3, 3); the loop uses `euler_rates`."""
    sf, cf = jnp.sin(eta[0]), jnp.cos(eta[0])
    ct, tt = jnp.cos(eta[1]), jnp.tan(eta[1])
    one, zero = jnp.ones_like(sf), jnp.zeros_like(sf)
    return jnp.stack(
        [
            jnp.stack([one, sf * tt, cf * tt]),
            jnp.stack([zero, cf, -sf]),
            jnp.stack([zero, sf / ct, cf / ct]),
        ]
    )


def euler_rates(eta, omega):
    """Phi(eta1) Omega   (5.2), written out (no small matmuls under vmap)."""
    sf, cf = jnp.sin(eta[0]), jnp.cos(eta[0])
    ct = jnp.cos(eta[1])
    q, r = omega[1], omega[2]
    a = sf * q + cf * r
    return jnp.stack([omega[0] + jnp.tan(eta[1]) * a, cf * q - sf * r, a / ct])


def body_rates(eta, deta):
    """Phi(eta1)^-1 d eta1/dt (no singularity), written out."""
    sf, cf = jnp.sin(eta[0]), jnp.cos(eta[0])
    st, ct = jnp.sin(eta[1]), jnp.cos(eta[1])
    return jnp.stack([deta[0] - st * deta[2], cf * deta[1] + sf * ct * deta[2], -sf * deta[1] + cf * ct * deta[2]])


def _cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def mix(w, params):
    """(u_p, tau (3,)) from squared rotor speeds w (4,)   (2.4)"""
    b, d, bl = params.rotor_b, params.rotor_d, params.rotor_b * params.arm
    u = b * (w[0] + w[1] + w[2] + w[3])
    tau = jnp.stack([bl * (w[1] - w[3]), bl * (w[2] - w[0]), d * (w[0] - w[1] + w[2] - w[3])])
    return u, tau


def unmix(u, tau, params):
    """The exact inverse of (2.4): squared rotor speeds w (4,) for thrust u and torque tau."""
    b, d, bl = params.rotor_b, params.rotor_d, params.rotor_b * params.arm
    base = u / (4.0 * b)
    r, p, y = tau[0] / (2.0 * bl), tau[1] / (2.0 * bl), tau[2] / (4.0 * d)
    return jnp.stack([base - p + y, base + r - y, base + p + y, base - r - y])


def rotor_command(u, tau, params):
    """(2.4) solved for w = omega^2 and clipped to [0, omega_max^2] (rotor saturation)."""
    finite = jnp.isfinite(params.omega_max)  # double where: no NaN gradient at omega_max = inf
    w_max = jnp.where(finite, jnp.where(finite, params.omega_max, 0.0) ** 2, jnp.inf)
    return jnp.clip(unmix(u, tau, params), 0.0, w_max)


def commands(U, params):
    """(eta_re (3,), u_cmd ()): the attitude (5.3) = (4.1) and thrust (3.3) realising U,
    with the ideal_attitude model's shaping (uz_min, tilt_max, thrust_max)."""
    uz = jnp.maximum(U[2], params.uz_min)  # the same steps as plant.realised_input("ideal_attitude")
    U = jnp.stack([U[0], U[1], uz])  # (tested equal), without its scatter, slow under vmap
    att = plant.attitude_from_U(U, params.yaw)
    u_cmd = jnp.minimum(plant.thrust(U, params.m), params.thrust_max)
    lim = params.tilt_max
    eta_re = jnp.stack([jnp.clip(att[0], -lim, lim), jnp.clip(att[1], -lim, lim), att[2]])
    return eta_re, u_cmd


def attitude_control(eta, omega, psi_a, ref, params, basis: rbf.Basis):
    """(tau (3,), d psi_a/dt, S_a) of (5.5)-(5.8) from the (measured) attitude and rates.
    ref = (eta_c, d eta_c/dt, d2 eta_c/dt2)."""
    eta_c, deta_c, ddeta_c = ref
    eta2 = euler_rates(eta, omega)  # (5.2)
    e1 = eta - eta_c  # e_eta1
    alpha = -params.kappa3 * e1 + deta_c  # alpha_eta
    e2 = eta2 - alpha  # e_eta2
    dalpha = -params.kappa3 * (eta2 - deta_c) + ddeta_c  # d alpha_eta / dt
    S_a = rbf.sq_norm(basis, jnp.concatenate([eta, eta2, dalpha]))  # ||varpi_a||^2 on R^9
    v = (params.kappa4 + params.gamma_a * psi_a * S_a) * e2
    tau = -params.inertia * body_rates(eta, v)  # (5.7), I diagonal
    dpsi_a = params.gamma_a * S_a * jnp.sum(e2 * e2) - params.beta_a * psi_a  # (5.8)
    return tau, dpsi_a, S_a


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, _TINY))


def init_state(U_of, params) -> FullState:
    """The initial state [choice] from U_of(s), the position controller's request along the
    ideal_attitude closed loop's flow at time s (only U_of(0) and its derivative are used).

    eta_re(0) and d eta_re/dt(0) come from forward-mode differentiation (jax.jvp) of (5.3)
    along that flow. The command filter starts in its steady state for a ramp (eta_c lags
    eta_re by 2 zeta / omega_n * d eta_re/dt, d eta_c/dt = d eta_re/dt, d2 eta_c/dt2 = 0), the
    attitude starts on the filter output with matching rates (eta1 = eta_c,
    Omega = Phi^-1 d eta_c/dt, so e_eta1 = e_eta2 = 0 and tau(0) = 0), psi_a(0) = psi_a0, and
    the rotors at the split of u_cmd(0) with tau = 0. As omega_n grows this tends to the
    ideal_attitude model's state at t = 0.
    """
    U0 = U_of(0.0)
    s0 = jnp.zeros((), U0.dtype)
    eta_re, deta_re = jax.jvp(lambda s: commands(U_of(s), params)[0], (s0,), (jnp.ones_like(s0),))
    u_cmd = commands(U0, params)[1]
    eta0 = eta_re - (2.0 * params.cmd_zeta / params.cmd_omega) * deta_re
    omega0 = body_rates(eta0, deta_re)
    w0 = rotor_command(u_cmd, jnp.zeros(3, U0.dtype), params)
    return FullState(eta0, omega0, jnp.asarray(params.psi_a0, U0.dtype), eta0, deta_re, _safe_sqrt(w0))


def realise(U, xs: FullState, params, *, eta_meas=None, omega_meas=None, basis=None):
    """One evaluation: (Actuation, d FullState/dt). eta_meas / omega_meas: what the attitude
    controller reads (default: the true eta1, Omega)."""
    basis = attitude_basis() if basis is None else basis
    eta_m = xs.eta if eta_meas is None else eta_meas
    om_m = xs.omega if omega_meas is None else omega_meas
    eta_re, u_cmd = commands(U, params)
    wn, zeta = params.cmd_omega, params.cmd_zeta
    cmd_acc = wn * wn * (eta_re - xs.cmd) - 2.0 * zeta * wn * xs.cmd_rate  # command filter
    tau_cmd, dpsi_a, S_a = attitude_control(eta_m, om_m, xs.psi_a, (xs.cmd, xs.cmd_rate, cmd_acc), params, basis)
    w_cmd = rotor_command(u_cmd, tau_cmd, params)  # (2.4) inverted, with limits
    lag = params.motor_tau > 0
    inv_tau = jnp.where(lag, 1.0 / jnp.where(lag, params.motor_tau, 1.0), 0.0)
    drotor = (_safe_sqrt(w_cmd) - xs.rotor) * inv_tau  # first-order motor lag (0 when off)
    w = jnp.where(lag, xs.rotor * xs.rotor, w_cmd)
    u_p, tau = mix(w, params)  # (2.4) realised
    I = params.inertia
    om = xs.omega
    domega = (tau - _cross(om, I * om)) / I  # (5.1)
    deta = euler_rates(xs.eta, om)  # (5.2)
    a_in = plant.body_z(xs.eta) * u_p / params.m  # R(eta1) e3 u_p / m into (2.3)
    rate = FullState(deta, domega, dpsi_a, xs.cmd_rate, cmd_acc, drotor)
    return Actuation(a_in, u_p, tau, w, S_a), rate


# the Params fields only the full model reads (ranges: quavjax.params.RANGES)
FIELDS = ("inertia", "rotor_b", "rotor_d", "arm", "omega_max", "motor_tau", "kappa3", "kappa4", "gamma_a",
          "beta_a", "psi_a0", "cmd_omega", "cmd_zeta")


def check(params, dt: float) -> None:
    """Boundary checks on concrete params for the full model (ValueError naming the field, the
    value and the range of quavjax.params.RANGES); skipped for traced leaves (simulate under
    jit / vmap / grad). A batch (leading sample axis) is checked sample by sample."""
    from .params import check_params

    check_params(params, batched=np.ndim(params.kappa1) > 0, model="full", dt=dt, fields=FIELDS)
