"""A differentiable per-sample cost: one closed loop scanned with streaming metrics in the carry.

The worst-case search, the gain tuning and the sensitivity analysis all score a run with
``metrics(params, ctx, cfg)``: it runs the closed loop through the Monte Carlo table's kernel
(``quavjax.kernel._one_sample``: RK4 of ``quavjax.sim.signals_and_rate``, per-sample status) with
the step wrapped in ``jax.checkpoint`` (reverse mode stores only the per-step carry: memory is
O(n_steps x state), not O(n_steps x RK4 internals)), and accumulates the metrics in the carry
(one Metric, ``_Objective``), so no trajectory is stored. It is differentiable w.r.t. every leaf
of ``Params`` and vmappable over a batch (``batch_metrics``). A sample whose state or signals go
non-finite (the kernel's status) gives NaN metrics and ``finite = False`` in its own row only.
Any model of quavjax.sim (intermediary, ideal_attitude, full) and the disturbance spec in
``Context.setup`` (gusts, noise, delay; see ``resolve_disturbance``) run through the same
function, so the analyses built on it cover them too.

Boxes (``make_box``) name the uncertain entries of Params searched or sampled by the analyses;
``box_values`` evaluates a metric at unit-cube points of a box with the metric chosen by a traced
index (``metric_index``), so one compiled kernel serves every metric.

Metrics (over the samples t_k = k dt, k = 0..n_steps):
Each name means what the Monte Carlo table's column of that name means (quavjax.mc.metrics; tied
by tests/test_objective_metrics.py):
  ultimate_e1           max ||e1|| over the last 25 % of the horizon (from mc.metrics.ultimate_start) [m]
  rms_e1                sqrt(mean ||e1||^2) [m]
  max_e1                max ||e1|| [m]
  max_thrust            max u_p [N] (the realised thrust: clipped by thrust_max in ideal_attitude)
  effort                sqrt(mean ||U||^2), RMS of the requested intermediary control [m/s^2]
  max_tilt              max angle between the realised input acceleration R e3 u_p / m and e3
                        (= U on the intermediary model) [rad] (> pi/2 when it points down)
  max_L2_over_envelope  max L2(t) / envelope(t)   (3.27), with c of (3.26) from psi_star and
                        sup_eps in the context (NaN when a <= 0: no bound exists)
  thrust_excess         mean relu(u_p / thrust_limit - 1)^2 (smooth penalty; 0 if limit = inf)
  tilt_excess           mean relu(tilt - tilt_limit)^2 [rad^2], tilt as in max_tilt
  finite                1.0 if every metric is finite, else 0.0

``cost(metrics, weights)`` combines them into the tuning cost (tracking + effort + penalties).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import controller, plant, theory
from ..kernel import _one_sample
from ..mc.metrics import ultimate_start
from ..mc.status import STATUS_OK
from ..params import Params, paper_params
from ..sim import Setup, check_choice, make_setup, steps_for

METRICS = (
    "ultimate_e1",
    "rms_e1",
    "max_e1",
    "max_thrust",
    "effort",
    "max_tilt",
    "max_L2_over_envelope",
    "thrust_excess",
    "tilt_excess",
)

_TINY = 1e-12


class Metrics(NamedTuple):
    ultimate_e1: jnp.ndarray
    rms_e1: jnp.ndarray
    max_e1: jnp.ndarray
    max_thrust: jnp.ndarray
    effort: jnp.ndarray
    max_tilt: jnp.ndarray
    max_L2_over_envelope: jnp.ndarray
    thrust_excess: jnp.ndarray
    tilt_excess: jnp.ndarray
    finite: jnp.ndarray


class Context(NamedTuple):
    """Traced arguments of the objective besides Params."""

    setup: Setup
    sup_eps: jnp.ndarray  # () sup ||eps|| used in c (3.26)
    thrust_limit: jnp.ndarray  # () [N] for the thrust penalty (inf = none)
    tilt_limit: jnp.ndarray  # () [rad] for the tilt penalty (inf = none)


class CostWeights(NamedTuple):
    """Weights of ``cost``: w_rms * rms_e1 + w_ultimate * ultimate_e1 + w_effort * effort / g
    + w_thrust * thrust_excess + w_tilt * tilt_excess."""

    w_rms: Any = 1.0
    w_ultimate: Any = 1.0
    w_effort: Any = 0.01
    w_thrust: Any = 10.0
    w_tilt: Any = 10.0


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static (compile-time) settings of the objective's closed loop."""

    t_final: float = 5.0
    dt: float = 1e-2
    model: str = "intermediary"
    law: str = "scalar"
    checkpoint: bool = True

    def __post_init__(self):
        steps_for(self.t_final, self.dt)  # validates t_final and dt
        check_choice("model", self.model, plant.MODELS)
        check_choice("law", self.law, controller.LAWS)

    @property
    def n_steps(self) -> int:
        return steps_for(self.t_final, self.dt)


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def make_context(reference=None, basis=None, psi_star=0.0, sup_eps=0.0, thrust_limit=math.inf,
                 tilt_limit=math.inf, disturbance=None) -> Context:
    """disturbance: None (off), or a quavjax.disturbance.Spec / True / dict (see resolve_disturbance)."""
    for name, val in (("sup_eps", sup_eps), ("thrust_limit", thrust_limit), ("tilt_limit", tilt_limit)):
        if not (isinstance(val, (int, float)) and val >= 0 and not math.isnan(val)):
            raise ValueError(f"{name} must be a number >= 0, got {val!r}")
    return Context(make_setup(reference, basis, psi_star, disturbance), _f(sup_eps), _f(thrust_limit),
                   _f(tilt_limit))


