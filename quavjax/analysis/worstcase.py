"""Worst-case search: maximise a metric over a box of uncertain parameters.

Three searchers, each at a stated budget counted in closed-loop runs:
  gradient  projected gradient ascent (optax Adam on unit-cube coordinates, then clipped to the
            box) from ``n_starts`` vmapped random starts, ``n_iters`` steps. One forward+backward
            pass of one start is counted as ``grad_cost_runs`` runs. Default 16: the wall time of
            value_and_grad over that of the forward pass, both vmapped and jitted, measured here
            (2 shared, loaded CPU cores, 13-dimensional box, 5 s horizon) at 7.5x to 17x
            (reverse mode through a checkpointed scan re-runs the forward pass, then the adjoint
            scan, which vectorises worse than the forward). ``grad_cost_runs="measured"`` uses the
            ratio timed on the current machine (rounded up; not reproducible across machines). The
            measured ratio is always reported beside the charged one; the final
            iterates cost one more forward run each.
  cem       the cross-entropy method in JAX (Gaussian on the unit cube, elite refit, smoothing),
            used when gradients are unreliable, or on request.
  mc        pure Monte Carlo: uniform samples in the box, at the same total budget.

Unreliable gradients: a (start, iteration) pair is flagged when its value or gradient is
non-finite, when the gradient norm is zero (a saturated run: < zero_tol (1 + |f|)), or when it
explodes (> explode_ratio (1 + |f|), chaos). If more than ``unreliable_frac`` of the pairs are
flagged, ``method="auto"`` falls back to the cross-entropy method at the full budget; the result
says which was used and why. Non-finite gradients never enter the optimiser (they are zeroed).
A run whose metric is non-finite (a diverged closed loop) is counted in ``n_diverged`` and left out
of the "worst value" (whose meaning is the largest finite metric found).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..options import RK4, ClosedLoop, field_names, flat_keywords, loop_and_solver, take_group
from ..mc.progress import make_progress, part_length, progress_enabled
from ..params import Params
from ..kernel import simulate
from ..sim import check_choice
from . import objective as ob

WORST_CASE_METRICS = ("ultimate_e1", "max_L2_over_envelope", "max_thrust", "rms_e1", "max_e1",
                      "effort", "max_tilt", "cost")
METHODS = ("auto", "gradient", "cem")


@dataclasses.dataclass
class SearchRecord:
    """One searcher's history: best-so-far against cumulative runs."""

    method: str
    runs: np.ndarray  # (n_points,) cumulative runs after each point
    best: np.ndarray  # (n_points,) best finite metric so far (NaN before the first finite run)
    worst_value: float
    worst_x: np.ndarray  # (d,) parameter values at the best found
    n_runs: int
    n_diverged: int
    extra: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class WorstCaseResult:
    metric: str
    method_used: str  # "gradient" or "cem"
    reason: str  # why that method
    box: dict  # factor name -> [low, high]
    factor_names: tuple
    budget_runs: int
    grad_cost_runs: float
    measured_grad_cost: float  # timing ratio (value_and_grad / forward), informative only
    worst_value: float
    worst_x: np.ndarray
    worst_params: dict  # Params.to_dict() of the worst case
    at_bound: dict  # factor -> "low" | "high" | "inside"
    nominal_value: float
    searches: dict  # method -> SearchRecord (gradient, cem if run, mc)
    gradient_diagnostics: dict
    trace: dict  # worst case trace (t, e1norm, thrust, L2) via quavjax.simulate
    nominal_trace: dict
    config: dict

    def summary(self) -> dict:
        """JSON-able summary (for summary.json)."""
        return dict(
            metric=self.metric, method_used=self.method_used, reason=self.reason, box=self.box,
            budget_runs=self.budget_runs, grad_cost_runs=self.grad_cost_runs,
            measured_grad_cost=_num(self.measured_grad_cost), worst_value=_num(self.worst_value),
            nominal_value=_num(self.nominal_value),
            worst_x={n: float(v) for n, v in zip(self.factor_names, self.worst_x)}, at_bound=self.at_bound,
            searches={k: dict(runs=r.n_runs, worst_value=_num(r.worst_value), n_diverged=r.n_diverged,
                              worst_x=[float(v) for v in r.worst_x]) for k, r in self.searches.items()},
            gradient_diagnostics={k: _num(v) if isinstance(v, float) else v for k, v in self.gradient_diagnostics.items()},
            config=self.config,
        )

    def table(self) -> dict:
        """Plain table: one row per searcher."""
        rows = []
        for name, rec in self.searches.items():
            rows.append(dict(method=name, runs=rec.n_runs, worst_value=rec.worst_value,
                             n_diverged=rec.n_diverged,
                             **{f: float(v) for f, v in zip(self.factor_names, rec.worst_x)}))
        return {"columns": ["method", "runs", "worst_value", "n_diverged", *self.factor_names],
                "rows": [[r[c] for c in ["method", "runs", "worst_value", "n_diverged", *self.factor_names]]
                         for r in rows]}


