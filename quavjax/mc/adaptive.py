"""Adaptive-step integration of a batch with diffrax (optional extra: pip install 'quavjax[adaptive]').

The fast path of quavjax is fixed-step RK4 (``simulate_batch``, dt from
``quavjax.mc.accuracy.choose_dt``). This module keeps adaptive solves available:

- shared_step=False: ``vmap`` of one diffrax solve per sample (each sample its own steps; under
  vmap every lane runs until the slowest finishes, so a batch costs about its worst sample);
- shared_step=True: the whole batch as one ODE with one step size, controlled by the max over
  samples of the scaled error (so the stiffest sample sets the step, as for fixed-step RK4).

Both use the closed-loop vector field of ``quavjax.sim`` (the one place of the equations).
diffrax is imported lazily: importing this module does not need it.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import controller, plant, sim
from ..params import Params



SOLVERS = ("tsit5", "dopri5", "dopri8", "bosh3")


class AdaptiveSolution(NamedTuple):
    ts: np.ndarray  # (T,) save times
    p: np.ndarray  # (N, T, 3)
    v: np.ndarray  # (N, T, 3)
    adapt: np.ndarray  # (N, T) psi_hat, or (N, T, P, 3) W_hat
    n_steps: np.ndarray  # (N,) accepted + rejected steps (the shared count when shared_step)
    ok: np.ndarray  # (N,) bool: the solve reached t_final


def _diffrax():
    try:
        import diffrax
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "adaptive integration needs diffrax: pip install 'quavjax[adaptive]' (or pip install diffrax)"
        ) from e
    return diffrax


def _solver(diffrax, name):
    return {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8, "bosh3": diffrax.Bosh3}[name]()


def _max_norm(x):
    return functools.reduce(jnp.maximum, [jnp.max(jnp.abs(a)) for a in jax.tree.leaves(x)])


@functools.partial(jax.jit, static_argnames=("model", "law", "solver", "shared_step", "max_steps"))
def _solve(params, setup, ts, rtol, atol, dt0, *, model, law, solver, shared_step, max_steps):
    diffrax = _diffrax()
    t1 = ts[-1]

    from jax.flatten_util import ravel_pytree

    # diffrax gets flat (D,) states per sample (the State pytree's empty `inner` is no array)
    p_first = jax.tree.map(lambda a: a[0], params)
    _, unravel = ravel_pytree(sim.initial_state(p_first, setup.basis, law, model=model, setup=setup))

    def rhs_one(p, t, y):
        return ravel_pytree(sim.vector_field(p, setup, model=model, law=law)(t, unravel(y)))[0]

    y0 = jax.vmap(lambda p: ravel_pytree(sim.initial_state(p, setup.basis, law, model=model, setup=setup))[0])(params)
    unravel_ts = jax.vmap(jax.vmap(unravel))  # (N, T, D) -> State of (N, T, ...)
    if shared_step:
        term = diffrax.ODETerm(lambda t, y, args: jax.vmap(rhs_one, in_axes=(0, None, 0))(params, t, y))
        ctrl = diffrax.PIDController(rtol=rtol, atol=atol, norm=_max_norm)
        sol = diffrax.diffeqsolve(
            term, _solver(diffrax, solver), 0.0, t1, dt0, y0, saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=ctrl, max_steps=max_steps, throw=False,
        )
        ys = unravel_ts(jnp.swapaxes(sol.ys, 0, 1))  # (T, N, D) -> (N, T, D)
        n = jnp.broadcast_to(sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"], params.kappa1.shape)
        ok = jnp.broadcast_to(sol.result == diffrax.RESULTS.successful, params.kappa1.shape)
        return ys, n, ok

    def one(p, y0i):
        term = diffrax.ODETerm(lambda t, y, args: rhs_one(p, t, y))
        sol = diffrax.diffeqsolve(
            term, _solver(diffrax, solver), 0.0, t1, dt0, y0i, saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, norm=_max_norm),
            max_steps=max_steps, throw=False,
        )
        return sol.ys, sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"], sol.result == diffrax.RESULTS.successful

    ys, n, ok = jax.vmap(one)(params, y0)
    return unravel_ts(ys), n, ok


def solve_adaptive(
    params_batch: Params,
    *,
    t_final: float = 20.0,
    rtol: float = 1e-6,
    atol: Optional[float] = None,
    ts=None,
    n_save: int = 201,
    solver: str = "tsit5",
    shared_step: bool = False,
    model: str = "intermediary",
    law: str = "scalar",
    reference=None,
    basis=None,
    dt0: float = 1e-3,
    max_steps: int = 100_000,
) -> AdaptiveSolution:
    """Adaptive-step solve of every sample of a Params batch (leading axis N) with diffrax.

    ts: save times (default: n_save evenly spaced over [0, t_final]). atol defaults to rtol.
    The error norm is the max over state components (and over samples when shared_step).
    The state is saved, not the derived signals (use ``quavjax.simulate`` for one sample's).
    """
    diffrax = _diffrax()  # fail early and clearly when missing
    del diffrax
    for name, val in (("t_final", t_final), ("rtol", rtol), ("dt0", dt0)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {val!r}")
    atol = rtol if atol is None else atol
    if not (isinstance(atol, (int, float)) and math.isfinite(atol) and atol > 0):
        raise ValueError(f"atol must be a finite number > 0, got {atol!r}")
    sim.check_choice("solver", solver, SOLVERS)
    sim.check_choice("model", model, plant.MODELS)
    sim.check_choice("law", law, controller.LAWS)
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    dtype = jnp.result_type(float)
    if ts is None:
        if not (isinstance(n_save, int) and n_save >= 2):
            raise ValueError(f"n_save must be an int >= 2, got {n_save!r}")
        ts = np.linspace(0.0, t_final, n_save)
    ts = np.asarray(ts, dtype=np.float64)
    if ts.ndim != 1 or ts.size < 1 or np.any(np.diff(ts) < 0) or ts[0] < 0 or abs(ts[-1] - t_final) > 1e-12 * max(1, t_final):
        raise ValueError("ts must be a non-decreasing 1-D array in [0, t_final] ending at t_final")
    params = params_batch.as_arrays(dtype)
    if np.ndim(params.kappa1) != 1:
        raise ValueError(f"params_batch must have a leading sample axis; kappa1 has shape {np.shape(params.kappa1)}")
    setup = sim.make_setup(reference, basis)
    ys, n, ok = _solve(
        params, setup, jnp.asarray(ts, dtype), jnp.asarray(rtol, dtype), jnp.asarray(atol, dtype),
        jnp.asarray(dt0, dtype), model=model, law=law, solver=solver, shared_step=bool(shared_step),
        max_steps=max_steps,
    )
    return AdaptiveSolution(ts, np.asarray(ys.p), np.asarray(ys.v), np.asarray(ys.adapt), np.asarray(n), np.asarray(ok))