def resolve_disturbance(disturbance, params: Params, dt: float):
    """simulate's rule: "auto" compiles gusts / noise / delay in iff the (base) params use them;
    True, False / None, a dict of Spec fields or a Spec as in quavjax.disturbance.make_spec."""
    from .. import disturbance as dist_mod

    return dist_mod.make_spec(disturbance, params, dt)


def for_loop(loop, solver, t_final, params=None, *, sup_eps=0.0, thrust_limit=math.inf, tilt_limit=math.inf,
             weights=None):
    """The objective's inputs for a quavjax.ClosedLoop and RK4 solver: (SimConfig, the base
    parameters as arrays (default the paper's), the disturbance Spec, Context, CostWeights)."""
    cfg = SimConfig(t_final=t_final, dt=solver.dt, model=loop.model, law=loop.law)
    base = (params if params is not None else paper_params()).as_arrays()
    dspec = resolve_disturbance(loop.disturbance, base, solver.dt)
    ctx = make_context(loop.reference, loop.basis, loop.psi_star, sup_eps, thrust_limit, tilt_limit, dspec)
    return cfg, base, dspec, ctx, make_weights(**(weights or {}))


def make_weights(**kw) -> CostWeights:
    for k, v in kw.items():
        if k not in CostWeights._fields:
            raise ValueError(f"unknown cost weight {k!r}; allowed: {list(CostWeights._fields)}")
        if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
            raise ValueError(f"cost weight {k} must be a finite number >= 0, got {v!r}")
    return CostWeights(**{k: _f(v) for k, v in CostWeights()._replace(**kw)._asdict().items()})


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, _TINY))  # zero gradient below _TINY, never inf * 0 = NaN


def _tilt_of(a):
    """Angle between a and e3: atan2(||a_xy||, a_z) in [0, pi] (differentiable; mc.metrics.MaxTilt
    streams the same angle as an arccos)."""
    return jnp.arctan2(_safe_sqrt(a[0] ** 2 + a[1] ** 2), a[2])


class _Acc(NamedTuple):
    sum_e1sq: jnp.ndarray
    max_e1: jnp.ndarray
    ult_e1: jnp.ndarray
    max_thrust: jnp.ndarray
    sum_Usq: jnp.ndarray
    max_tilt: jnp.ndarray
    max_ratio: jnp.ndarray
    sum_thr_ex: jnp.ndarray
    sum_tilt_ex: jnp.ndarray
    L2_0: jnp.ndarray  # L2(0), captured at k = 0 (the envelope's start)
    a: jnp.ndarray  # a of (3.26), 1 where a <= 0 (the ratio is then reported NaN)
    c: jnp.ndarray  # c of (3.26)


