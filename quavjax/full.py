"""The `full` cascaded quadrotor: attitude dynamics, the appendix's adaptive NN attitude
controller, a command filter, rotor mixing with limits and optional motor lag.

docs/equations.md, Appendix (5.1)-(5.8) and rotor mixing (2.4). One evaluation, given the position
controller's request U (3.14):

1. Commands (5.3) = (4.1): eta_re = [phi_re, theta_re, yaw] and u_cmd = m ||U|| (3.3), shaped
   exactly as the ideal_attitude model shapes them (uz_min floor, tilt_max clip, thrust_max):
   one function, ``plant.shape_command``, for both models, so the two stay in step.
2. eta_re's derivatives [choice]: a second-order command filter per angle,
       d2 eta_c/dt2 = omega_n^2 (eta_re - eta_c) - 2 zeta omega_n d eta_c/dt,
   whose states give eta_c, d eta_c/dt and d2 eta_c/dt2 exactly (command-filtered
   backstepping); the attitude loop tracks eta_c. Exact forward-mode differentiation of (5.3)
   (jax.jvp along the closed loop) is used only for the initial state (``init_state``); during
   the run it is NOT implemented: d2 eta_re/dt2 needs d/dt of the realised thrust, which under
   rotor clipping depends on the torque being computed (an algebraic loop).
3. Attitude controller (5.5)-(5.8), as the paper writes it, on Euler angles eta1 read from the
   attitude state (``euler_of``, the triple nearest eta_c: ``euler_near``) and body rates Omega:
       e_eta1 = eta1 - eta_c, alpha_eta = -kappa3 e_eta1 + d eta_c/dt, eta2 = Phi(eta1) Omega,
       e_eta2 = eta2 - alpha_eta, d alpha_eta/dt = -kappa3 (eta2 - d eta_c/dt) + d2 eta_c/dt2,
       tau = -I Phi^-1(eta1) (kappa4 + gamma_a psi_a ||varpi_a||^2) e_eta2          (5.7)
       d psi_a/dt = gamma_a ||varpi_a||^2 ||e_eta2||^2 - beta_a psi_a              (5.8)
   with varpi_a the RBF vector of x_a = [eta1, eta2, d alpha_eta/dt] in R^9 [choice: 16
   centres c_i * ones(9), c_i evenly spaced in [-9, 9], width 1: the paper's position-loop
   layout carried over to R^9; see ``attitude_basis``]. The controller uses the plant's
   inertia (no inertia mismatch). (5.7) is evaluated as
       tau = -I (kappa4 + gamma_a psi_a ||varpi_a||^2) (Omega - Phi^-1(eta1) alpha_eta),
   the same expression (Phi^-1 e_eta2 = Omega - Phi^-1 alpha_eta), without Phi^-1 Phi Omega's
   cancellation of two tan(theta)-sized terms near pitch +-90 deg (Phi^-1 has no singularity).
4. Rotor mixing (2.4) solved for the squared rotor speeds w_i = omega_i^2 within [0, omega_max^2]
   (when it does not fit: thrust kept, roll-pitch then yaw torque scaled down, ``rotor_command``);
   with motor_tau > 0 the rotor speeds follow sqrt(w_i) through a
   first-order lag d omega_i/dt = (sqrt(w_i) - omega_i) / motor_tau.
5. Rigid body (5.1) and the attitude kinematics (``rigid_body``): I dOmega/dt = -Omega x (I Omega)
   + tau, and, instead of (5.2)'s d eta1/dt = Phi(eta1) Omega (singular at pitch +-90 deg), a
   unit quaternion q: dq/dt = 1/2 q (x) (0, Omega), with the rotation read from q / ||q|| and
   the norm held at 1 (``quat_kinematics``; the statement of the renormalisation is there).
   The translational plant (2.3) receives R(q) e3 u_p / m with the realised u_p = b sum_i w_i.
   Validated against an independent Newton-Euler solve (rotation matrix, SciPy DOP853) for
   prescribed rotor speeds, through pitch +-90 deg: tests/test_full_rigid_body.py.

Initial state [choice]: the ideal_attitude model's attitude and attitude rate at t = 0 (the
rate by forward-mode differentiation of (5.3) along the closed loop), shifted by the command
filter's steady ramp lag; see ``init_state``.

Euler angles are outputs only (FullState.eta, Signals.attitude, what the controller reads):
the state stays finite through pitch +-90 deg; there the controller's Phi(eta1) Omega is large
(tan(theta)) but finite, its RBF term vanishes (||varpi_a||^2 -> 0) and the torque, through
Phi^-1, stays bounded. What does not work on the paper's own case, and why (rotor limits,
(4.1) as printed), is measured in quavjax/report/full_case.py and benchmarks/full_paper_case.py.

Default attitude gains [choice]: kappa3 = kappa4 = 100, omega_n = 200 rad/s, zeta = 1: inner
poles 5-8x faster than the paper's kappa1 = 18, kappa2 = 12. Measured (hover step, kappa1 = 3,
kappa2 = 4, float64): the distance to ideal_attitude halves each time the inner loop's speed
doubles (7.0e-3 m at the defaults). Motor lag (same hover step over 10 s, float64): the defaults
hold motor_tau = 5 ms and lose the hover (||e1|| beyond 40 m, finite) from 10 ms on,
kappa3 = kappa4 = 50, omega_n = 100 hold 10 ms and lose it from 20 ms (the Euler-state model
with the per-rotor clip: the same thresholds, non-finite beyond them).

The paper's own case (benchmarks/full_paper_case.py, quavjax/report/full_case.py): with (4.1)
as printed it diverges here as on the ideal_attitude model (U_z(0) < 0 becomes an upward
thrust; ||e1|| grows at 20.5 1/s on both); with U_z floored at 0 it stays finite (pitch at
90 deg) but asks the rotors for up to 41x the angular acceleration they can give and does not
settle on the helix; from 10 cm below the reference's start the full model tracks it as the
ideal_attitude model does (max ||e1|| over t >= 15 s: 0.0543 m, float32 and float64).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import basis as rbf
from . import plant
from . import trig

@dataclasses.dataclass(frozen=True)
class Full:
    """The cascaded quadrotor (module docstring): attitude, command-filter and rotor states."""

    name: ClassVar[str] = "full"
    attitude_states: ClassVar[bool] = True
    # a rate too large to compile Dopri5's six new stages written out: they run as a loop
    loop_stages: ClassVar[bool] = True  # (integrate.dopri5_step)

    def realise(self, U, plant_x, params, att_noise=None, store=plant._as_is):
        """(accel (3,), thrust (), attitude (3,), d FullState/dt); att_noise: the attitude
        sensors' noise [on eta1 (3), on Omega (3)] or None; store: see ``realise``."""
        eta = euler_of(plant_x.q, store)
        eta_m, om_m = eta, None
        if att_noise is not None:
            eta_m, om_m = eta + att_noise[:3], plant_x.omega + att_noise[3:]
        act, dplant = realise(U, plant_x, params, eta_meas=eta_m, omega_meas=om_m, store=store)
        return act.accel_in, act.thrust, eta, dplant

    def initial(self, U_of, params):
        return init_state(U_of, params)

