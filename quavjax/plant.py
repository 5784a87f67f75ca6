"""Translational quadrotor plant (2.3) and the attitude that realises an intermediary U (4.1).

Plants (static objects; ``sim.PLANTS`` maps each name in MODELS to one), each with
``realise(U, plant_x, params, att_noise) -> (accel, thrust, attitude, d plant_x/dt)``:
  Intermediary ("intermediary"):    dv/dt = -(1/m) K v - g e3 + U    (3.1)-(3.2), what the proof covers
  IdealAttitude ("ideal_attitude"): attitude from (4.1), thrust u_p = m||U|| (3.3), optional thrust
                    and tilt limits, realised force R(Theta) e3 u_p; differs from U when Uz <= 0.
  quavjax.full.Full ("full"): the cascaded quadrotor with attitude and rotor states.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from . import trig

MODELS = ("intermediary", "ideal_attitude", "full")  # "full": quavjax/full.py (needs attitude states)

_TINY = 1e-30


def rotation(att: jnp.ndarray) -> jnp.ndarray:
    """R(Theta) = Rz(psi) Ry(theta) Rx(phi), body to inertial, (3, 3)   (2.2)"""
    phi, th, psi = att[0], att[1], att[2]
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(th), jnp.sin(th)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    return jnp.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def body_z(att: jnp.ndarray) -> jnp.ndarray:
    """R(Theta) e3, the third column of (2.2), (3,)"""
    phi, th, psi = att[0], att[1], att[2]
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(th), jnp.sin(th)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    return jnp.stack([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct])


def _safe_norm(x):
    # the (3,) sum written out: one fusion under vmap
    return jnp.sqrt(jnp.maximum(x[0] * x[0] + x[1] * x[1] + x[2] * x[2], _TINY))


def thrust(U: jnp.ndarray, m) -> jnp.ndarray:
    """u_p = m ||U||   (3.3)"""
    return m * _safe_norm(U)


def _as_is(tree):
    return tree


def attitude_from_U(U: jnp.ndarray, yaw, store=_as_is) -> jnp.ndarray:
    """[phi, theta, psi] realising U with yaw psi   (4.1) = (5.3)

    phi = arcsin((Ux s_psi - Uy c_psi) / ||U||), theta = arctan((Ux c_psi + Uy s_psi) / Uz).
    With arctan (not arctan2) the body z-axis always points up: R e3 u_p / m = U only if Uz > 0.
    store: applied to (phi, theta) before they are stacked (the closed loop's integrate.stored:
    computed once, in vectorised code, not again in every fusion that reads them).
    """
    sp, cp = jnp.sin(yaw), jnp.cos(yaw)
    n = _safe_norm(U)
    phi = trig.arcsin(jnp.clip((U[0] * sp - U[1] * cp) / n, -1.0, 1.0))
    uz = jnp.where(jnp.abs(U[2]) < _TINY, _TINY, U[2])
    theta = trig.arctan((U[0] * cp + U[1] * sp) / uz)
    phi, theta = store((phi, theta))
    return jnp.stack([phi, theta, yaw + 0.0 * phi])


@dataclasses.dataclass(frozen=True)
class Intermediary:
    """The paper's point mass: the plant receives U itself   (3.1)-(3.2), what the proof covers."""

    name: ClassVar[str] = "intermediary"
    attitude_states: ClassVar[bool] = False
    loop_stages: ClassVar[bool] = False  # Dopri5's stages written out (integrate.dopri5_step)

    def realise(self, U, plant_x, params, att_noise=None, store=_as_is):
        """(accel (3,), thrust (), attitude (3,), d plant_x/dt) for a requested U (store: unused,
        the attitude is a signal only here)."""
        return U, thrust(U, params.m), attitude_from_U(U, params.yaw), plant_x


@dataclasses.dataclass(frozen=True)
class IdealAttitude:
    """Attitude from (4.1), thrust u_p = m ||U|| (3.3), optional thrust and tilt limits; the force
    R(Theta) e3 u_p is realised at once (no attitude dynamics)."""

    name: ClassVar[str] = "ideal_attitude"
    attitude_states: ClassVar[bool] = False
    loop_stages: ClassVar[bool] = False  # Dopri5's stages written out (integrate.dopri5_step)

    def realise(self, U, plant_x, params, att_noise=None, store=_as_is):
        att, up = shape_command(U, params)  # the angles: signals only (unused ones are not computed)
        return commanded_body_z(_floored(U, params), params) * up / params.m, up, att, plant_x


