"""Choosing the RK4 step from a position tolerance, and checking the achieved error afterwards.

A user asks for an accuracy (max position error along the run, in metres), not a dt.

``choose_dt``: step doubling in float64 on a small subsample of the batch that always contains
the stiffest samples (largest kappa1 * kappa2: they set the step of a shared fixed step, in the
first ~0.3 s of transient) and the least damped ones (smallest kappa2: weakly damped errors
last longest), plus random ones. For a candidate n steps, the run with n steps is compared with
the run with 2n steps on every coarse step; RK4 is 4th order, so the coarse run's error is
about 16/15 of that difference. n is then rescaled by (error / target)^(1/4) and the
estimate redone until it passes, with the largest passing step returned. dt is t_final / n
(a whole number of steps, as `quavjax.sim.steps_for` requires).

``check_accuracy``: after (or before) a run, the RK4 solution at a given dt, in the dtype the
batch runs in (float32 roundoff included), against a tight adaptive solve (SciPy DOP853,
rtol = atol = 1e-12, in float64) on a random subsample plus the stiffest samples, compared on
every RK4 step (the finest grid there is, so the peak of the error is not missed).
SciPy is needed only here and only when this function runs; it is imported lazily.
With ``integrator="dopri5"`` the run being checked is the shared-step adaptive solver of
``simulate_batch`` (the subsample solved as one block, states from the dense output on the
metric grid dt); each sample's local error is controlled to the same tolerance alone or in a
larger block (the block's step is the smallest any of its samples needs), so the subsample is
a fair proxy.

Disturbances: gusts and the measurement delay (smooth, deterministic) are in both the run and
the reference when the batch sets them ("auto"), and in choose_dt's step doubling; sensor noise
is switched off for both (a piecewise-constant random input that the reference solver cannot
step across at 1e-12), and check_accuracy's result says so.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..options import RK4, ClosedLoop, Dopri5, FLAT, field_names as option_fields, flat_keywords, from_flat
from .. import controller, kernel, plant, sim
from ..integrate import rk4_step
from ..params import Params, field_names
from ..runner import Runner
from . import grouping



class DtChoice(NamedTuple):
    dt: float  # the chosen step, t_final / n_steps
    n_steps: int
    est_error: float  # step-doubling estimate of the max position error at dt [m] (float64 truncation)
    tol: float
    indices: np.ndarray  # batch indices of the subsample used
    history: list  # [(n_steps, estimate)] of every candidate tried


def _host(params_batch: Params) -> dict:
    return {f: np.asarray(getattr(params_batch, f)) for f in field_names()}


def _n_of(params_batch: Params) -> int:
    k1 = np.asarray(params_batch.kappa1)
    if k1.ndim != 1:
        raise ValueError(f"params_batch must be a batch (leading sample axis); kappa1 has shape {k1.shape}")
    return int(k1.shape[0])


def pick_subsample(params_batch: Params, subsample: int = 16, seed: int = 0) -> np.ndarray:
    """Batch indices: the subsample//4 stiffest (largest kappa1*kappa2), the subsample//4 least
    damped (smallest kappa2), the rest drawn at random (seeded) from the others. Sorted, unique."""
    if not (isinstance(subsample, (int, np.integer)) and subsample >= 1):
        raise ValueError(f"subsample must be an int >= 1, got {subsample!r}")
    n = _n_of(params_batch)
    if n <= subsample:
        return np.arange(n)
    k1 = np.asarray(params_batch.kappa1, dtype=np.float64)
    k2 = np.asarray(params_batch.kappa2, dtype=np.float64)
    q = max(1, subsample // 4)
    chosen = list(np.argsort(-(k1 * k2), kind="stable")[:q])
    for i in np.argsort(k2, kind="stable"):
        if len(chosen) >= 2 * q:
            break
        if i not in chosen:
            chosen.append(i)
    rest = np.setdiff1d(np.arange(n), np.asarray(chosen))
    rng = np.random.default_rng(seed)
    extra = rng.choice(rest, size=min(subsample - len(chosen), rest.size), replace=False)
    return np.sort(np.concatenate([np.asarray(chosen, dtype=np.int64), extra.astype(np.int64)]))


def _take(host: dict, idx, dtype) -> Params:
    return Params(**{f: jnp.asarray(v[idx], dtype=dtype) for f, v in host.items()})


def _positions(sub: Params, *, t_final, dt, save_every, model, law, reference, basis, compensated, disturbance=None):
    """(k, T, 3) positions of the RK4 runs of the subsample, every `save_every` steps.

    One `kernel.simulate` call per sample (its jit cache serves them all): simulate validates its
    arguments on the host, so it is looped over, not vmapped."""
    k = int(np.shape(sub.kappa1)[0])
    out = []
    for i in range(k):
        p = jax.tree.map(lambda a: a[i], sub)
        tr = kernel.simulate(
            p, t_final=t_final, dt=dt, save_every=save_every, model=model, law=law,
            reference=reference, basis=basis, compensated=compensated, disturbance=disturbance,
        )
        out.append(np.asarray(tr.p, dtype=np.float64))
    return np.stack(out)


def _record_position(sig, y):
    return y.p


@functools.partial(jax.jit, static_argnames=("dt", "n_steps", "model", "law", "max_steps"))
def _adaptive_positions_kernel(sub, setup, rtol, atol, *, dt, n_steps, model, law, max_steps):
    blowup = jnp.asarray(np.inf, jnp.result_type(sub.kappa1))
    solve = kernel.block_fn(integrator="dopri5", dt=dt, n_steps=n_steps, model=model, law=law, metrics=(),
                            max_steps=max_steps, every=1, record=_record_position)
    return solve(sub, None, setup, blowup, (rtol, atol))


def _positions_adaptive(sub: Params, *, t_final, dt, model, law, reference, basis, rtol, atol, max_steps,
                        disturbance=None):
    """(k, T, 3) positions on the grid dt of the shared-step dopri5 solve of the subsample (one
    block), as simulate_batch(integrator="dopri5") computes them, and the block's step counts.
    One compiled kernel serves every rtol (an rtol search does not recompile)."""
    setup = sim.make_setup(reference, basis, disturbance=disturbance)
    dtype = jnp.result_type(sub.kappa1)
    out, ps = _adaptive_positions_kernel(sub, setup, jnp.asarray(rtol, dtype), jnp.asarray(atol, dtype), dt=float(dt),
                                         n_steps=sim.steps_for(t_final, dt), model=model, law=law, max_steps=max_steps)
    ps = np.array(ps, np.float64)
    ok = np.asarray(out["status"]) == 0
    ps[~ok] = np.nan  # a sample the solver could not finish counts as an infinite error
    return ps, int(np.asarray(out["n_accepted"])[0]), int(np.asarray(out["n_rejected"])[0])


def _positions_in_blocks(host: dict, blocks, home, idx, *, dtype, **kw):
    """(k, T, 3) positions of the samples idx, each from the shared-step solve of its block
    blocks[home[j]] (grouping.home_blocks: the blocks a group_by="stiffness" run puts them in),
    and the largest accepted / rejected step counts over those blocks. kw: _positions_adaptive's."""
    solved = [_positions_adaptive(_take(host, m, dtype), **kw) for m in blocks]
    ps = np.stack([solved[b][0][int(np.flatnonzero(blocks[b] == s)[0])] for s, b in zip(idx, home)])
    return ps, max(x[1] for x in solved), max(x[2] for x in solved)