# ---------------------------------------------------------------------------------------------
# jitted kernels (static: layout, cfg, metric and sizes; traced: box bounds, base, ctx, weights)

_value = ob.box_value
_forward_batch = ob.box_values


@functools.partial(jax.jit, static_argnames=("layout", "cfg"))
def _vg_batch(z, lo, hi, base, ctx, weights, metric, *, layout, cfg):
    f = jax.value_and_grad(lambda zi: _value(zi, layout, lo, hi, base, ctx, weights, cfg, metric))
    return jax.vmap(f)(z)


def _ascent_init(z0, lr):
    """The ascent's carry before the first step: z, Adam's state, best value and point per start."""
    n = z0.shape[0]
    return (z0, optax.adam(lr).init(z0), jnp.full((n,), -jnp.inf, z0.dtype), z0)


def _ascent_scan(carry, lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio, metric, layout, cfg, n_iters):
    """n_iters projected Adam steps from every start: (carry, per-iteration (values, grad norms,
    non-finite, zero, exploding flags))."""
    opt = optax.adam(lr)
    vg = jax.vmap(jax.value_and_grad(lambda zi: _value(zi, layout, lo, hi, base, ctx, weights, cfg, metric)))

    def body(carry, _):
        z, state, best_v, best_z = carry
        v, g = vg(z)
        gn = jnp.sqrt(jnp.sum(jnp.where(jnp.isfinite(g), g, 0.0) ** 2, axis=-1))
        g_ok = jnp.all(jnp.isfinite(g), axis=-1)
        v_ok = jnp.isfinite(v)
        nonfinite = ~(g_ok & v_ok)
        scale = 1.0 + jnp.abs(jnp.where(v_ok, v, 0.0))
        zero = (~nonfinite) & (gn < zero_tol * scale)
        explode = (~nonfinite) & (gn > explode_ratio * scale)
        # maximise: optax minimises -f; never feed a non-finite or exploded gradient in
        use = (~nonfinite) & (~explode)
        g_in = jnp.where(use[:, None], -g, 0.0)
        upd, state = opt.update(g_in, state, z)
        better = v_ok & ((v > best_v) | ~jnp.isfinite(best_v))
        best_v = jnp.where(better, v, best_v)
        best_z = jnp.where(better[:, None], z, best_z)
        z = jnp.clip(optax.apply_updates(z, upd), 0.0, 1.0)  # projection onto the box
        return (z, state, best_v, best_z), (v, gn, nonfinite, zero, explode)

    return jax.lax.scan(body, carry, None, length=n_iters)


def _ascent_finish(carry, lo, hi, base, ctx, weights, metric, layout, cfg):
    """The final iterates' values (one more forward run each), folded into the best per start."""
    z, _, best_v, best_z = carry
    v_final = jax.vmap(lambda zi: _value(zi, layout, lo, hi, base, ctx, weights, cfg, metric))(z)
    better = jnp.isfinite(v_final) & ((v_final > best_v) | ~jnp.isfinite(best_v))
    best_v = jnp.where(better, v_final, best_v)
    best_z = jnp.where(better[:, None], z, best_z)
    return z, v_final, best_v, best_z


