"""The closed loop's equations: state, vector field, derived signals, and the argument checks of
``simulate`` (the loop itself is integrated in quavjax.kernel).

Static (compile-time): dt, step count, model, law, basis size.
Traced: every leaf of Params, the reference's numbers, the basis centres and width, psi_star.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from . import basis as rbf
from . import controller, full, plant, theory
from . import disturbance as dist_mod
from .integrate import stored
from .params import Params, check_params
from .reference import make_reference


class State(NamedTuple):
    """Closed-loop state: 7 numbers for the scalar law (3 + 3 + 1), 6 + 3P for the matrix law."""

    p: jnp.ndarray  # (3,)
    v: jnp.ndarray  # (3,)
    adapt: jnp.ndarray  # () psi_hat, or (P, 3) W_hat
    inner: Any = ()  # () or Inner: extra states of the `full` model and the sensor delay


class Inner(NamedTuple):
    """State.inner when the model or the sensing needs extra states (else State.inner = ())."""

    plant: Any = ()  # full.FullState for the `full` model
    sensor: Any = ()  # disturbance.Sensor when a measurement delay is compiled in


class Signals(NamedTuple):
    """Everything derived from one state at one time."""

    e1: jnp.ndarray  # (3,)
    e2: jnp.ndarray  # (3,)
    chi: jnp.ndarray  # (6,)
    U: jnp.ndarray  # (3,) requested intermediary control (3.14)
    accel_in: jnp.ndarray  # (3,) realised R e3 u_p / m
    thrust: jnp.ndarray  # () u_p
    attitude: jnp.ndarray  # (3,) [phi, theta, psi]
    S: jnp.ndarray  # () ||varpi||^2
    nn_term: jnp.ndarray  # () gamma psi_hat S (scalar law) or ||W^T varpi|| (matrix law)
    adapt_norm: jnp.ndarray  # () psi_hat or ||W_hat||_F
    L2: jnp.ndarray  # () Lyapunov function (3.22)


class Setup(NamedTuple):
    """The traced arguments of one closed loop besides Params."""

    reference: Any
    basis: rbf.Basis
    psi_star: jnp.ndarray  # () psi* used in L2 (0 = the Psi = 0 choice)
    disturbance: Any = None  # None (off) or a static disturbance.Spec (no leaves)


PLANTS = {pl.name: pl for pl in (plant.Intermediary(), plant.IdealAttitude(), full.Full())}  # name -> plant
assert tuple(PLANTS) == plant.MODELS


def plant_of(model):
    """The plant object of a name in plant.MODELS (or the object itself)."""
    if isinstance(model, tuple(type(pl) for pl in PLANTS.values())):
        return model
    check_choice("model", model, plant.MODELS)
    return PLANTS[model]


def initial_state(params: Params, basis: rbf.Basis, law, *, model="intermediary", setup=None) -> State:
    """y(0). The full model (needs `setup` for U(0)) and a sensor delay add State.inner."""
    pl, lw = plant_of(model), controller.law_of(law)
    y = State(params.p0, params.v0, lw.init_state(params, basis))
    dist = None if setup is None else setup.disturbance
    delay = dist is not None and dist.delay
    if not pl.attitude_states and not delay:
        return y
    plant_x = ()
    if pl.attitude_states:
        if setup is None:
            raise ValueError(f"initial_state: model {pl.name!r} needs setup (U(0) sets its initial attitude)")
        t0 = jnp.zeros((), jnp.result_type(params.m))
        ideal = setup._replace(disturbance=None)
        dy = signals_and_rate(t0, y, params, ideal, model="ideal_attitude", law=lw)[1]

        def U_of(s):  # U along the ideal_attitude flow from y(0), to first order in s
            ys = jax.tree.map(lambda a, d: a + s * d, y, dy)
            err = controller.errors(ys.p, ys.v, setup.reference(t0 + s), params)
            return lw.control(params, basis, err, ys.adapt)[0]

        plant_x = pl.initial(U_of, params)
    return y._replace(inner=Inner(plant_x, dist_mod.init_sensor(params) if delay else ()))


def signals_and_rate(t, y: State, params: Params, setup: Setup, *, model, law, stage=None):
    """(Signals, dy/dt) at time t: one place for the closed-loop equations. model, law: a plant
    and a law (objects, or their names). stage: the disturbance at t when the caller has it
    (disturbance.Stage: the Monte Carlo loop), else None."""
    pl, lw = plant_of(model), controller.law_of(law)
    ref_t = setup.reference(t)
    err = controller.errors(y.p, y.v, ref_t, params)  # true errors: e1, e2, L2 are reported from these
    dist, inner = setup.disturbance, y.inner
    plant_x, sensor = (inner.plant, inner.sensor) if isinstance(inner, Inner) else ((), ())
    err_c, att_noise, dsensor = err, None, sensor  # err_c: what the controller reads
    if dist is not None:
        p_m, v_m, att_noise, dsensor = dist_mod.measure(t, y.p, y.v, sensor, params, dist,
                                                        attitude=pl.attitude_states, stage=stage)
        err_c = controller.errors(p_m, v_m, ref_t, params)
    U, dadapt, S, nn = lw.control(params, setup.basis, err_c, y.adapt)
    # the full model's angles written to memory once per evaluation (integrate.stored; other plants ignore it)
    a_in, up, att, dplant = pl.realise(U, plant_x, params, att_noise, store=functools.partial(stored, t))
    dv = plant.accel(y.v, a_in, params)
    if dist is not None and dist.n_gust:
        dv = dv + dist_mod.gust(t, params, dist, stage)  # gusts on top of the constant wind
    L2 = theory.lyapunov(err.e1, err.e2, lw.adapt_error_sq(y.adapt, setup.psi_star, params))
    sig = Signals(err.e1, err.e2, err_c.chi, U, a_in, up, att, S, nn, lw.size(y.adapt), L2)
    dinner = Inner(dplant, dsensor) if isinstance(inner, Inner) else jax.tree.map(jnp.zeros_like, inner)
    return sig, State(y.v, dv, dadapt, dinner)


def vector_field(params: Params, setup: Setup, *, model: str, law: str):
    """f(t, y) of the closed loop, for the integrators."""

    def f(t, y):
        return signals_and_rate(t, y, params, setup, model=model, law=law)[1]

    return f


def steps_for(t_final: float, dt: float) -> int:
    """The step count for a horizon; t_final must be a whole number of steps (to 1e-9)."""
    if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    if isinstance(t_final, bool) or not (isinstance(t_final, (int, float)) and math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be a finite number > 0, got {t_final!r}")
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final={t_final} is not a whole number of steps of dt={dt}")
    return int(n)


def did_you_mean(word, options) -> str:
    """' (did you mean X?)' for the closest of options to a misspelled word, else ''."""
    import difflib

    opts = [str(o) for o in options]
    close = difflib.get_close_matches(str(word), opts, n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_choice(name, value, allowed):
    try:
        ok = value in allowed
    except TypeError:  # an unhashable value
        ok = False
    if not ok:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}{did_you_mean(value, allowed)}")


def check_integrator_options(integrator: str = "rk4", *, compensated=False, noise=False, tol=None,
                             names: Optional[dict] = None) -> None:
    """The combinations of integrator options that cannot work together (ValueError), shared by
    simulate_batch and the command line. names: how the message calls each option (the command
    line's keys; default: the API's argument names)."""
    nm = {"integrator": "integrator", "compensated": "compensated", "tol": "tol", "noise": "sensor noise",
          **(names or {})}
    from .options import SOLVERS

    check_choice(nm["integrator"], integrator, tuple(SOLVERS))
    if integrator == "dopri5" and compensated:
        raise ValueError(f"{nm['compensated']}=True is for {nm['integrator']}='rk4' (Kahan-summed fixed steps); "
                         "dopri5 controls its error: drop it, or use rk4")
    if integrator == "dopri5" and tol is not None:
        raise ValueError(f"{nm['tol']} (choose the RK4 step) does not apply to {nm['integrator']}=dopri5: "
                         "set its rtol instead")
    if integrator == "dopri5" and noise:
        raise ValueError(f"{nm['integrator']}='dopri5' does not support sensor noise (a piecewise-constant random "
                         f"input; {nm['noise']}); use {nm['integrator']}='rk4', or switch the noise fields off")


def make_setup(reference=None, basis=None, psi_star=0.0, disturbance=None) -> Setup:
    """disturbance: None (off), or a disturbance.Spec / True / dict (see disturbance.make_spec)."""
    ref = make_reference(reference)
    basis = rbf.paper_basis() if basis is None else basis
    spec = dist_mod.make_spec(disturbance, None)
    return Setup(ref, basis, jnp.asarray(psi_star, dtype=jnp.result_type(float)), spec)


def check_simulate(params, *, t_final=20.0, dt=1e-3, save_every=10, model="intermediary", law="scalar",
                   reference=None, basis=None, psi_star=0.0, disturbance="auto"):
    """Every argument check of ``simulate``, nothing run: (n_steps, Setup), or ValueError naming
    the argument (or ``params.<field>``), the value and the allowed range."""
    check_choice("model", model, plant.MODELS)
    check_choice("law", law, controller.LAWS)
    n_steps = steps_for(t_final, dt)
    if isinstance(save_every, bool) or not (isinstance(save_every, int) and save_every >= 1
                                             and n_steps % save_every == 0):
        raise ValueError(f"save_every must be an int >= 1 dividing the step count {n_steps}, got {save_every!r}")
    # one parameter set, every concrete value in its range (quavjax.params.RANGES; traced leaves:
    # shapes only); the full model's and the disturbances' fields included
    check_params(params, where="params", model=model, dt=float(dt))
    spec = dist_mod.make_spec(disturbance, params, float(dt))
    return n_steps, make_setup(reference, basis, psi_star, spec)