def _check_common(tol, t_final, model, law):
    if not (isinstance(t_final, (int, float)) and math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be a finite number > 0, got {t_final!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a finite number > 0 [m], got {tol!r}")
    sim.check_choice("model", model, plant.MODELS)
    sim.check_choice("law", law, controller.LAWS)


@functools.partial(jax.jit, static_argnames=("model", "law"))
def _doubling_kernel(sub: Params, setup, n, t_final, *, model, law):
    """Per sample: max over the coarse steps of ||p_coarse - p_fine||, coarse = n RK4 steps,
    fine = 2n, both from t = 0 (n is traced: one compilation serves every candidate)."""
    dt = t_final / n
    h = 0.5 * dt

    def one(p):
        f = sim.vector_field(p, setup, model=model, law=law)
        y0 = sim.initial_state(p, setup.basis, law, model=model, setup=setup)

        def body(i, c):
            yc, yf, m = c
            ti = i.astype(dt.dtype)
            yc = rk4_step(f, ti * dt, yc, dt)
            yf = rk4_step(f, (2 * ti) * h, yf, h)
            yf = rk4_step(f, (2 * ti + 1) * h, yf, h)
            d = yc.p - yf.p
            return yc, yf, jnp.maximum(m, jnp.sqrt(jnp.sum(d * d)))  # NaN propagates

        return jax.lax.fori_loop(0, n, body, (y0, y0, jnp.zeros((), dt.dtype)))[2]

    return jax.vmap(one)(sub)


def _doubling_error(sub, setup, n, t_final, *, model, law) -> float:
    """Step-doubling estimate of the max position error of n RK4 steps (float64): RK4 is 4th
    order, so the coarse error is 16/15 of the coarse-fine difference."""
    d = np.asarray(_doubling_kernel(sub, setup, jnp.asarray(n, jnp.int32), jnp.float64(t_final), model=model, law=law))
    if not np.all(np.isfinite(d)):
        return math.inf
    return float(np.max(d)) * 16.0 / 15.0


@flat_keywords(option_fields(ClosedLoop))
def choose_dt(
    params_batch: Params,
    tol: float,
    *,
    loop: ClosedLoop = None,
    t_final: float = 20.0,
    subsample: int = 16,
    seed: int = 0,
    safety: float = 0.5,
    max_steps: int = 10_000_000,
    return_info: bool = False,
    **flat,
):
    """The largest RK4 step dt = t_final / n whose estimated max position error along the run
    is <= tol [m], by step doubling on a subsample (see the module docstring).

    loop: the quavjax.ClosedLoop to be run (or its fields by name: model=..., reference=...). Its
    disturbance: "auto" (the batch's gusts and measurement delay are in the estimate; sensor
    noise is left out, as in check_accuracy) or None (the undisturbed loop). max_steps: the
    most RK4 steps a candidate may take.

    The estimate is of the truncation error, computed in float64; in float32 roundoff adds to it
    (check with `check_accuracy`, or run with compensated=True). Returns dt (float), or a
    DtChoice with the estimate and history when return_info=True.
    """
    loop, _, _, _ = from_flat("choose_dt", flat, loop=loop, allowed=option_fields(ClosedLoop))
    model, law, reference, basis, disturbance = loop.model, loop.law, loop.reference, loop.basis, loop.disturbance
    _check_common(tol, t_final, model, law)
    if not (0 < safety <= 1):
        raise ValueError(f"safety must be in (0, 1], got {safety!r}")
    idx = pick_subsample(params_batch, subsample, seed)
    host = _host(params_batch)
    dist, _ = _check_disturbance(params_batch, disturbance, None)
    history = []
    with jax.enable_x64(True):
        sub = _take(host, idx, jnp.float64)
        k1 = np.asarray(host["kappa1"], np.float64)[idx]
        k2 = np.asarray(host["kappa2"], np.float64)[idx]
        # first guess from the fastest linear mode (rates kappa1, kappa2): |lambda dt| ~ 0.5
        lam = float(np.max(np.maximum(k1, k2)))
        n = max(1, math.ceil(t_final * max(lam, 1.0) / 0.5))
        best = None  # (n, est) of the passing candidate with fewest steps
        fail_max = 0  # most steps known to fail
        setup = sim.make_setup(reference, basis, disturbance=dist)
        tried = set()
        for _ in range(16):
            est = _doubling_error(sub, setup, n, t_final, model=model, law=law)
            history.append((n, est))
            tried.add(n)
            if est <= tol:
                best = (n, est) if best is None or n < best[0] else best
            else:
                fail_max = max(fail_max, n)
            if math.isfinite(est) and est > 0:  # RK4: error ~ dt^4; aim at safety * tol
                prop = max(1, math.ceil(n * (est / (safety * tol)) ** 0.25))
            elif est == 0:
                prop = max(1, n // 4)
            else:  # unstable or non-finite at this step: go much finer
                prop = 4 * n
            if best is None:
                prop = max(prop, fail_max + 1, n + 1)
                if prop in tried:
                    prop = 2 * n
            elif not (fail_max < prop < best[0]) or prop in tried:
                break  # no untried candidate with fewer steps than the best passing one
            if prop > max_steps:
                raise ValueError(
                    f"tol={tol} m needs more than max_steps={max_steps} RK4 steps over t_final={t_final} s "
                    f"(last estimate {est:.3g} m at {n} steps)"
                )
            n = prop
        if best is None:
            raise RuntimeError(f"choose_dt found no step meeting tol={tol} m; tried {history}")
    n_best, est_best = best
    dt = t_final / n_best
    if return_info:
        return dt, DtChoice(dt, n_best, est_best, float(tol), idx, history)
    return dt


# --- checking against a tight adaptive solve -------------------------------------------------


def _check_disturbance(params_batch, disturbance, dt):
    """(disturbance Spec or None for the check, whether sensor noise was switched off)."""
    if disturbance is None:
        return None, False
    if not (isinstance(disturbance, str) and disturbance == "auto"):
        raise ValueError(f"disturbance must be 'auto' or None, got {disturbance!r}")
    from .. import disturbance as dist_mod

    spec = dist_mod.spec_for(params_batch, dt)
    if spec is None or not spec.noise:
        return spec, False
    spec = dist_mod.Spec(n_gust=spec.n_gust, noise=False, delay=spec.delay)
    return (spec if (spec.n_gust or spec.delay) else None), True


def _scipy_reference(sub64: Params, t_eval, *, t_final, model, law, reference, basis, rtol, atol, disturbance=None):
    """(k, T, dim) states of a DOP853 solve (float64) of the k samples stacked into one system
    (step control over all of them, so each sample is solved at least as tightly as alone); if
    that fails (a diverging sample), each sample alone, NaN where its own solve fails."""
    try:
        from scipy.integrate import solve_ivp
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "check_accuracy needs SciPy for its reference solve (pip install scipy, or "
            "quavjax[test]); or pass solver='diffrax' with diffrax installed"
        ) from e
    from jax.flatten_util import ravel_pytree

    setup = sim.make_setup(reference, basis, disturbance=disturbance)
    k = int(np.shape(sub64.kappa1)[0])
    # jitted: op by op, the full model's initial states compiled some 130 small programs
    init = jax.jit(jax.vmap(lambda p: sim.initial_state(p, setup.basis, law, model=model, setup=setup)))
    states = jax.tree.map(np.asarray, init(sub64))
    unravel, _ = _state_unravel(setup, law, model, sub64)
    y0 = np.concatenate([np.reshape(x, (k, -1)) for x in jax.tree.leaves(states)], axis=1)  # ravel_pytree's order
    dim = int(y0.shape[1])

    def rhs_one(p, t, y):
        return ravel_pytree(sim.vector_field(p, setup, model=model, law=law)(t, unravel(y)))[0]

    # the k samples as one stacked system: one jitted call per right-hand side for all of them
    rhs = jax.jit(lambda t, y: jax.vmap(rhs_one, in_axes=(0, None, 0))(sub64, t, y.reshape(k, dim)).reshape(-1))

    def solve(f, y_init):
        """DOP853 on the grid, or None where it fails (a diverging sample overflows: that is
        recorded by the caller as a reference that did not stay bounded, not warned about)."""
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            sol = solve_ivp(f, (0.0, t_final), np.asarray(y_init).reshape(-1), method="DOP853", t_eval=t_eval,
                            rtol=rtol, atol=atol)
        return sol.y.T if sol.status == 0 and sol.y.shape[1] == len(t_eval) else None

    ys = solve(lambda t, y: np.asarray(rhs(jnp.float64(t), jnp.asarray(y))), y0)
    if ys is not None:
        return np.transpose(ys.reshape(len(t_eval), k, dim), (1, 0, 2))  # (k, T, dim); State leaves flatten p first
    # one diverging sample stops the stacked solve: solve each alone (NaN states where it fails)
    rhs1 = jax.jit(lambda p, t, y: rhs_one(p, t, y))
    out = np.full((k, len(t_eval), dim), np.nan)
    for i in range(k):
        p_i = jax.tree.map(lambda a: a[i], sub64)
        yi = solve(lambda t, y: np.asarray(rhs1(p_i, jnp.float64(t), jnp.asarray(y))), y0[i])
        if yi is not None:
            out[i] = yi
    return out


def _diffrax_reference(sub64: Params, t_eval, *, t_final, model, law, reference, basis, rtol, atol, disturbance=None):
    try:
        import diffrax
    except ImportError as e:  # pragma: no cover
        raise ImportError("solver='diffrax' needs diffrax (pip install 'quavjax[adaptive]')") from e
    setup = sim.make_setup(reference, basis, disturbance=disturbance)

    from jax.flatten_util import ravel_pytree

    def one(p):
        f = sim.vector_field(p, setup, model=model, law=law)
        y0, unravel = ravel_pytree(sim.initial_state(p, setup.basis, law, model=model, setup=setup))  # flat state for diffrax
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: ravel_pytree(f(t, unravel(y)))[0]), diffrax.Dopri8(),
            0.0, t_final, 1e-4, y0,
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            saveat=diffrax.SaveAt(ts=jnp.asarray(t_eval)), max_steps=1_000_000, throw=False,
        )
        return sol.ys

    return np.asarray(jax.jit(jax.vmap(one))(sub64))  # (k, T, dim) flat states, p first