def _floored(U, params):
    return U.at[2].set(jnp.maximum(U[2], params.uz_min))  # optional floor on the vertical demand


def shape_command(U, params, store=_as_is):
    """(attitude (3,), thrust ()): (4.1) = (5.3) and u_p = m ||U|| (3.3) realising U, with the
    ideal_attitude model's optional shaping (floor uz_min on U_z, limits tilt_max, thrust_max);
    the full model's attitude and thrust commands too (full.realise, full.init_state). store: as
    attitude_from_U's."""
    U = _floored(U, params)
    att = attitude_from_U(U, params.yaw, store)
    up = thrust(U, params.m)
    up = jnp.minimum(up, params.thrust_max)
    lim = params.tilt_max
    att = jnp.stack([jnp.clip(att[0], -lim, lim), jnp.clip(att[1], -lim, lim), att[2]])
    return att, up


def commanded_body_z(U, params):
    """R(Theta) e3 (2.2) at the attitude shape_command gives for U (already floored), without
    the angles: (4.1) and the tilt limit in sines and cosines, read off U.

    With a = Ux c_psi + Uy s_psi, b = Ux s_psi - Uy c_psi (U in the heading frame; a^2 + b^2 =
    Ux^2 + Uy^2) and hats for a division by ||U||: sin phi = b^, cos phi = sqrt(a^2 + Uz^2)^ =: h
    (both divided by sqrt(h^2 + b^2), 1 to rounding), cos theta = |Uz^| / h, sin theta =
    sign(Uz) a^ / h. A limit lim < pi/2 that binds replaces
    a pair by (cos lim, +-sin lim): |phi| > lim iff |b^| > sin lim, |theta| > lim iff
    |a| cos lim > |Uz| sin lim. Unlimited, R e3 = (sign(Uz) a c_psi + b s_psi, sign(Uz) a s_psi -
    b c_psi, |Uz|) / ||U||, = U / ||U|| when Uz > 0. Agrees with body_z(shape_command(U)[0]) to
    rounding (tests/test_core.py, benchmarks/attitude_differential.py), with no arctan, arcsin,
    sin or cos per step (XLA's CPU backend called libm's scalar atanf per element for them)."""
    sp, cp = jnp.sin(params.yaw), jnp.cos(params.yaw)
    n = _safe_norm(U)
    uz = jnp.where(jnp.abs(U[2]) < _TINY, _TINY, U[2])  # as attitude_from_U
    a, b, z = (U[0] * cp + U[1] * sp) / n, (U[0] * sp - U[1] * cp) / n, uz / n
    h = jnp.sqrt(a * a + z * z)
    r = jnp.sqrt(h * h + b * b)  # 1 to rounding (below ||U|| = 1e-15: the floor of n)
    sf, cf = b / r, h / r
    level = h == 0  # a = 0 and z^2 below the smallest float: theta = arctan(0) = 0
    sgn = jnp.where(uz > 0, 1.0, -1.0)  # sign(Uz), never 0 (z may underflow)
    ct = jnp.where(level, 1.0, jnp.abs(z) / jnp.where(level, 1.0, h))
    st = jnp.where(level, 0.0, sgn * a / jnp.where(level, 1.0, h))
    lim = params.tilt_max
    limited = lim < jnp.pi / 2  # arcsin and arctan stay within pi/2: a larger limit never binds
    sl, cl = jnp.sin(jnp.where(limited, lim, 0.0)), jnp.cos(jnp.where(limited, lim, 0.0))
    f_out = limited & (jnp.abs(sf) > sl)
    sf, cf = jnp.where(f_out, jnp.sign(sf) * sl, sf), jnp.where(f_out, cl, cf)
    t_out = limited & (jnp.abs(a) * cl > jnp.abs(z) * sl)
    st, ct = jnp.where(t_out, jnp.sign(a) * sgn * sl, st), jnp.where(t_out, cl, ct)
    cfst = cf * st
    return jnp.stack([cfst * cp + sf * sp, cfst * sp - sf * cp, cf * ct])


def accel(v: jnp.ndarray, a_in: jnp.ndarray, params) -> jnp.ndarray:
    """dv/dt = -(1/m) K v - g e3 + a_in + wind   (2.3) with a_in = R(Theta) e3 u_p / m"""
    e3 = jnp.array([0.0, 0.0, 1.0], dtype=v.dtype)
    return -(params.K * (1.0 / params.m)) * v - params.g * e3 + a_in + params.wind  # one divide per sample
