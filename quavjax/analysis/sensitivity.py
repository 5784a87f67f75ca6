"""Sensitivity: which uncertain quantity drives the metric.

Global: first-order and total Sobol indices by the Saltelli design on a scrambled Sobol point
set. Each of ``replicates`` independent randomisations draws n / replicates points of the
2d-dimensional Sobol sequence (quavjax.mc.sampling.sobol_points: Joe-Kuo directions, linear
matrix scramble plus digital shift, one seed per replicate from numpy's SeedSequence); its
first d columns are A, its last d are B (as SALib's ``sample.sobol``), and for each group i
of factors AB_i = A with the columns of group i taken from B: n (k + 2) runs for k groups, all
through the vmapped objective. n / replicates a power of 2 keeps each replicate a (t, m, 2d)-net.
Estimators (Saltelli et al. 2010, Table 2), pooled over all rows of all replicates:
    (f centred first on the mean of [f(A), f(B)], which keeps the first-order estimator's
    variance from growing with mean^2 / V)
    V    = Var([f(A), f(B)])
    S_i  = mean( f(B) (f(AB_i) - f(A)) ) / V                  (first order, Saltelli 2010)
    ST_i = mean( (f(A) - f(AB_i))^2 ) / (2 V)                  (total, Jansen 1999)
Intervals (``interval``):
    "replicates" (default; needs replicates >= 2): estimate +- t_{R-1, (1+conf)/2} se, se the
        jackknife standard error over the R independent replicates (leave one replicate out,
        re-pool). Randomised QMC replicates are i.i.d., so this is the textbook RQMC interval.
    "bootstrap": percentile bootstrap over the rows (rows resampled jointly, NumPy generator
        seeded from ``seed``). Rows of a Sobol net are not i.i.d.: this interval measures the
        plain Monte Carlo spread, mostly far too wide for a smooth metric (over-covers).
benchmarks/sobol_accuracy.py measures both on Ishigami and the Sobol G-function (analytic
indices known; 500 independent scrambles each; benchmarks/results/sobol_accuracy.md):
    coverage of nominal 95 % intervals, pooled over the indices, at n = 256 and 1024 rows:
    replicates = 8: 0.942 / 0.956 (Ishigami), 0.946 / 0.958 (G), every index within 0.924-0.976;
    bootstrap (replicates = 1): 0.977 / 1.000 and 0.967 / 0.996, single indices 0.860-1.000 --
    mis-calibrated both ways, mostly far too wide (SALib's normal bootstrap behaves the same).
    RMSE at n = 8192 rows against SALib's algorithm at the same cost: replicates = 1 equals it
    within the sampling error (S1 0.97x / 0.89x, ST 0.91x / 1.05x on Ishigami / G); replicates = 8
    pays for its calibrated intervals with 2.1-2.2x SALib's RMSE on S1 and 3.3-3.9x on ST (a net of
    n / 8 points converges less far than one of n), still 3-6x better than i.i.d. sampling.
    (Measured with scipy.stats.qmc's scrambled Sobol points.)
So: the default (8 replicates) gives intervals that mean what they say; replicates=1 gives the
most accurate point estimates (SALib's) with uncalibrated bootstrap intervals (mostly too wide;
at small n some too narrow).
Rows with a non-finite value anywhere are dropped and counted.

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

from ..options import RK4, ClosedLoop, field_names as option_fields, flat_keywords, loop_and_solver, take_group
from ..mc.progress import make_progress, progress_enabled
from ..mc.sampling import sobol_points
from ..params import VECTOR_FIELDS, Params, field_names
from ..sim import check_choice
from . import objective as ob

SENSITIVITY_METRICS = ob.METRICS + ("cost",)
# independent scrambles behind sobol_indices by default: chosen from benchmarks/sobol_accuracy.py
DEFAULT_REPLICATES = 8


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
    n_boot: int  # bootstrap resamples behind the intervals (0: the intervals come from the replicates)
    interval: str = "bootstrap"  # "replicates" (jackknife over replicates, Student t) or "bootstrap"
    replicates: int = 1  # independent scrambled Sobol sets behind the estimate
    S1_se: Optional[np.ndarray] = None  # standard errors (jackknife or bootstrap)
    ST_se: Optional[np.ndarray] = None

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
            sobol_interval=s.interval, sobol_replicates=s.replicates,
            sobol_n=s.n, sobol_runs=s.n_runs, sobol_dropped=s.n_dropped, variance=num(s.variance), mean=num(s.mean),
            local_value=num(loc.value),
            local={n: dict(nominal=num(p), derivative=num(g), elasticity=num(e))
                   for n, p, g, e in zip(loc.names, loc.nominal, loc.derivative, loc.elasticity) if g != 0.0},
        )


def saltelli_design(n: int, d: int, groups: Sequence[Sequence[int]], seed: int, replicates: int = 1):
    """A (n, d), B (n, d) on [0, 1)^d and AB (k, n, d) for the k groups, from ``replicates``
    independent scrambled Sobol point sets of 2d dimensions stacked row-wise (sizes as
    numpy.array_split gives them: n / replicates each where it divides)."""
    A, B, AB, _ = _design(n, d, groups, seed, replicates)
    return A, B, AB


def replicate_seeds(seed: int, replicates: int) -> list:
    """The scramble seed of each replicate: independent streams of numpy's SeedSequence(seed)."""
    return [int(x) for x in np.random.SeedSequence(int(seed)).generate_state(int(replicates), dtype=np.uint32)]