_TINY = 1e-30
_U_MIN = 1e-9  # [m/s^2] ||U(0)|| below which init_state takes (5.3)'s rate as 0 (no thrust direction)
_LOCK_EPS = 4096.0  # |cos(theta)| below _LOCK_EPS * eps(dtype) is read as the lock (theta = +-pi/2)


class FullState(NamedTuple):
    """The full model's extra states (sim.State.inner.plant).

    The attitude is a quaternion q = (w, x, y, z), body to inertial (singularity-free); the
    rotation the dynamics use is that of q_hat = q / ||q|| (normalised on read, see
    ``quat_kinematics``). ``eta`` is its Euler read-out [phi, theta, psi] (ZYX, principal
    branch), computed on access: FullState(...).eta, also on a trace with a leading time axis.
    """

    q: jnp.ndarray  # (4,) attitude quaternion [w, x, y, z], body to inertial
    omega: jnp.ndarray  # (3,) body rates Omega [rad/s]
    psi_a: jnp.ndarray  # () attitude adaptive scalar psi_hat_a (5.8)
    cmd: jnp.ndarray  # (3,) command-filter output eta_c
    cmd_rate: jnp.ndarray  # (3,) d eta_c / dt
    rotor: jnp.ndarray  # (4,) rotor speeds [rad/s] (motor-lag state; frozen when motor_tau = 0)

    @property
    def eta(self):
        """[phi, theta, psi] (..., 3): the ZYX Euler angles of q (principal branch, ``euler_of``)."""
        return euler_of(self.q)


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
    return rbf.diagonal_basis(count, low, high, width, 9)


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