@functools.partial(jax.jit, static_argnames=("dt", "n_steps", "model", "law", "metrics", "unravel"))
def _metrics_of_states(sub, ys, setup, *, dt, n_steps, model, law, metrics, unravel):
    """The Metrics of each sample fed with the given states (k, T, dim) on the grid k dt."""
    from .metrics import Ctx

    def one(p, ys1):
        ctx = Ctx(p, None, dt, n_steps)
        dtype = ys1.dtype

        def at(k):
            y = unravel(ys1[k])
            return sim.signals_and_rate(k.astype(dtype) * dt, y, p, setup, model=model, law=law)[0], y

        sig0, y0 = at(jnp.zeros((), jnp.int32))
        mc0 = tuple(m.init(sig0, y0, ctx) for m in metrics)

        def body(mc, k):
            sig, y = at(k)
            return tuple(m.update(c, k, k.astype(dtype) * dt, sig, y, ctx) for m, c in zip(metrics, mc)), None

        mc, _ = jax.lax.scan(body, mc0, jnp.arange(n_steps + 1, dtype=jnp.int32))
        out = {}
        for m, c in zip(metrics, mc):
            out.update(m.finalize(c, ctx))
        return out

    return jax.vmap(one)(sub, ys)


def _state_unravel(setup, law, model, batch):
    """(ravel_pytree's flat-vector -> State map of one sample of ``batch``, that State's shapes),
    from the shapes alone (nothing computed: the initial state run op by op compiled ~120 small
    programs on the full model)."""
    from jax.flatten_util import ravel_pytree

    p = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a)[1:], np.asarray(a).dtype), batch)
    shapes = jax.eval_shape(lambda q: sim.initial_state(q, setup.basis, law, model=model, setup=setup), p)
    return ravel_pytree(jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes))[1], shapes