@functools.partial(jax.jit, static_argnames=("layout", "cfg", "n_iters"))
def _ascent(z0, lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio, metric, *, layout, cfg, n_iters):
    """Projected Adam ascent from every start in one compiled program; returns final z,
    per-iteration values, grad norms, flags and the best point seen per start. (The search runs
    the same steps in parts, ``_ascent_part``, to report progress between them.)"""
    carry, hist = _ascent_scan(_ascent_init(z0, lr), lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio,
                               metric, layout, cfg, n_iters)
    return (*_ascent_finish(carry, lo, hi, base, ctx, weights, metric, layout, cfg), hist)


@functools.partial(jax.jit, static_argnames=("layout", "cfg", "n_iters"))
def _ascent_part(carry, lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio, metric, *, layout, cfg, n_iters):
    return _ascent_scan(carry, lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio, metric, layout, cfg, n_iters)


@functools.partial(jax.jit, static_argnames=("layout", "cfg"))
def _ascent_end(carry, lo, hi, base, ctx, weights, metric, *, layout, cfg):
    return _ascent_finish(carry, lo, hi, base, ctx, weights, metric, layout, cfg)


def _run_ascent(z0, lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio, metric, *, layout, cfg, n_iters, bar):
    """``_ascent`` in parts of equal length, bar fed one part at a time (iterations)."""
    L = part_length(n_iters)
    carry = _ascent_init(z0, lr)
    hists = []
    for j in range(n_iters // L):
        carry, h = _ascent_part(carry, lr, lo, hi, base, ctx, weights, zero_tol, explode_ratio, metric,
                                layout=layout, cfg=cfg, n_iters=L)
        hists.append(h)
        if bar.enabled:
            jax.block_until_ready(carry)
        (bar.warm if j == 0 else bar.update)(L)
    hist = tuple(np.concatenate([np.asarray(h[i]) for h in hists]) for i in range(len(hists[0])))
    return (*_ascent_end(carry, lo, hi, base, ctx, weights, metric, layout=layout, cfg=cfg), hist)


def _cem_init(lo):
    """The method's carry before the first generation: mean, spread, best value and point."""
    d, dt = lo.shape[0], lo.dtype
    return (jnp.full((d,), 0.5, dt), jnp.full((d,), 0.3, dt), jnp.asarray(-jnp.inf, dt), jnp.full((d,), 0.5, dt))


def _cem_scan(carry, keys, lo, hi, base, ctx, weights, smoothing, metric, layout, cfg, n_pop, n_elite):
    """One generation per key: sample N(mu, sigma) clipped to the unit cube, refit to the elites."""
    d = lo.shape[0]
    f = jax.vmap(lambda zi: _value(zi, layout, lo, hi, base, ctx, weights, cfg, metric))

    def body(carry, k):
        mu, sd, best_v, best_z = carry
        z = jnp.clip(mu + sd * jax.random.normal(k, (n_pop, d), mu.dtype), 0.0, 1.0)
        v = f(z)
        score = jnp.where(jnp.isfinite(v), v, -jnp.inf)
        idx = jnp.argsort(-score)[:n_elite]
        elite = z[idx]
        mu = smoothing * elite.mean(0) + (1 - smoothing) * mu
        sd = smoothing * elite.std(0) + (1 - smoothing) * sd + 1e-3
        i = jnp.argmax(score)
        better = jnp.isfinite(score[i]) & (score[i] > best_v)
        best_v = jnp.where(better, score[i], best_v)
        best_z = jnp.where(better, z[i], best_z)
        return (mu, sd, best_v, best_z), (v, best_v)

    return jax.lax.scan(body, carry, keys)


@functools.partial(jax.jit, static_argnames=("layout", "cfg", "n_pop", "n_elite", "n_gen"))
def _cem(key, lo, hi, base, ctx, weights, smoothing, metric, *, layout, cfg, n_pop, n_elite, n_gen):
    """Cross-entropy method on the unit cube in one compiled program (the search runs the same
    generations in parts, ``_cem_part``, to report progress between them)."""
    (_, _, best_v, best_z), (vals, best_hist) = _cem_scan(
        _cem_init(lo), jax.random.split(key, n_gen), lo, hi, base, ctx, weights, smoothing, metric, layout, cfg,
        n_pop, n_elite)
    return best_v, best_z, vals, best_hist


@functools.partial(jax.jit, static_argnames=("layout", "cfg", "n_pop", "n_elite"))
def _cem_part(carry, keys, lo, hi, base, ctx, weights, smoothing, metric, *, layout, cfg, n_pop, n_elite):
    return _cem_scan(carry, keys, lo, hi, base, ctx, weights, smoothing, metric, layout, cfg, n_pop, n_elite)


def _run_cem(key, lo, hi, base, ctx, weights, smoothing, metric, *, layout, cfg, n_pop, n_elite, n_gen, bar):
    """``_cem`` in parts of equal length, bar fed one part at a time (generations)."""
    L = part_length(n_gen)
    keys = jax.random.split(key, n_gen)
    carry = _cem_init(lo)
    vals, hist = [], []
    for j in range(n_gen // L):
        carry, (v, h) = _cem_part(carry, keys[j * L:(j + 1) * L], lo, hi, base, ctx, weights, smoothing, metric,
                                  layout=layout, cfg=cfg, n_pop=n_pop, n_elite=n_elite)
        vals.append(v)
        hist.append(h)
        if bar.enabled:
            jax.block_until_ready(carry)
        (bar.warm if j == 0 else bar.update)(L)
    _, _, best_v, best_z = carry
    return best_v, best_z, np.concatenate([np.asarray(v) for v in vals]), np.concatenate([np.asarray(h) for h in hist])


def _mc(key, n_runs, chunk, lo, hi, base, ctx, weights, metric, *, layout, cfg, bar=None):
    """Uniform Monte Carlo in the box: values in sample order (n_runs,) and the samples' z
    (bar, if given, fed one chunk at a time: samples)."""
    d = lo.shape[0]
    z_all = jax.random.uniform(key, (n_runs, d), lo.dtype)
    vals = []
    for s in range(0, n_runs, chunk):
        zc = z_all[s:s + chunk]
        pad = chunk - zc.shape[0]
        if pad:
            zc = jnp.concatenate([zc, jnp.full((pad, d), 0.5, zc.dtype)])
        v = _forward_batch(zc, lo, hi, base, ctx, weights, metric, layout=layout, cfg=cfg)
        vals.append(np.asarray(v)[: chunk - pad])
        if bar is not None:
            (bar.warm if s == 0 else bar.update)(chunk - pad)
    return np.concatenate(vals), np.asarray(z_all)


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _best_curve(values_in_order: np.ndarray) -> np.ndarray:
    v = np.where(np.isfinite(values_in_order), values_in_order, -np.inf)
    best = np.maximum.accumulate(v)
    return np.where(np.isfinite(best), best, np.nan)


def _trace_dict(tr) -> dict:
    return dict(t=np.asarray(tr.t), e1norm=np.linalg.norm(np.asarray(tr.e1), axis=-1),
                thrust=np.asarray(tr.thrust), L2=np.asarray(tr.L2), p=np.asarray(tr.p))


def _check_pos_int(name, v, minimum=1):
    if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= minimum):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


def _check_pos(name, v):
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    return float(v)


@dataclasses.dataclass(frozen=True)
class Search:
    """How run_worst_case searches (each field checked when the search starts).

    n_starts, n_iters, method ("auto" | "gradient" | "cem"), lr: the searchers' budget and step.
    grad_cost_runs: what one gradient costs in forward runs (for the equal budget), or "measured".
    zero_tol, explode_ratio, unreliable_frac: when "auto" deems the gradient unreliable (zero,
    exploding, in more than that fraction of the starts) and falls back to CEM.
    cem_pop (default: from the budget), cem_elite_frac, cem_smoothing: the cross-entropy method.
    measure_cost: time value_and_grad against a forward run (informative; needed by "measured").
    """

    n_starts: int = 16
    n_iters: int = 30
    method: str = "auto"
    lr: float = 0.05
    grad_cost_runs: Any = 16.0
    zero_tol: float = 1e-9
    explode_ratio: float = 1e4
    unreliable_frac: float = 0.5
    cem_pop: Optional[int] = None
    cem_elite_frac: float = 0.2
    cem_smoothing: float = 0.7
    measure_cost: bool = True


# the ClosedLoop / RK4 fields run_worst_case takes by name (besides loop= and solver=)
_FLAT = ("model", "law", "reference", "basis", "disturbance", "psi_star", "dt")


@flat_keywords(_FLAT + field_names(Search))
def run_worst_case(
    params: Optional[Params] = None,
    *,
    metric: str = "ultimate_e1",
    box: Optional[dict] = None,
    seed: int = 0,
    search: Optional[Search] = None,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    t_final: float = 5.0,
    sup_eps: float = 0.0,
    weights: Optional[dict] = None,
    mc_chunk: int = 1024,
    progress=None,
    **flat,
) -> WorstCaseResult:
    """Search the box for the parameters that maximise `metric`; compare with Monte Carlo at the
    same budget. box: {field: (low, high)} (vector fields per axis or all axes; see
    objective.make_box); default: K in [0, 1]^3 and m in [0.4, 0.6].
    search: a Search (the searchers' budget and settings; or its fields by name: n_starts=...).
    loop, solver: a quavjax.ClosedLoop and an RK4 (default dt = 0.01; or their fields by name).
    progress: a line on stderr per searcher (gradient: iterations/s, cem: generations/s, mc:
    samples/s, each with its ETA); None (default) when stderr is a terminal, True forced, False
    off (quavjax.mc.progress). The optimisation loops run in parts of equal length between
    which the line is updated; no result depends on it."""
    search = take_group("run_worst_case", Search, search, flat)
    n_starts, n_iters, method, lr = search.n_starts, search.n_iters, search.method, search.lr
    grad_cost_runs, zero_tol, explode_ratio = search.grad_cost_runs, search.zero_tol, search.explode_ratio
    unreliable_frac, measure_cost = search.unreliable_frac, search.measure_cost
    cem_pop, cem_elite_frac, cem_smoothing = search.cem_pop, search.cem_elite_frac, search.cem_smoothing
    loop, solver = loop_and_solver("run_worst_case", flat, loop, solver, dt=1e-2, compensated=False,
                                   takes=_FLAT)
    model, law, reference, basis, psi_star = loop.model, loop.law, loop.reference, loop.basis, loop.psi_star
    dt = solver.dt
    check_choice("metric", metric, WORST_CASE_METRICS)
    check_choice("method", method, METHODS)
    n_starts = _check_pos_int("n_starts", n_starts, 2)
    n_iters = _check_pos_int("n_iters", n_iters, 1)
    _check_pos_int("seed", seed, 0)
    lr = _check_pos("lr", lr)
    if grad_cost_runs != "measured":
        grad_cost_runs = _check_pos("grad_cost_runs", grad_cost_runs)
    elif not measure_cost:
        raise ValueError('grad_cost_runs="measured" needs measure_cost=True')
    if not (0.0 <= unreliable_frac <= 1.0):
        raise ValueError(f"unreliable_frac must be in [0, 1], got {unreliable_frac!r}")
    if not (0.0 < cem_elite_frac < 1.0):
        raise ValueError(f"cem_elite_frac must be in (0, 1), got {cem_elite_frac!r}")
    if not (0.0 < cem_smoothing <= 1.0):
        raise ValueError(f"cem_smoothing must be in (0, 1], got {cem_smoothing!r}")
    mc_chunk = _check_pos_int("mc_chunk", mc_chunk)
    progress_enabled(progress)  # refuse a bad value before any work
    bx = ob.make_box(box if box is not None else {"K": (0.0, 1.0), "m": (0.4, 0.6)})
    cfg, base, dspec, ctx, w = ob.for_loop(loop, solver, t_final, params, sup_eps=sup_eps, weights=weights)
    dtype = jnp.result_type(float)
    lo, hi = jnp.asarray(bx.lo, dtype), jnp.asarray(bx.hi, dtype)
    kw = dict(layout=bx.layout, cfg=cfg)
    mi = jnp.asarray(ob.metric_index(metric), jnp.int32)  # traced: one compile serves every metric
    key = jax.random.PRNGKey(seed)
    k_start, k_mc, k_cem = jax.random.split(key, 3)
    d = bx.dim

    # --- measured cost of a forward+backward in forward runs (timing: informative only)
    measured = float("nan")
    if measure_cost:
        args = (jax.random.uniform(k_start, (n_starts, d), dtype), lo, hi, base, ctx, w, mi)
        jax.block_until_ready(_forward_batch(*args, **kw))
        jax.block_until_ready(_vg_batch(*args, **kw))
        tf, tg = [], []
        for _ in range(5):
            t0 = time.perf_counter(); jax.block_until_ready(_forward_batch(*args, **kw)); tf.append(time.perf_counter() - t0)
            t0 = time.perf_counter(); jax.block_until_ready(_vg_batch(*args, **kw)); tg.append(time.perf_counter() - t0)
        measured = float(np.median(tg) / max(np.median(tf), 1e-12))

    if grad_cost_runs == "measured":
        grad_cost_runs = float(math.ceil(measured))
    budget = int(math.floor(n_starts * (n_iters * grad_cost_runs + 1)))

    # --- gradient ascent
    z0 = jax.random.uniform(k_start, (n_starts, d), dtype)
    with make_progress(progress, n_iters, label="worst_case gradient", unit="iterations") as bar:
        z, v_final, best_v, best_z, (vh, gnh, nf, zr, ex) = _run_ascent(
            z0, jnp.asarray(lr, dtype), lo, hi, base, ctx, w, jnp.asarray(zero_tol, dtype),
            jnp.asarray(explode_ratio, dtype), mi, n_iters=n_iters, bar=bar, **kw)
    vh, gnh, nf, zr, ex = map(np.asarray, (vh, gnh, nf, zr, ex))
    v_final, best_v, best_z = np.asarray(v_final), np.asarray(best_v), np.asarray(best_z)
    order = np.concatenate([vh.reshape(-1), v_final])
    runs_per_iter = n_starts * grad_cost_runs
    g_runs = np.concatenate([np.arange(1, n_iters + 1) * runs_per_iter, [n_iters * runs_per_iter + n_starts]])
    per_point = np.concatenate([np.where(np.isfinite(vh), vh, -np.inf).max(axis=1),
                                [np.where(np.isfinite(v_final), v_final, -np.inf).max()]])
    g_best = _best_curve(per_point)
    fin_best = np.where(np.isfinite(best_v), best_v, -np.inf)
    i_best = int(np.argmax(fin_best))
    g_worst = float(fin_best[i_best]) if np.isfinite(fin_best[i_best]) else float("nan")
    g_x = np.asarray(bx.from_unit(jnp.asarray(best_z[i_best])))
    flagged = nf | zr | ex
    frac = float(flagged.mean())
    diag = dict(pairs=int(flagged.size), nonfinite=int(nf.sum()), zero_gradient=int(zr.sum()),
                exploding=int(ex.sum()), unreliable_fraction=frac, threshold=unreliable_frac,
                zero_tol=zero_tol, explode_ratio=explode_ratio,
                median_grad_norm=float(np.median(gnh[np.isfinite(gnh)])) if np.isfinite(gnh).any() else float("nan"))
    searches = {"gradient": SearchRecord("gradient", g_runs, g_best, g_worst, g_x,
                                         int(round(g_runs[-1])), int((~np.isfinite(order)).sum()),
                                         extra=dict(final_values=v_final.tolist(),
                                                    start_values=vh[0].tolist()))}

    # --- which method
    if method == "cem":
        used, reason = "cem", "requested"
    elif method == "gradient":
        used, reason = "gradient", "requested"
    elif frac > unreliable_frac:
        used = "cem"
        reason = (f"gradients unreliable in {frac:.0%} of (start, iteration) pairs "
                  f"(non-finite {diag['nonfinite']}, zero {diag['zero_gradient']}, exploding {diag['exploding']}) "
                  f"> {unreliable_frac:.0%}: fell back to the cross-entropy method")
    else:
        used = "gradient"
        reason = f"gradients reliable ({frac:.0%} of pairs flagged <= {unreliable_frac:.0%})"

    # --- cross-entropy method at the full budget (when used)
    if used == "cem":
        n_pop = _check_pos_int("cem_pop", cem_pop, 4) if cem_pop is not None else max(8, int(round(runs_per_iter)))
        n_gen = max(1, budget // n_pop)
        n_elite = max(2, int(round(cem_elite_frac * n_pop)))
        with make_progress(progress, n_gen, label="worst_case cem", unit="generations") as bar:
            cb_v, cb_z, cvals, chist = _run_cem(k_cem, lo, hi, base, ctx, w, jnp.asarray(cem_smoothing, dtype), mi,
                                                n_pop=n_pop, n_elite=n_elite, n_gen=n_gen, bar=bar, **kw)
        cvals = np.asarray(cvals)
        c_best = _best_curve(np.where(np.isfinite(cvals), cvals, -np.inf).max(axis=1))
        cb_v = float(cb_v)
        searches["cem"] = SearchRecord("cem", np.arange(1, n_gen + 1) * n_pop, c_best,
                                       cb_v if np.isfinite(cb_v) else float("nan"),
                                       np.asarray(bx.from_unit(jnp.asarray(cb_z))), n_gen * n_pop,
                                       int((~np.isfinite(cvals)).sum()),
                                       extra=dict(population=n_pop, elites=n_elite, generations=n_gen))

    # --- pure Monte Carlo at the same budget
    chunk = min(mc_chunk, budget)
    with make_progress(progress, budget, label="worst_case mc", unit="samples") as bar:
        mvals, mz = _mc(k_mc, budget, chunk, lo, hi, base, ctx, w, mi, bar=bar, **kw)
    m_best = _best_curve(mvals)
    fin = np.where(np.isfinite(mvals), mvals, -np.inf)
    j = int(np.argmax(fin))
    searches["mc"] = SearchRecord("mc", np.arange(1, budget + 1), m_best,
                                  float(fin[j]) if np.isfinite(fin[j]) else float("nan"),
                                  np.asarray(bx.from_unit(jnp.asarray(mz[j]))), budget,
                                  int((~np.isfinite(mvals)).sum()))

    rec = searches[used]
    worst_x = rec.worst_x
    worst = bx.to_params(base, jnp.asarray(worst_x, dtype))
    if _inside(bx, base):  # reuse the compiled MC chunk kernel
        zn = jnp.broadcast_to(jnp.asarray(_unit_of(bx, base), dtype), (chunk, d))
        nominal_v = float(_forward_batch(zn, lo, hi, base, ctx, w, mi, **kw)[0])
    else:
        nominal_v = float(ob.metric_value(ob.metrics(base, ctx, cfg), metric, w))
    span = bx.hi - bx.lo
    at_bound = {n: ("low" if (x - l) <= 1e-3 * s else "high" if (h - x) <= 1e-3 * s else "inside")
                for n, x, l, h, s in zip(bx.names, worst_x, bx.lo, bx.hi, span)}
    sim_kw = dict(t_final=t_final, dt=dt, save_every=1, model=model, law=law, reference=reference,
                  basis=basis, psi_star=psi_star, disturbance=dspec)
    trace = _trace_dict(simulate(worst, **sim_kw))
    nominal_trace = _trace_dict(simulate(base, **sim_kw))
    config = dict(metric=metric, n_starts=n_starts, n_iters=n_iters, seed=seed, method=method, lr=lr,
                  t_final=t_final, dt=dt, model=model, law=law, psi_star=psi_star, sup_eps=sup_eps,
                  grad_cost_runs=grad_cost_runs, unreliable_frac=unreliable_frac, disturbance=_dspec_dict(dspec),
                  weights=dict(zip(ob.CostWeights._fields, map(float, w))))
    return WorstCaseResult(
        metric=metric, method_used=used, reason=reason, box=bx.to_dict(), factor_names=bx.names,
        budget_runs=budget, grad_cost_runs=grad_cost_runs, measured_grad_cost=measured,
        worst_value=rec.worst_value, worst_x=worst_x, worst_params=worst.to_dict(), at_bound=at_bound,
        nominal_value=nominal_v, searches=searches, gradient_diagnostics=diag, trace=trace,
        nominal_trace=nominal_trace, config=config,
    )


def _dspec_dict(spec):
    if spec is None:
        return None
    return {k: getattr(spec, k) for k in ("n_gust", "noise", "delay")}


def _unit_of(bx: ob.Box, base: Params) -> np.ndarray:
    vals = []
    for f, a in bx.layout:
        v = np.asarray(getattr(base, f))
        vals.append(float(v if a is None else v[a]))
    return (np.array(vals) - bx.lo) / (bx.hi - bx.lo)


def _inside(bx: ob.Box, base: Params) -> bool:
    z = _unit_of(bx, base)
    return bool(np.all((z >= 0) & (z <= 1)))