# --- the attitude state: a unit quaternion (singularity-free) ---------------------------------
#
# q = (w, x, y, z) = (q0, qv), body to inertial; R(q) is the rotation of q_hat = q / ||q||:
#     R(q_hat) = (w^2 - |qv|^2) I + 2 qv qv^T + 2 w [qv]x
# Kinematics (textbook, e.g. Diebel 2006, Shuster 1993):  dq/dt = 1/2 q (x) (0, Omega),
# whose exact flow keeps ||q|| = 1. Renormalisation [choice]: every read of the attitude (the
# rotation into (2.3), the Euler read-out for the controller) uses q_hat = q / ||q|| (normalised
# on read, inside the vector field, so the generic RK4 / dopri5 integrators need nothing
# special), and the norm is held at 1 by a constraint-stabilisation term
#     dq/dt = 1/2 q (x) (0, Omega) - lambda_q (||q||^2 - 1) q,     lambda_q = QUAT_GAIN = 10 1/s,
# which is zero on the unit sphere (so it changes no trajectory of the exact flow) and makes the
# radial direction, which no output depends on, decay at 2 lambda_q = 20 1/s instead of being
# neutral (a neutral mode holds the spectral radius of metrics.GrowthRate's propagator at 1;
# the rotor states, frozen when motor_tau = 0, still are such modes). Measured (float64, dt =
# 1 ms): | ||q|| - 1 | <= 6e-11 on the paper's helix from a feasible start, 1.2e-7 through the
# floored paper case's tumbling transient (body rates ~100 rad/s); the tests check 1e-6.

QUAT_GAIN = 10.0  # lambda_q [1/s]: norm stabilisation of the attitude quaternion (see above)
_TWO_PI = 2.0 * np.pi


def _q(q):
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


def quat_normalise(q):
    """q_hat = q / ||q|| over the last axis (..., 4)."""
    w, x, y, z = _q(q)
    n2 = w * w + x * x + y * y + z * z
    return q * (1.0 / jnp.sqrt(jnp.maximum(n2, _TINY)))[..., None]


def quat_from_euler(eta):
    """q of R(eta) = Rz(psi) Ry(theta) Rx(phi) (2.2): q = q_z(psi) (x) q_y(theta) (x) q_x(phi), (..., 4)."""
    h = 0.5 * eta
    cf, sf = jnp.cos(h[..., 0]), jnp.sin(h[..., 0])
    ct, st = jnp.cos(h[..., 1]), jnp.sin(h[..., 1])
    cp, sp = jnp.cos(h[..., 2]), jnp.sin(h[..., 2])
    return jnp.stack([cf * ct * cp + sf * st * sp, sf * ct * cp - cf * st * sp,
                      cf * st * cp + sf * ct * sp, cf * ct * sp - sf * st * cp], axis=-1)


def rotation_of(q):
    """R(q_hat), body to inertial, (..., 3, 3)."""
    w, x, y, z = _q(quat_normalise(q))
    return jnp.stack([
        jnp.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        jnp.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], axis=-1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], axis=-1),
    ], axis=-2)


def body_z_of(q):
    """R(q_hat) e3, the body z-axis in the inertial frame (..., 3)."""
    w, x, y, z = _q(quat_normalise(q))
    return jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), w * w - x * x - y * y + z * z], axis=-1)