def _design(n, d, groups, seed, replicates):
    sizes = [len(c) for c in np.array_split(np.arange(n), replicates)]
    u = np.concatenate([sobol_points(m, 2 * d, s) for m, s in zip(sizes, replicate_seeds(seed, replicates))])
    A, B = u[:, :d], u[:, d:]
    AB = np.repeat(A[None], len(groups), axis=0)
    for i, g in enumerate(groups):
        AB[i][:, list(g)] = B[:, list(g)]
    rep = np.repeat(np.arange(replicates), sizes)
    return A, B, AB, rep


def _estimate(fA, fB, fAB, W):
    """S1 (m, k), ST (m, k), V (m,) for m row-weight vectors W (m, n) (ones: the plain estimate;
    bootstrap counts; leave-one-replicate-out masks). Every weighted mean is linear in W, so the
    m estimates are a few matrix products. The centring on the weighted mean of [f(A), f(B)]
    is done inside: S1's numerator is mean(f(B) (f(AB) - f(A))) - mu mean(f(AB) - f(A))."""
    # subtract a fixed centre first so the sums below do not lose digits to a large mean
    c = 0.5 * (np.mean(fA) + np.mean(fB))
    fA, fB, fAB = fA - c, fB - c, fAB - c
    sw = W.sum(axis=1)
    mu = (W @ (fA + fB)) / (2 * sw)
    V = (W @ (fA**2 + fB**2)) / (2 * sw) - mu**2
    D = fAB - fA  # (k, n)
    num1 = ((fB * D) @ W.T).T / sw[:, None] - mu[:, None] * (D @ W.T).T / sw[:, None]
    numT = 0.5 * ((D**2) @ W.T).T / sw[:, None]
    return num1 / V[:, None], numT / V[:, None], V


def _student_t_quantile(p: float, dof: int) -> float:
    from scipy.stats import t

    return float(t.ppf(p, dof))


INTERVALS = ("auto", "replicates", "bootstrap")