@dataclasses.dataclass(frozen=True)
class _Objective:
    """The objective's quantities as one Metric of the kernel (quavjax.mc.metrics protocol):
    ctx.extras is the objective's Context (sup_eps, limits, psi_star in its setup)."""

    name = "objective"

    def init(self, sig, y, ctx):
        p, oc = ctx.params, ctx.extras
        zero = jnp.zeros((), jnp.result_type(p.kappa1))
        a = theory.rate_a(p.kappa1, p.kappa2, p.beta)
        c = theory.constant_c(oc.setup.psi_star, oc.sup_eps, p.beta, p.gamma)
        return _Acc(zero, zero, zero, zero, zero, zero, jnp.full((), -jnp.inf, zero.dtype), zero, zero, zero,
                    jnp.where(a > 0, a, 1.0), c)

    def update(self, acc: _Acc, k, t, sig, y, ctx):
        oc = ctx.extras
        e1sq = jnp.sum(sig.e1 * sig.e1)
        e1n = _safe_sqrt(e1sq)
        tilt = _tilt_of(sig.accel_in)  # the realised input, as the table's max_tilt
        L2_0 = jnp.where(k == 0, sig.L2, acc.L2_0)
        ratio = sig.L2 / theory.envelope(t, L2_0, acc.a, acc.c)  # (3.27)
        thr_ex = jax.nn.relu(sig.thrust / oc.thrust_limit - 1.0) ** 2
        tilt_ex = jax.nn.relu(tilt - oc.tilt_limit) ** 2
        return _Acc(
            acc.sum_e1sq + e1sq,
            jnp.maximum(acc.max_e1, e1n),
            jnp.where(k >= ultimate_start(ctx.n_steps), jnp.maximum(acc.ult_e1, e1n), acc.ult_e1),
            jnp.maximum(acc.max_thrust, sig.thrust),
            acc.sum_Usq + jnp.sum(sig.U * sig.U),
            jnp.maximum(acc.max_tilt, tilt),
            jnp.maximum(acc.max_ratio, ratio),
            acc.sum_thr_ex + thr_ex,
            acc.sum_tilt_ex + tilt_ex,
            L2_0, acc.a, acc.c,
        )

    def finalize(self, acc: _Acc, ctx):
        p = ctx.params
        cnt = ctx.n_steps + 1.0
        a_ok = theory.rate_a(p.kappa1, p.kappa2, p.beta) > 0
        return dict(
            ultimate_e1=acc.ult_e1,
            rms_e1=_safe_sqrt(acc.sum_e1sq / cnt),
            max_e1=acc.max_e1,
            max_thrust=acc.max_thrust,
            effort=_safe_sqrt(acc.sum_Usq / cnt),
            max_tilt=acc.max_tilt,
            max_L2_over_envelope=jnp.where(a_ok, acc.max_ratio, jnp.nan),
            thrust_excess=acc.sum_thr_ex / cnt,
            tilt_excess=acc.sum_tilt_ex / cnt,
        )


def _rollout(params: Params, ctx: Context, cfg: SimConfig) -> Metrics:
    """The objective of one closed loop: the kernel's RK4 loop (quavjax.kernel._one_sample, as the
    Monte Carlo table) with the _Objective metric, the step checkpointed when cfg.checkpoint."""
    dtype = jnp.result_type(params.kappa1)
    out = _one_sample(params, ctx, ctx.setup, jnp.asarray(jnp.inf, dtype), dt=cfg.dt, n_steps=cfg.n_steps,
                      model=cfg.model, law=cfg.law, metrics=(_Objective(),), compensated=False, unroll=1,
                      checkpoint=cfg.checkpoint)
    vals = {m: out[m] for m in METRICS}
    # a run whose state or signals went non-finite is flagged (max() can hide a NaN step), its row NaN
    core = jnp.stack([vals[m] for m in METRICS if m != "max_L2_over_envelope"])
    finite = (out["status"] == STATUS_OK) & jnp.all(jnp.isfinite(core))
    vals = {m: jnp.where(finite, v, jnp.nan) for m, v in vals.items()}
    return Metrics(**vals, finite=finite.astype(dtype))