def euler_of(q, store=plant._as_is):
    """[phi, theta, psi] (..., 3): the ZYX Euler angles of R(q_hat) = Rz(psi) Ry(theta) Rx(phi),
    principal branch (phi, psi in [-pi, pi], theta in [-pi/2, pi/2]):
        phi = atan2(R32, R33),  theta = atan2(-R31, sqrt(R32^2 + R33^2)),  psi = atan2(R21, R11).
    theta is asin(-R31) (the argument is in [-1, 1] by construction) written with atan2, which
    keeps full precision near +-pi/2 where asin's slope is infinite (float32 would lose ~1e-4
    rad there). At theta = +-pi/2 only phi -/+ psi is defined: within rounding of it (|cos(theta)|
    below 4096 eps) the read gives phi = 0 and psi from R12, R22 (which hold psi -/+ phi there),
    never NaN, also under differentiation. store: applied to (phi, theta, psi) before they are
    stacked (see ``realise``)."""
    w, x, y, z = _q(quat_normalise(q))
    r11 = w * w + x * x - y * y - z * z
    r21 = 2 * (x * y + w * z)
    r31 = 2 * (x * z - w * y)
    r32 = 2 * (y * z + w * x)
    r33 = w * w - x * x - y * y + z * z
    c2 = r32 * r32 + r33 * r33  # cos(theta)^2
    # at |cos(theta)| of rounding size atan2(R32, R33) and atan2(R21, R11) are rounding noise (and
    # phi -/+ psi with them): read the lock there (float64: |cos| < 9e-13, float32: < 5e-4)
    lock = c2 < (_LOCK_EPS * jnp.finfo(c2.dtype).eps) ** 2
    phi = trig.arctan2(jnp.where(lock, 0.0, r32), jnp.where(lock, 1.0, r33))
    theta = trig.arctan2(-r31, jnp.sqrt(jnp.maximum(c2, _TINY)))
    # at the lock, psi from the first row/column pair that stays defined: R12, R22 give psi - phi
    r12 = 2 * (x * y - w * z)
    r22 = w * w - x * x + y * y - z * z
    psi = trig.arctan2(jnp.where(lock, -r12, r21), jnp.where(lock, r22, r11))
    phi, theta, psi = store((phi, theta, psi))
    return jnp.stack([phi, theta, psi], axis=-1)


def euler_near(eta, ref):
    """The Euler triple of the same rotation as eta nearest to ref [choice]: of eta and its twin
    (phi + pi, pi - theta, psi + pi) (the same R), each angle moved by whole turns to within pi of
    ref, the one with the smaller ||. - ref||. This is what the Euler-angle attitude controller
    reads: continuous along any motion that stays near the command, through pitch +-90 deg and
    past yaw +-180 deg (the principal read-out jumps there)."""
    twin = jnp.stack([eta[0] + np.pi, np.pi - eta[1], eta[2] + np.pi])
    a = eta - _TWO_PI * jnp.round((eta - ref) / _TWO_PI)
    b = twin - _TWO_PI * jnp.round((twin - ref) / _TWO_PI)
    da, db = a - ref, b - ref
    use_b = jnp.sum(db * db) < jnp.sum(da * da)
    return jnp.where(use_b, b, a)