def sobol_from_values(fA, fB, fAB, names, *, n_boot: int = 200, conf: float = 0.95, seed: int = 0,
                      n_runs: Optional[int] = None, replicate=None, interval: str = "auto") -> SobolIndices:
    """Sobol indices with intervals from evaluations fA (n,), fB (n,), fAB (k, n).

    replicate: (n,) integer label of the independent randomisation each row belongs to (None:
    one). interval: "replicates" (jackknife over replicates, Student t), "bootstrap" (percentile
    over rows), "auto" (replicates where there are at least 2, else bootstrap)."""
    check_choice("interval", interval, INTERVALS)
    fA, fB, fAB = np.asarray(fA, float), np.asarray(fB, float), np.asarray(fAB, float)
    rep = np.zeros(fA.shape[0], dtype=np.int64) if replicate is None else np.asarray(replicate, dtype=np.int64)
    ok = np.isfinite(fA) & np.isfinite(fB) & np.all(np.isfinite(fAB), axis=0)
    n_drop = int((~ok).sum())
    fA, fB, fAB, rep = fA[ok], fB[ok], fAB[:, ok], rep[ok]
    n = fA.shape[0]
    if n < 4:
        raise ValueError(f"only {n} finite rows: too few for Sobol indices (dropped {n_drop})")
    labels = np.unique(rep)
    R = labels.size
    if interval == "auto":
        interval = "replicates" if R >= 2 else "bootstrap"
    if interval == "replicates" and R < 2:
        raise ValueError("interval='replicates' needs at least 2 replicates with finite rows")
    S1, ST, V = _estimate(fA, fB, fAB, np.ones((1, n)))
    S1, ST, V = S1[0], ST[0], float(V[0])
    if interval == "replicates":
        W = (rep[None, :] != labels[:, None]).astype(float)  # leave one replicate out
        jS1, jST, _ = _estimate(fA, fB, fAB, W)
        f = (R - 1) / R
        se1 = np.sqrt(f * np.sum((jS1 - jS1.mean(0)) ** 2, axis=0))
        seT = np.sqrt(f * np.sum((jST - jST.mean(0)) ** 2, axis=0))
        z = _student_t_quantile((1 + conf) / 2, R - 1)
        s1lo, s1hi, stlo, sthi = S1 - z * se1, S1 + z * se1, ST - z * seT, ST + z * seT
        n_boot_used = 0
    else:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, n, size=(n_boot, n))
        W = np.bincount((idx + n * np.arange(n_boot)[:, None]).ravel(), minlength=n_boot * n)
        W = W.reshape(n_boot, n).astype(float)  # resample counts of each row
        bS1, bST, _ = _estimate(fA, fB, fAB, W)
        q = [(1 - conf) / 2 * 100, (1 + conf) / 2 * 100]
        s1lo, s1hi = np.percentile(bS1, q, axis=0)
        stlo, sthi = np.percentile(bST, q, axis=0)
        se1, seT = bS1.std(axis=0, ddof=1), bST.std(axis=0, ddof=1)
        n_boot_used = int(n_boot)
    return SobolIndices(tuple(names), S1, s1lo, s1hi, ST, stlo, sthi, V, float(np.mean(fA)),
                        n, n_drop, int(n_runs if n_runs is not None else (fAB.shape[0] + 2) * (n + n_drop)),
                        conf, n_boot_used, interval=interval, replicates=int(R), S1_se=se1, ST_se=seT)


def sobol_indices(fun: Callable, d: int, n: int, *, groups=None, names=None, seed: int = 0,
                  n_boot: int = 200, conf: float = 0.95, replicates: int = DEFAULT_REPLICATES,
                  interval: str = "auto") -> SobolIndices:
    """Sobol indices of fun: (m, d) unit-cube points -> (m,) values, by the Saltelli design on
    ``replicates`` independent scrambled Sobol sets of n / replicates rows each (n rows in all,
    n (k + 2) runs). See the module docstring for the estimators and the intervals."""
    check_choice("interval", interval, INTERVALS)
    if isinstance(replicates, bool) or not isinstance(replicates, (int, np.integer)) or replicates < 1:
        raise ValueError(f"replicates must be an integer >= 1, got {replicates!r}")
    if n < 2 * replicates:
        raise ValueError(f"n = {n} rows is too few for {replicates} replicates (at least 2 rows each)")
    groups = [(j,) for j in range(d)] if groups is None else [tuple(g) for g in groups]
    names = [f"x{j}" for j in range(d)] if names is None else list(names)
    A, B, AB, rep = _design(n, d, groups, seed, int(replicates))
    k = len(groups)
    vals = np.asarray(fun(np.concatenate([A, B, AB.reshape(k * n, d)])), float)
    fA, fB, fAB = vals[:n], vals[n:2 * n], vals[2 * n:].reshape(k, n)
    return sobol_from_values(fA, fB, fAB, names, n_boot=n_boot, conf=conf, seed=seed + 1, n_runs=vals.size,
                             replicate=rep, interval=interval)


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


# the ClosedLoop / RK4 fields run_sensitivity takes by name (besides loop= and solver=)
_FLAT = ("model", "law", "reference", "basis", "disturbance", "psi_star", "dt")


@dataclasses.dataclass(frozen=True)
class Sobol:
    """How run_sensitivity samples and estimates (each field checked when the analysis starts).

    n: rows in all, split over `replicates` independent scrambled Sobol sets (n / replicates a
    power of 2 keeps each a net); interval ("auto" | "replicates" | "bootstrap"): "auto" =
    Student-t over the replicates (jackknife) where replicates >= 2, percentile bootstrap over
    rows (n_boot resamples) where 1; conf: the intervals' level; per_axis: one factor per
    vector axis.
    """

    n: int = 256
    replicates: int = DEFAULT_REPLICATES
    interval: str = "auto"
    n_boot: int = 200
    conf: float = 0.95
    per_axis: bool = False


