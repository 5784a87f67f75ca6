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


def attitude_from_U(U: jnp.ndarray, yaw) -> jnp.ndarray:
    """[phi, theta, psi] realising U with yaw psi   (4.1) = (5.3)

    phi = arcsin((Ux s_psi - Uy c_psi) / ||U||), theta = arctan((Ux c_psi + Uy s_psi) / Uz).
    With arctan (not arctan2) the body z-axis always points up: R e3 u_p / m = U only if Uz > 0.
    """
    sp, cp = jnp.sin(yaw), jnp.cos(yaw)
    n = _safe_norm(U)
    phi = jnp.arcsin(jnp.clip((U[0] * sp - U[1] * cp) / n, -1.0, 1.0))
    uz = jnp.where(jnp.abs(U[2]) < _TINY, _TINY, U[2])
    theta = jnp.arctan((U[0] * cp + U[1] * sp) / uz)
    return jnp.stack([phi, theta, yaw + 0.0 * phi])


@dataclasses.dataclass(frozen=True)
class Intermediary:
    """The paper's point mass: the plant receives U itself   (3.1)-(3.2), what the proof covers."""

    name: ClassVar[str] = "intermediary"
    attitude_states: ClassVar[bool] = False

    def realise(self, U, plant_x, params, att_noise=None):
        """(accel (3,), thrust (), attitude (3,), d plant_x/dt) for a requested U."""
        return U, thrust(U, params.m), attitude_from_U(U, params.yaw), plant_x


@dataclasses.dataclass(frozen=True)
class IdealAttitude:
    """Attitude from (4.1), thrust u_p = m ||U|| (3.3), optional thrust and tilt limits; the force
    R(Theta) e3 u_p is realised at once (no attitude dynamics)."""

    name: ClassVar[str] = "ideal_attitude"
    attitude_states: ClassVar[bool] = False

    def realise(self, U, plant_x, params, att_noise=None):
        att, up = shape_command(U, params)
        return body_z(att) * up / params.m, up, att, plant_x


def shape_command(U, params):
    """(attitude (3,), thrust ()): (4.1) = (5.3) and u_p = m ||U|| (3.3) realising U, with the
    ideal_attitude model's optional shaping (floor uz_min on U_z, limits tilt_max, thrust_max);
    the full model's attitude and thrust commands too (full.realise, full.init_state)."""
    U = U.at[2].set(jnp.maximum(U[2], params.uz_min))  # optional floor on the vertical demand
    att = attitude_from_U(U, params.yaw)
    up = thrust(U, params.m)
    up = jnp.minimum(up, params.thrust_max)
    lim = params.tilt_max
    att = jnp.stack([jnp.clip(att[0], -lim, lim), jnp.clip(att[1], -lim, lim), att[2]])
    return att, up


def accel(v: jnp.ndarray, a_in: jnp.ndarray, params) -> jnp.ndarray:
    """dv/dt = -(1/m) K v - g e3 + a_in + wind   (2.3) with a_in = R(Theta) e3 u_p / m"""
    e3 = jnp.array([0.0, 0.0, 1.0], dtype=v.dtype)
    return -(params.K * (1.0 / params.m)) * v - params.g * e3 + a_in + params.wind  # one divide per sample
