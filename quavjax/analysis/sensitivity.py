"""Sensitivity: which uncertain quantity drives the metric.

Global: first-order and total Sobol indices by the Saltelli design. Two independent uniform
matrices A, B (n x d) on the unit cube of the box and, for each group i of factors, AB_i = A
with the columns of group i taken from B; n (k + 2) runs for k groups, all through the vmapped
objective. Estimators (Saltelli et al. 2010, Table 2):
    (f centred first on the mean of [f(A), f(B)], which keeps the first-order estimator's
    variance from growing with mean^2 / V)
    V    = Var([f(A), f(B)])
    S_i  = mean( f(B) (f(AB_i) - f(A)) ) / V                  (first order, Saltelli 2010)
    ST_i = mean( (f(A) - f(AB_i))^2 ) / (2 V)                  (total, Jansen 1999)
Intervals: percentile bootstrap over the n rows (rows resampled jointly, NumPy generator seeded
from ``seed``). Rows with a non-finite value anywhere are dropped and counted.

Local: the gradient of the metric at the nominal point w.r.t. every finite Params entry (one
reverse pass), normalised as the elasticity d log f / d log p = (p / f) df/dp (undefined where
the nominal p = 0: the raw derivative is reported beside it).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..params import VECTOR_FIELDS, Params, field_names, paper_params
from ..sim import check_choice
from . import objective as ob

SENSITIVITY_METRICS = ob.METRICS + ("cost",)


@dataclasses.dataclass
class SobolIndices:
    names: tuple
    S1: np.ndarray
    S1_lo: np.ndarray
    S1_hi: np.ndarray
    ST: np.ndarray
    ST_lo: np.ndarray
    ST_hi: np.ndarray
    variance: float
    mean: float
    n: int  # rows used (after dropping non-finite ones)
    n_dropped: int
    n_runs: int
    conf: float
    n_boot: int

    def table(self) -> dict:
        cols = ["factor", "S1", "S1_lo", "S1_hi", "ST", "ST_lo", "ST_hi"]
        rows = [[n, *(float(a[i]) for a in (self.S1, self.S1_lo, self.S1_hi, self.ST, self.ST_lo, self.ST_hi))]
                for i, n in enumerate(self.names)]
        return {"columns": cols, "rows": rows}


@dataclasses.dataclass
class LocalSensitivity:
    names: tuple
    nominal: np.ndarray
    derivative: np.ndarray  # df/dp
    elasticity: np.ndarray  # d log f / d log p (NaN where p = 0 or f = 0)
    value: float

    def table(self) -> dict:
        rows = [[n, float(p), float(g), float(e)] for n, p, g, e in
                zip(self.names, self.nominal, self.derivative, self.elasticity)]
        return {"columns": ["parameter", "nominal", "d f / d p", "d log f / d log p"], "rows": rows}


@dataclasses.dataclass
class SensitivityResult:
    metric: str
    box: dict
    sobol: SobolIndices
    local: LocalSensitivity
    config: dict

    def summary(self) -> dict:
        s, loc = self.sobol, self.local

        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        return dict(
            metric=self.metric, box=self.box, config=self.config,
            sobol={n: dict(S1=num(s.S1[i]), S1_ci=[num(s.S1_lo[i]), num(s.S1_hi[i])], ST=num(s.ST[i]),
                           ST_ci=[num(s.ST_lo[i]), num(s.ST_hi[i])]) for i, n in enumerate(s.names)},
            sobol_n=s.n, sobol_runs=s.n_runs, sobol_dropped=s.n_dropped, variance=num(s.variance), mean=num(s.mean),
            local_value=num(loc.value),
            local={n: dict(nominal=num(p), derivative=num(g), elasticity=num(e))
                   for n, p, g, e in zip(loc.names, loc.nominal, loc.derivative, loc.elasticity) if g != 0.0},
        )


def saltelli_design(n: int, d: int, groups: Sequence[Sequence[int]], seed: int):
    """A (n, d), B (n, d) uniform on [0, 1]^d and AB (k, n, d) for the k groups."""
    ka, kb = jax.random.split(jax.random.PRNGKey(seed))
    A = np.asarray(jax.random.uniform(ka, (n, d)), dtype=float)
    B = np.asarray(jax.random.uniform(kb, (n, d)), dtype=float)
    AB = np.repeat(A[None], len(groups), axis=0)
    for i, g in enumerate(groups):
        AB[i][:, list(g)] = B[:, list(g)]
    return A, B, AB


def _estimate(fA, fB, fAB):
    # centre on the sample mean first: the estimators are shift-invariant in expectation, but
    # their variance grows with mean^2 / V (a metric with a large mean and small spread)
    mu = np.mean(np.concatenate([fA, fB], axis=-1), axis=-1)[..., None]
    fA, fB, fAB = fA - mu, fB - mu, fAB - mu[..., None]
    V = np.var(np.concatenate([fA, fB], axis=-1), axis=-1)
    S1 = np.mean(fB[..., None, :] * (fAB - fA[..., None, :]), axis=-1) / V[..., None]
    ST = 0.5 * np.mean((fA[..., None, :] - fAB) ** 2, axis=-1) / V[..., None]
    return S1, ST, V


def sobol_from_values(fA, fB, fAB, names, *, n_boot: int = 200, conf: float = 0.95, seed: int = 0,
                      n_runs: Optional[int] = None) -> SobolIndices:
    """Sobol indices with bootstrap intervals from evaluations fA (n,), fB (n,), fAB (k, n)."""
    fA, fB, fAB = np.asarray(fA, float), np.asarray(fB, float), np.asarray(fAB, float)
    ok = np.isfinite(fA) & np.isfinite(fB) & np.all(np.isfinite(fAB), axis=0)
    n_drop = int((~ok).sum())
    fA, fB, fAB = fA[ok], fB[ok], fAB[:, ok]
    n = fA.shape[0]
    if n < 4:
        raise ValueError(f"only {n} finite rows: too few for Sobol indices (dropped {n_drop})")
    S1, ST, V = _estimate(fA, fB, fAB)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n))
    bS1, bST, _ = _estimate(fA[idx], fB[idx], fAB[:, idx].transpose(1, 0, 2))
    q = [(1 - conf) / 2 * 100, (1 + conf) / 2 * 100]
    s1lo, s1hi = np.percentile(bS1, q, axis=0)
    stlo, sthi = np.percentile(bST, q, axis=0)
    return SobolIndices(tuple(names), S1, s1lo, s1hi, ST, stlo, sthi, float(V), float(np.mean(fA)),
                        n, n_drop, int(n_runs if n_runs is not None else (fAB.shape[0] + 2) * (n + n_drop)),
                        conf, n_boot)


def sobol_indices(fun: Callable, d: int, n: int, *, groups=None, names=None, seed: int = 0,
                  n_boot: int = 200, conf: float = 0.95) -> SobolIndices:
    """Sobol indices of fun: (m, d) unit-cube points -> (m,) values, by the Saltelli design."""
    groups = [(j,) for j in range(d)] if groups is None else [tuple(g) for g in groups]
    names = [f"x{j}" for j in range(d)] if names is None else list(names)
    A, B, AB = saltelli_design(n, d, groups, seed)
    k = len(groups)
    vals = np.asarray(fun(np.concatenate([A, B, AB.reshape(k * n, d)])), float)
    fA, fB, fAB = vals[:n], vals[n:2 * n], vals[2 * n:].reshape(k, n)
    return sobol_from_values(fA, fB, fAB, names, n_boot=n_boot, conf=conf, seed=seed + 1, n_runs=vals.size)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _value_and_grad(params, ctx, weights, index, *, cfg):
    return jax.value_and_grad(lambda p: ob.select(ob._rollout(p, ctx, cfg), index, weights))(params)


def local_sensitivity(base: Params, ctx, cfg, metric: str, weights, fields=None) -> LocalSensitivity:
    """Gradient and elasticities of the metric at `base` for every finite Params entry."""
    base = base.as_arrays()
    value, g = _value_and_grad(base, ctx, weights, jnp.asarray(ob.metric_index(metric), jnp.int32), cfg=cfg)
    value = float(value)
    names, nom, der = [], [], []
    for fld in fields or field_names():
        p = np.atleast_1d(np.asarray(getattr(base, fld), float))
        gd = np.atleast_1d(np.asarray(getattr(g, fld), float))
        for i in range(p.size):
            if not math.isfinite(p[i]):
                continue  # e.g. thrust_max = inf: no derivative
            names.append(fld if p.size == 1 and fld not in VECTOR_FIELDS else f"{fld}[{i}]")
            nom.append(p[i])
            der.append(gd[i])
    nom, der = np.array(nom), np.array(der)
    with np.errstate(divide="ignore", invalid="ignore"):
        el = np.where((nom != 0) & (value != 0), der * nom / value, np.nan)
    return LocalSensitivity(tuple(names), nom, der, el, value)


def run_sensitivity(
    params: Optional[Params] = None,
    *,
    metric: str = "ultimate_e1",
    box: Optional[dict] = None,
    n: int = 256,
    seed: int = 0,
    n_boot: int = 200,
    conf: float = 0.95,
    per_axis: bool = False,
    t_final: float = 5.0,
    dt: float = 1e-2,
    model: str = "intermediary",
    law: str = "scalar",
    reference=None,
    basis=None,
    disturbance="auto",
    psi_star: float = 0.0,
    sup_eps: float = 0.0,
    weights: Optional[dict] = None,
    local_fields: Optional[Sequence[str]] = None,
    chunk: int = 1024,
) -> SensitivityResult:
    """Sobol indices (first order, total, bootstrap intervals) of `metric` over `box`
    (default: K in [0, 1]^3, m in [0.4, 0.6], wind in [-1, 1]^3 m/s^2, v0 in [0, 1]^3), grouped
    per field (per_axis=False) or per factor, plus local elasticities at `base` (the paper's point)."""
    check_choice("metric", metric, SENSITIVITY_METRICS)
    for name, v, lo in (("n", n, 4), ("n_boot", n_boot, 10), ("chunk", chunk, 1)):
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not (0 < conf < 1):
        raise ValueError(f"conf must be in (0, 1), got {conf!r}")
    if local_fields is not None:
        bad = [f for f in local_fields if f not in field_names()]
        if bad:
            raise ValueError(f"local_fields: Params has no field(s) {bad}")
    bx = ob.make_box(box if box is not None else
                     {"K": (0.0, 1.0), "m": (0.4, 0.6), "wind": (-1.0, 1.0), "v0": (0.0, 1.0)})
    cfg = ob.SimConfig(t_final=t_final, dt=dt, model=model, law=law)
    base = (params if params is not None else paper_params()).as_arrays()
    dspec = ob.resolve_disturbance(disturbance, base, dt)
    ctx = ob.make_context(reference, basis, psi_star, sup_eps, disturbance=dspec)
    w = ob.make_weights(**(weights or {}))
    groups = bx.groups(per_axis)
    fun = lambda z: ob.evaluate_unit(z, bx, base, ctx, w, cfg, metric, chunk=chunk)  # noqa: E731
    sob = sobol_indices(fun, bx.dim, n, groups=[g for _, g in groups], names=[g for g, _ in groups],
                        seed=seed, n_boot=n_boot, conf=conf)
    loc = local_sensitivity(base, ctx, cfg, metric, w, local_fields)
    config = dict(disturbance=None if dspec is None else {k: getattr(dspec, k) for k in ("n_gust", "noise", "delay")},
                  metric=metric, n=n, seed=seed, n_boot=n_boot, conf=conf, per_axis=per_axis,
                  t_final=t_final, dt=dt, model=model, law=law, psi_star=psi_star, sup_eps=sup_eps,
                  weights=dict(zip(ob.CostWeights._fields, map(float, w))))
    return SensitivityResult(metric, bx.to_dict(), sob, loc, config)