@functools.partial(jax.jit, static_argnames=("cfg",))
def metrics(params: Params, ctx: Context, cfg: SimConfig) -> Metrics:
    """Metrics of one closed loop (differentiable; see the module docstring)."""
    return _rollout(params, ctx, cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def batch_metrics(params_batch: Params, ctx: Context, cfg: SimConfig) -> Metrics:
    """``metrics`` vmapped over a batch of Params (leading sample axis on every leaf)."""
    return jax.vmap(lambda p: _rollout(p, ctx, cfg))(params_batch)


def cost(m: Metrics, w: CostWeights):
    """Tuning cost: tracking error plus control effort (in g) plus limit penalties."""
    return (
        w.w_rms * m.rms_e1
        + w.w_ultimate * m.ultimate_e1
        + w.w_effort * m.effort / 9.81
        + w.w_thrust * m.thrust_excess
        + w.w_tilt * m.tilt_excess
    )


def metric_value(m: Metrics, name: str, weights: CostWeights | None = None):
    """One scalar (or batch) metric by name; "cost" uses ``cost(m, weights)``."""
    if name == "cost":
        return cost(m, weights if weights is not None else make_weights())
    check_choice("metric", name, METRICS + ("cost",))
    return getattr(m, name)


def as_params(params: Params) -> Params:
    """Params with every leaf a float array (the objective's input form)."""
    return params.as_arrays()


# ---------------------------------------------------------------------------------------------
# Boxes of uncertain parameters, shared by the worst-case search and the sensitivity analysis.

@dataclasses.dataclass(frozen=True)
class Box:
    """A box of uncertain Params entries: factor j is (field, axis) in [lo[j], hi[j]].

    ``layout`` (tuple of (field, axis | None)) is static; lo and hi are NumPy arrays (d,).
    Factor names are "m" for a scalar field and "K[0]" for one axis of a vector field.
    """

    layout: tuple
    lo: Any
    hi: Any

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f if a is None else f"{f}[{a}]" for f, a in self.layout)

    @property
    def dim(self) -> int:
        return len(self.layout)

    def groups(self, per_axis: bool = False) -> tuple[tuple[str, tuple[int, ...]], ...]:
        """(name, factor indices): one group per field (vector axes together) or per factor."""
        if per_axis:
            return tuple((n, (j,)) for j, n in enumerate(self.names))
        out: dict[str, list[int]] = {}
        for j, (f, _) in enumerate(self.layout):
            out.setdefault(f, []).append(j)
        return tuple((f, tuple(ix)) for f, ix in out.items())

    def from_unit(self, z):
        """Map unit-cube coordinates z (..., d) to values x (..., d)."""
        lo, hi = jnp.asarray(self.lo, z.dtype), jnp.asarray(self.hi, z.dtype)
        return lo + z * (hi - lo)

    def to_params(self, base: Params, x) -> Params:
        """base with the box entries set to x (d,) (traceable; vmap over x for a batch)."""
        return apply_layout(self.layout, base, x)

    def to_dict(self) -> dict:
        return {n: [float(a), float(b)] for n, a, b in zip(self.names, self.lo, self.hi)}


def apply_layout(layout, base: Params, x) -> Params:
    changes: dict[str, Any] = {}
    for j, (f, axis) in enumerate(layout):
        if axis is None:
            changes[f] = x[j]
        else:
            cur = changes.get(f, jnp.asarray(getattr(base, f), x.dtype))
            changes[f] = cur.at[axis].set(x[j])
    return base.replace(**changes)


# Lower limits a box must respect (beyond which the closed loop or the theory is meaningless).
_POSITIVE = ("m", "g", "kappa1", "kappa2", "gamma", "beta", "Gamma", "thrust_max")