@flat_keywords(_FLAT + option_fields(Sobol))
def run_sensitivity(
    params: Optional[Params] = None,
    *,
    metric: str = "ultimate_e1",
    box: Optional[dict] = None,
    seed: int = 0,
    sobol: Optional[Sobol] = None,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    t_final: float = 5.0,
    sup_eps: float = 0.0,
    weights: Optional[dict] = None,
    local_fields: Optional[Sequence[str]] = None,
    chunk: int = 1024,
    progress=None,
    **flat,
) -> SensitivityResult:
    """Sobol indices (first order, total, with intervals) of `metric` over `box`
    (default: K in [0, 1]^3, m in [0.4, 0.6], wind in [-1, 1]^3 m/s^2, v0 in [0, 1]^3), grouped
    per field (per_axis=False) or per factor, plus local elasticities at `base` (the paper's point).
    progress: a line on stderr over the n (k + 2) runs (samples/s, ETA), updated per chunk;
    None (default) when stderr is a terminal, True forced, False off (quavjax.mc.progress).
    sobol: a Sobol (the rows, replicates and intervals, see Sobol; or its fields by name: n=...).
    loop, solver: a quavjax.ClosedLoop and an RK4 (default dt = 0.01; or their fields by name)."""
    sobol = take_group("run_sensitivity", Sobol, sobol, flat)
    n, replicates, interval, n_boot = sobol.n, sobol.replicates, sobol.interval, sobol.n_boot
    conf, per_axis = sobol.conf, sobol.per_axis
    loop, solver = loop_and_solver("run_sensitivity", flat, loop, solver, dt=1e-2, compensated=False,
                                   takes=_FLAT)
    model, law, psi_star = loop.model, loop.law, loop.psi_star
    dt = solver.dt
    check_choice("metric", metric, SENSITIVITY_METRICS)
    progress_enabled(progress)  # refuse a bad value before any work
    for name, v, lo in (("n", n, 4), ("n_boot", n_boot, 10), ("chunk", chunk, 1)):
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not (0 < conf < 1):
        raise ValueError(f"conf must be in (0, 1), got {conf!r}")
    if isinstance(replicates, bool) or not isinstance(replicates, (int, np.integer)) or replicates < 1:
        raise ValueError(f"replicates must be an integer >= 1, got {replicates!r}")
    if n < 2 * replicates:
        raise ValueError(f"n = {n} rows is too few for {replicates} replicates (at least 2 rows each)")
    check_choice("interval", interval, INTERVALS)
    if local_fields is not None:
        bad = [f for f in local_fields if f not in field_names()]
        if bad:
            raise ValueError(f"local_fields: Params has no field(s) {bad}")
    bx = ob.make_box(box if box is not None else
                     {"K": (0.0, 1.0), "m": (0.4, 0.6), "wind": (-1.0, 1.0), "v0": (0.0, 1.0)})
    cfg, base, dspec, ctx, w = ob.for_loop(loop, solver, t_final, params, sup_eps=sup_eps, weights=weights)
    groups = bx.groups(per_axis)

    def fun(z):
        with make_progress(progress, len(z), label="sensitivity", unit="samples") as bar:
            return ob.evaluate_unit(z, bx, base, ctx, w, cfg, metric, chunk=chunk, bar=bar)

    sob = sobol_indices(fun, bx.dim, n, groups=[g for _, g in groups], names=[g for g, _ in groups],
                        seed=seed, n_boot=n_boot, conf=conf, replicates=replicates, interval=interval)
    loc = local_sensitivity(base, ctx, cfg, metric, w, local_fields)
    config = dict(disturbance=None if dspec is None else {k: getattr(dspec, k) for k in ("n_gust", "noise", "delay")},
                  metric=metric, n=n, seed=seed, n_boot=n_boot, conf=conf,
                  replicates=replicates, interval=sob.interval, per_axis=per_axis,
                  t_final=t_final, dt=dt, model=model, law=law, psi_star=psi_star, sup_eps=sup_eps,
                  weights=dict(zip(ob.CostWeights._fields, map(float, w))))
    return SensitivityResult(metric, bx.to_dict(), sob, loc, config)