class _Unravel:
    """Hashable flat-vector -> State map (static for jit)."""

    def __init__(self, fn, key):
        self.fn, self.key = fn, key

    def __call__(self, v):
        return self.fn(v)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _Unravel) and other.key == self.key


def _table_check(table, idx, sub64, ref_states, *, dt, n_steps, metrics, blowup, t_final, model, law, reference, basis,
                 disturbance, psi_star=0.0):
    """Table rows idx against the metrics of the tight solution (float64) on the same grid."""
    from .metrics import resolve

    metric_objs = resolve(metrics)
    setup = sim.make_setup(reference, basis, psi_star, disturbance=disturbance)
    unravel, y0 = _state_unravel(setup, law, model, sub64)
    key = (model, law, str(jax.tree.structure(y0)), tuple(np.shape(x) for x in jax.tree.leaves(y0)))
    with np.errstate(invalid="ignore"):
        finite = np.all(np.isfinite(ref_states), axis=(1, 2)) & (np.max(np.abs(ref_states), axis=(1, 2)) <= blowup)
    safe = np.where(np.isfinite(ref_states), ref_states, 0.0)
    vals = _metrics_of_states(sub64, jnp.asarray(safe), setup, dt=dt, n_steps=n_steps, model=model, law=law,
                              metrics=metric_objs, unravel=_Unravel(unravel, key))
    vals = {k: np.asarray(v, np.float64) for k, v in vals.items()}
    status = np.asarray(table["status"])[idx]
    ok = (status == 0) & finite
    per_metric = {}
    for k, v in vals.items():
        if k not in table:
            continue
        t = np.asarray(table[k], np.float64)[idx]
        both_inf = np.isinf(t) & np.isinf(v) & (np.sign(t) == np.sign(v))
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.where(both_inf, 0.0, np.abs(t - v) / np.maximum(np.abs(v), 1e-12))
        rel = np.where(ok, rel, np.nan)
        if np.any(ok):
            j = int(np.nanargmax(np.where(np.isnan(rel), -1.0, rel)))
            per_metric[k] = {"max_rel": float(rel[j]), "index": int(idx[j]), "table": float(t[j]), "reference": float(v[j])}
    worst = max(per_metric.items(), key=lambda kv: kv[1]["max_rel"]) if per_metric else (None, {"max_rel": float("nan")})
    return {
        "n_compared": int(np.sum(ok)),
        "status_disagrees": [int(i) for i, s, f in zip(idx, status, finite) if s != 0 and f],
        "reference_not_finite": [int(i) for i, f in zip(idx, finite) if not f],
        "max_rel": worst[1]["max_rel"],
        "worst_metric": worst[0],
        "per_metric": per_metric,
    }