def make_box(spec: dict) -> Box:
    """Validate a box spec {field: (low, high)} or {field: ([lows x3], [highs x3])} or
    {"K[2]": (low, high)} or {field: {"low": .., "high": .., ...}} (an uncertainty-spec entry;
    only its bounds are used) into a Box. Raises ValueError naming the entry."""
    from ..params import VECTOR_FIELDS, field_names

    if not isinstance(spec, dict) or not spec:
        raise ValueError(f"box must be a non-empty dict {{field: (low, high)}}, got {spec!r}")
    layout, lo, hi = [], [], []
    names = field_names()
    for key, rng in spec.items():
        key = str(key)
        field, axis = key, None
        if key.endswith("]") and "[" in key:
            field, ax = key[:-1].split("[", 1)
            if not ax.isdigit() or int(ax) > 2:
                raise ValueError(f"box entry {key!r}: axis must be 0, 1 or 2")
            axis = int(ax)
        if field not in names:
            raise ValueError(f"box entry {key!r}: Params has no field {field!r}; fields are {list(names)}")
        if axis is not None and field not in VECTOR_FIELDS:
            raise ValueError(f"box entry {key!r}: {field} is a scalar field, it has no axes")
        if isinstance(rng, dict):  # an uncertainty-spec entry {kind: uniform, low: .., high: ..}
            if "low" not in rng or "high" not in rng:
                raise ValueError(f"box entry {key!r} must give low and high, got {rng!r}")
            rng = (rng["low"], rng["high"])
        try:
            low, high = rng
            low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"box entry {key!r} must be a pair (low, high), got {rng!r}") from None
        vector = field in VECTOR_FIELDS and axis is None
        want = (3,) if vector else ()
        try:
            low, high = np.broadcast_to(low, want), np.broadcast_to(high, want)
        except ValueError:
            raise ValueError(f"box entry {key!r}: low/high must be scalars{' or length-3 lists' if vector else ''}") from None
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(f"box entry {key!r}: bounds must be finite, got ({low.tolist()}, {high.tolist()})")
        if np.any(low >= high):
            raise ValueError(f"box entry {key!r}: empty range, need low < high, got ({low.tolist()}, {high.tolist()})")
        if field in _POSITIVE and np.any(low <= 0):
            raise ValueError(f"box entry {key!r}: {field} must stay > 0, got low = {low.tolist()}")
        axes = [axis] if not vector else [0, 1, 2]
        for i, a in enumerate(axes):
            if any(l == (field, a) for l in layout):
                raise ValueError(f"box entry {key!r}: {field}[{a}] given twice")
            layout.append((field, a))
            lo.append(float(low[i]) if vector else float(low))
            hi.append(float(high[i]) if vector else float(high))
    return Box(tuple(layout), np.array(lo), np.array(hi))


ALL_METRICS = METRICS + ("cost",)


def metric_index(name: str) -> int:
    """The traced selector of a metric name (one compiled kernel serves every metric)."""
    check_choice("metric", name, ALL_METRICS)
    return ALL_METRICS.index(name)


def select(m: Metrics, index, weights: CostWeights):
    """ALL_METRICS[index] of m, with `index` traced (gradients flow into the selected one only)."""
    vec = jnp.stack([getattr(m, k) for k in METRICS] + [cost(m, weights)], axis=-1)
    return jnp.take(vec, index, axis=-1)


def box_value(z, layout, lo, hi, base: Params, ctx: Context, weights: CostWeights, cfg: SimConfig, index):
    """The metric ALL_METRICS[index] of one run at unit-cube coordinates z (d,) of a box
    (z clipped to [0, 1]); index is traced."""
    x = lo + jnp.clip(z, 0.0, 1.0) * (hi - lo)
    return select(_rollout(apply_layout(layout, base, x), ctx, cfg), index, weights)


@functools.partial(jax.jit, static_argnames=("layout", "cfg"))
def box_values(z, lo, hi, base, ctx, weights, index, *, layout, cfg):
    """``box_value`` vmapped over z (n, d)."""
    return jax.vmap(lambda zi: box_value(zi, layout, lo, hi, base, ctx, weights, cfg, index))(z)


def evaluate_unit(z, box: Box, base: Params, ctx: Context, weights: CostWeights, cfg: SimConfig, metric: str,
                  chunk: int = 1024, bar=None) -> np.ndarray:
    """Metric values (n,) for unit-cube points z (n, d), in fixed-size chunks (one compile);
    bar: an optional quavjax.mc.progress.Progress fed after each chunk."""
    z = np.asarray(z)
    n, d = z.shape
    dtype = jnp.result_type(float)
    lo, hi = jnp.asarray(box.lo, dtype), jnp.asarray(box.hi, dtype)
    chunk = max(1, min(chunk, n))
    idx = jnp.asarray(metric_index(metric), jnp.int32)
    out = []
    for s in range(0, n, chunk):
        zc = z[s:s + chunk]
        pad = chunk - zc.shape[0]
        if pad:
            zc = np.concatenate([zc, np.full((pad, d), 0.5)])
        v = box_values(jnp.asarray(zc, dtype), lo, hi, base, ctx, weights, idx, layout=box.layout, cfg=cfg)
        out.append(np.asarray(v)[: chunk - pad])
        if bar is not None:
            (bar.warm if s == 0 else bar.update)(chunk - pad)
    return np.concatenate(out)