def quat_kinematics(q, omega):
    """dq/dt = 1/2 q (x) (0, Omega) - QUAT_GAIN (||q||^2 - 1) q   (see the comment above)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    p, r_, s = omega[0], omega[1], omega[2]
    k = QUAT_GAIN * (w * w + x * x + y * y + z * z - 1.0)
    return jnp.stack([
        -0.5 * (x * p + y * r_ + z * s) - k * w,
        0.5 * (w * p + y * s - z * r_) - k * x,
        0.5 * (w * r_ + z * p - x * s) - k * y,
        0.5 * (w * s + x * r_ - y * p) - k * z,
    ])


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


def _fit(base, d, room, limited):
    """The largest s in [0, 1] with base + s d >= 0 and s d <= room for every rotor (base inside;
    room = omega_max^2 - base where limited). No inf enters, so no NaN tangent either (a reduction's
    jvp multiplies the tangents it does not pick by 0): 'no constraint' is 2.0, clipped to 1."""
    lo = jnp.where(d < 0, base / jnp.where(d < 0, -d, 1.0), 2.0)
    up = (d > 0) & limited
    hi = jnp.where(up, room / jnp.where(up, d, 1.0), 2.0)
    return jnp.clip(jnp.min(jnp.minimum(lo, hi)), 0.0, 1.0)


def rotor_command(u, tau, params):
    """(2.4) solved for w = omega^2 within [0, omega_max^2] (rotor saturation), (4,).

    Inside the limits this is (2.4)'s exact inverse. Where the inverse needs a negative (rotors
    cannot reverse) or an over-limit squared speed [choice, the usual priority of multirotor
    mixers]: the thrust is kept (clipped to [0, 4 b omega_max^2]), the roll-pitch torque is
    scaled down (direction kept) until every rotor fits, then the yaw torque (the weakest axis:
    d / b = 3.8 cm of lever against l = 22.5 cm) is scaled into what is left. A per-rotor clip
    instead raises the thrust whenever a rotor would go negative: measured on the paper's gains
    and helix from 10 cm below the start of the reference (the yaw channel saturates first),
    thrust peaks of 3.7e3 N against a demand of at most 10.8 N and no tracking with U_z floored
    at 0 (max ||e1|| over t >= 15 s: 33 m), divergence with (4.1) as printed; with this
    allocation the full model tracks that case as the ideal_attitude model does (0.0543 m both
    ways; benchmarks/full_paper_case.py)."""
    finite = jnp.isfinite(params.omega_max)  # double where: no NaN gradient at omega_max = inf
    w_max = jnp.where(finite, jnp.where(finite, params.omega_max, 0.0) ** 2, jnp.inf)
    b, d, bl = params.rotor_b, params.rotor_d, params.rotor_b * params.arm
    base = jnp.clip(u / (4.0 * b), 0.0, w_max) * jnp.ones(4, jnp.result_type(u, tau))  # the thrust, kept
    r, p, y = tau[0] / (2.0 * bl), tau[1] / (2.0 * bl), tau[2] / (4.0 * d)
    d_rp = jnp.stack([-p, r, p, -r])  # unmix's roll-pitch part
    d_y = jnp.stack([y, -y, y, -y])  # and its yaw part
    w_lim = jnp.where(finite, w_max, 0.0)
    w1 = base + _fit(base, d_rp, w_lim - base, finite) * d_rp
    return jnp.clip(w1 + _fit(w1, d_y, w_lim - w1, finite) * d_y, 0.0, w_max)  # the clip: rounding only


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
    gain = params.kappa4 + params.gamma_a * psi_a * S_a
    # (5.7), I diagonal: tau = -I Phi^-1(eta1) gain e_eta2 with Phi^-1 e_eta2 = Omega - Phi^-1(eta1) alpha_eta
    # (Phi^-1 Phi = I): the same law, evaluated without forming Phi^-1 Phi Omega, which near pitch
    # +-90 deg is a difference of two terms of size tan(theta) (catastrophic cancellation)
    tau = -params.inertia * gain * (omega - body_rates(eta, alpha))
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
    eta_re, deta_re = jax.jvp(lambda s: plant.shape_command(U_of(s), params)[0], (s0,), (jnp.ones_like(s0),))
    # U(0) = 0 (a start on the reference: (3.14) has no gravity feed-forward) gives no thrust
    # direction, and (5.3) a level attitude with an undefined rate: start that at rest. A
    # non-finite rate is float32 overflowing in the derivative of (5.3)'s arctan at a floored
    # U_z = 0 (uz_min = 0 with U_z(0) < 0: the paper's case), where theta_re = +-pi/2 is constant
    # (rate 0) as long as U_z stays below the floor
    deta_re = jnp.where((plant.thrust(U0, 1.0) > _U_MIN) & jnp.isfinite(deta_re), deta_re, 0.0)
    u_cmd = plant.shape_command(U0, params)[1]
    eta0 = eta_re - (2.0 * params.cmd_zeta / params.cmd_omega) * deta_re
    omega0 = body_rates(eta0, deta_re)
    w0 = rotor_command(u_cmd, jnp.zeros(3, U0.dtype), params)
    q0 = quat_from_euler(eta0)
    return FullState(q0, omega0, jnp.asarray(params.psi_a0, U0.dtype), eta0, deta_re, _safe_sqrt(w0))


def realise(U, xs: FullState, params, *, eta_meas=None, omega_meas=None, basis=None, store=plant._as_is):
    """One evaluation: (Actuation, d FullState/dt). eta_meas / omega_meas: what the attitude
    controller reads (default: the true Euler angles xs.eta = euler_of(xs.q) and Omega); the
    Euler triple it uses is the one of that attitude nearest the command (``euler_near``).
    store: applied to the Euler read-out's and the attitude command's angles (the closed loop
    passes integrate.stored: on XLA's CPU backend each angle's arctan2 is then computed once per
    evaluation in vectorised code; otherwise it was inlined, as scalar code, into each fusion
    that read it, about six per evaluation). The identity changes no value."""
    basis = attitude_basis() if basis is None else basis
    eta_m = euler_near(euler_of(xs.q, store) if eta_meas is None else eta_meas, xs.cmd)
    om_m = xs.omega if omega_meas is None else omega_meas
    eta_re, u_cmd = plant.shape_command(U, params, store)
    wn, zeta = params.cmd_omega, params.cmd_zeta
    cmd_acc = wn * wn * (eta_re - xs.cmd) - 2.0 * zeta * wn * xs.cmd_rate  # command filter
    tau_cmd, dpsi_a, S_a = attitude_control(eta_m, om_m, xs.psi_a, (xs.cmd, xs.cmd_rate, cmd_acc), params, basis)
    w_cmd = rotor_command(u_cmd, tau_cmd, params)  # (2.4) inverted, with limits
    w, drotor = rotors(w_cmd, xs.rotor, params)
    a_in, u_p, tau, dq, domega = rigid_body(xs.q, xs.omega, w, params)
    rate = FullState(dq, domega, dpsi_a, xs.cmd_rate, cmd_acc, drotor)
    return Actuation(a_in, u_p, tau, w, S_a), rate


def rotors(w_cmd, rotor, params):
    """(w (4,), d rotor/dt (4,)): the realised squared rotor speeds for the commanded ones. With
    motor_tau > 0 the speeds follow sqrt(w_cmd) through d omega_i/dt = (sqrt(w_cmd_i) - omega_i) /
    motor_tau and w = omega^2; with motor_tau = 0, w = w_cmd and the rotor state is frozen."""
    lag = params.motor_tau > 0
    inv_tau = jnp.where(lag, 1.0 / jnp.where(lag, params.motor_tau, 1.0), 0.0)
    drotor = (_safe_sqrt(w_cmd) - rotor) * inv_tau  # first-order motor lag (0 when off)
    return jnp.where(lag, rotor * rotor, w_cmd), drotor


def rigid_body(q, omega, w, params):
    """The rigid body driven by squared rotor speeds w (4,): (a_in (3,), u_p, tau (3,), dq/dt (4,),
    dOmega/dt (3,)) with (2.4) u_p, tau = mix(w), (5.1) I dOmega/dt = -Omega x I Omega + tau, the
    quaternion kinematics and a_in = R(q_hat) e3 u_p / m, the input of (2.3) (plant.accel)."""
    u_p, tau = mix(w, params)  # (2.4) realised
    I = params.inertia
    domega = (tau - _cross(omega, I * omega)) / I  # (5.1)
    dq = quat_kinematics(q, omega)  # the attitude kinematics, singularity-free (replaces (5.2)'s Phi)
    a_in = body_z_of(q) * u_p / params.m  # R(q_hat) e3 u_p / m into (2.3)
    return a_in, u_p, tau, dq, domega


# the Params fields only the full model reads (ranges: quavjax.params.RANGES)
FIELDS = ("inertia", "rotor_b", "rotor_d", "arm", "omega_max", "motor_tau", "kappa3", "kappa4", "gamma_a",
          "beta_a", "psi_a0", "cmd_omega", "cmd_zeta")


def check(params, dt: float) -> None:
    """Boundary checks on concrete params for the full model (ValueError naming the field, the
    value and the range of quavjax.params.RANGES); skipped for traced leaves (simulate under
    jit / vmap / grad). A batch (leading sample axis) is checked sample by sample."""
    from .params import check_params

    check_params(params, batched=np.ndim(params.kappa1) > 0, model="full", dt=dt, fields=FIELDS)