@dataclasses.dataclass(frozen=True)
class TightSolve:
    """check_accuracy's reference: method "scipy" (DOP853) or "diffrax" (Dopri8), in float64 at
    rtol / atol."""

    method: str = "scipy"
    rtol: float = 1e-12
    atol: float = 1e-12

    def __post_init__(self):
        sim.check_choice("method", self.method, ("scipy", "diffrax"))
        for k in ("rtol", "atol"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"TightSolve.{k} must be a finite number > 0, got {v!r}")


# the flat names check_accuracy takes: the loop's fields and the solver's (as simulate_batch's)
_FLAT = tuple(k for k, part in FLAT.items() if part in ("loop", "solver"))


@flat_keywords(_FLAT)
def check_accuracy(
    params_batch: Params,
    dt: float = None,
    *,
    loop: ClosedLoop = None,
    solver=None,
    t_final: float = 20.0,
    subsample: int = 16,
    seed: int = 0,
    dtype=None,
    tight: TightSolve = None,
    table=None,
    metrics="default",
    blowup: float = 1e6,
    block_size: int = None,
    **flat,
) -> dict:
    """Max position error [m] of the run's integrator along the run, on a subsample, against a
    tight solve.

    loop, solver: the run's quavjax.ClosedLoop and solver, as simulate_batch takes them (or their
    fields by name: model=..., integrator="dopri5", rtol=...; dt may also come second): RK4 at
    dt (compensated as set), or the shared-step Dopri5 at its rtol / atol, sampled on the grid dt.
    It runs in `dtype` (default: JAX's default float, i.e. the dtype a batch would run in); the
    reference is ``tight`` (default TightSolve(): SciPy's DOP853 at 1e-12 in float64). Errors
    are measured at every grid point (every RK4 step). The loop's disturbance: "auto" (the
    batch's gusts and delay; noise off, see the module notes) or None. Returns a
    JSON-able dict: max_pos_error, worst_index (batch index), t_at_max, per-sample maxima,
    indices, settings. Only samples whose reference stays finite and below ``blowup`` are
    compared (``n_compared``); the others (a diverging loop has no position error to speak of)
    are listed in ``not_comparable``, their per-sample maxima NaN; with none comparable,
    max_pos_error is NaN.

    table: the run's own table (``Results.table`` of simulate_batch on this batch): the metrics
    of the checked samples are then recomputed from the tight solution on the same grid and
    compared with the table's values, so the check vouches for the numbers the user gets
    (``table_check``: per metric the largest relative difference, and the samples whose status
    in the table disagrees with a reference that stayed finite and below blowup). ``metrics``:
    the run's metric set, ``blowup`` its divergence threshold (as simulate_batch's arguments).

    Dopri5(group_by="stiffness"): each checked sample is solved in its block of the run (the
    run's block_size, default Runner's), whose members decide its steps; ``steps`` is then the
    largest count over those blocks. Otherwise the subsample is solved as one block.
    """
    if isinstance(solver, str):
        raise ValueError(f"check_accuracy: solver= is the run's solver object (quavjax.RK4 / Dopri5); the reference "
                         f"solve is tight=TightSolve(method={solver!r}, rtol=..., atol=...)")
    if dt is not None:
        flat["dt"] = dt
    loop, solver, _, _ = from_flat("check_accuracy", flat, loop=loop, solver=solver, allowed=_FLAT)
    if {"rtol", "atol"} & set(flat) and not isinstance(solver, Dopri5):  # not ignored, as they would be
        raise ValueError("check_accuracy: rtol / atol are the tolerances of a dopri5 run (integrator=\"dopri5\"); "
                         "the reference solve's are tight=TightSolve(rtol=..., atol=...)")
    tight = TightSolve() if tight is None else tight
    if not isinstance(tight, TightSolve):
        raise ValueError(f"tight must be a quavjax.mc.TightSolve, got {type(tight).__name__}")
    model, law, reference, basis, disturbance = loop.model, loop.law, loop.reference, loop.basis, loop.disturbance
    dt, integrator = solver.dt, solver.name
    compensated = isinstance(solver, RK4) and solver.compensated
    _check_common(None, t_final, model, law)
    n_steps = sim.steps_for(t_final, dt)
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    idx = pick_subsample(params_batch, subsample, seed)
    host = _host(params_batch)
    host_b = host
    if isinstance(solver, Dopri5) and solver.group_by == "stiffness":
        from .engine import _host_batch  # every leaf with the sample axis (engine imports nothing of here)

        host_b = _host_batch(params_batch)[0]
        block_size = Runner().block_size if block_size is None else int(block_size)
    t0 = time.perf_counter()
    dist, noise_off = _check_disturbance(params_batch, disturbance, dt)
    kw = dict(t_final=t_final, model=model, law=law, reference=reference, basis=basis, disturbance=dist)
    steps = None
    with jax.enable_x64(dtype == jnp.float64):
        if isinstance(solver, Dopri5) and solver.group_by == "stiffness":
            # each checked sample solved in its own block of the run (its steps depend on its block mates)
            i_rtol, i_atol = solver.tolerances
            blocks, home = grouping.home_blocks(host_b, idx, sim.make_setup(reference, basis, loop.psi_star, dist),
                                                model=model, law=law, dtype=dtype, block=block_size)
            rk4, n_acc, n_rej = _positions_in_blocks(host_b, blocks, home, idx, dtype=dtype, dt=dt, rtol=i_rtol,
                                                     atol=i_atol, max_steps=solver.max_steps, **kw)
            steps = {"accepted": n_acc, "rejected": n_rej, "blocks": len(blocks),
                     "block_size": int(min(block_size, len(host_b["kappa1"])))}
        elif isinstance(solver, Dopri5):
            i_rtol, i_atol = solver.tolerances
            rk4, n_acc, n_rej = _positions_adaptive(_take(host, idx, dtype), dt=dt, rtol=i_rtol, atol=i_atol,
                                                    max_steps=solver.max_steps, **kw)
            steps = {"accepted": n_acc, "rejected": n_rej}
        else:
            rk4 = _positions(_take(host, idx, dtype), dt=dt, save_every=1, compensated=compensated, **kw)
    t_eval = np.arange(n_steps + 1) * dt
    t_eval[-1] = min(t_eval[-1], t_final)
    with jax.enable_x64(True):
        sub64 = _take(host, idx, jnp.float64)
        ref_fn = _scipy_reference if tight.method == "scipy" else _diffrax_reference
        ref_states = ref_fn(sub64, t_eval, rtol=tight.rtol, atol=tight.atol, **kw)
        table_check = None
        if table is not None:
            table_check = _table_check(table, idx, sub64, ref_states, dt=float(dt), n_steps=n_steps, metrics=metrics,
                                       blowup=blowup, psi_star=loop.psi_star, **kw)
    ref = ref_states[:, :, :3]
    err = np.linalg.norm(rk4 - ref, axis=-1)  # (k, T) Euclidean position error
    # comparable: the reference stayed finite and below blowup (a diverging loop has no error to measure)
    with np.errstate(invalid="ignore"):
        bounded = np.all(np.isfinite(ref_states), axis=(1, 2)) & (np.nanmax(np.abs(ref_states), axis=(1, 2)) <= blowup)
    per = np.where(bounded, np.nanmax(np.where(np.isfinite(err), err, np.inf), axis=1), np.nan)
    w = int(np.nanargmax(per)) if bounded.any() else 0
    kmax = int(np.argmax(np.where(np.isfinite(err[w]), err[w], np.inf)))
    return {
        "max_pos_error": float(per[w]) if bounded.any() else float("nan"),
        "worst_index": int(idx[w]) if bounded.any() else None,
        "t_at_max": float(t_eval[kmax]) if bounded.any() else None,
        "per_sample_max": [float(x) for x in per],
        "n_compared": int(bounded.sum()),
        "not_comparable": [int(i) for i in idx[~bounded]],  # the reference diverged (or its solve failed)
        "indices": [int(i) for i in idx],
        "dt": float(dt),
        "n_steps": int(n_steps),
        "t_final": float(t_final),
        "dtype": str(dtype),
        "compensated": bool(compensated),
        "reference_solver": ("scipy DOP853" if tight.method == "scipy" else "diffrax Dopri8")
        + f" rtol={tight.rtol:g} atol={tight.atol:g} (float64)",
        "integrator": (integrator if integrator == "rk4"
                       else "dopri5 shared step, rtol={:g} atol={:g}".format(*solver.tolerances)),
        "steps": steps,
        "grid": "every RK4 step" if integrator == "rk4" else f"the metric grid dt = {float(dt):g} s (dense output)",
        "disturbance": repr(dist) + (" (sensor noise off for the check)" if noise_off else ""),
        "subsample": "stiffest (max kappa1*kappa2), least damped (min kappa2), random (seed %d)" % seed,
        "table_check": table_check,
        "seconds": round(time.perf_counter() - t0, 3),
    }
