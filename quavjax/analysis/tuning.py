"""Gain tuning: choose controller gains that minimise an expected or worst-case cost over the
uncertainty, with optax, and judge them against the paper's gains on a held-out Monte Carlo set.

Cost of one run (objective.cost): w_rms rms||e1|| + w_ultimate ultimate||e1|| + w_effort RMS||U||/g
+ w_thrust mean relu(u_p/thrust_limit - 1)^2 + w_tilt mean relu(tilt - tilt_limit)^2.
Training objective over a vmapped batch of n_train uncertainty samples (drawn uniformly in the box
from ``seed``):
  "mean":    mean cost
  "softmax": T log mean exp(cost / T), a smooth worst case (T -> 0 gives the max), T = temperature.
Optimisation: Adam in log-gain space (positivity for free), projected (clipped) onto the log of
the gain bounds; steps with a non-finite loss or gradient are skipped (optax.apply_if_finite); the
iterate with the lowest training loss is kept. The held-out set (n_test samples from test_seed,
a different stream) is never seen in training; both gain sets are scored there on the same samples.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..options import RK4, ClosedLoop, field_names as option_fields, flat_keywords, loop_and_solver, take_group
from ..mc.progress import make_progress, part_length, progress_enabled
from ..params import Params, field_names, paper_params
from ..sim import check_choice
from ..theory import rate_a
from . import objective as ob

OBJECTIVES = ("mean", "softmax")
DEFAULT_GAIN_BOUNDS = {"kappa1": (0.51, 50.0), "kappa2": (1.01, 50.0), "gamma": (0.01, 50.0), "beta": (0.01, 50.0)}
_REPORT_METRICS = ("rms_e1", "ultimate_e1", "effort", "max_thrust", "max_tilt", "thrust_excess", "tilt_excess")


@dataclasses.dataclass
class TuningResult:
    gains: tuple
    paper_gains: dict
    tuned_gains: dict
    bounds: dict
    objective: str
    temperature: float
    history: np.ndarray  # (n_iters,) training loss per iteration
    train_loss_paper: float
    train_loss_tuned: float
    test_cost_paper: np.ndarray  # (n_test,) held-out costs, paper gains
    test_cost_tuned: np.ndarray  # (n_test,) held-out costs, tuned gains
    test_metrics_paper: dict  # metric -> (n_test,)
    test_metrics_tuned: dict
    summary_stats: dict  # held-out statistics and the paired comparison
    theorem_conditions: dict  # gain set -> bool (kappa1 > 1/2, kappa2 > 1, beta > 0, gamma > 0)
    skipped_steps: int
    config: dict

    def summary(self) -> dict:
        def clean(x):
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, float) and not math.isfinite(x):
                return None
            return x

        return clean(dict(gains=list(self.gains), paper_gains=self.paper_gains, tuned_gains=self.tuned_gains,
                          bounds={k: list(v) for k, v in self.bounds.items()}, objective=self.objective,
                          train_loss_paper=self.train_loss_paper, train_loss_tuned=self.train_loss_tuned,
                          heldout=self.summary_stats, theorem_conditions=self.theorem_conditions,
                          skipped_steps=self.skipped_steps, config=self.config))

    def gains_table(self) -> dict:
        rows = [[g, self.paper_gains[g], self.tuned_gains[g]] for g in self.gains]
        return {"columns": ["gain", "paper", "tuned"], "rows": rows}

    def heldout_table(self) -> dict:
        s = self.summary_stats
        cols = ["statistic", "paper", "tuned"]
        rows = [[k, s["paper"][k], s["tuned"][k]] for k in s["paper"]]
        return {"columns": cols, "rows": rows}


def _with_gains(p: Params, gains, theta):
    return p.replace(**{g: jnp.exp(theta[i]) for i, g in enumerate(gains)})


def _agg(costs, objective, temperature):
    if objective == "mean":
        return jnp.mean(costs)
    # soft-max: T log mean exp(c / T)
    return temperature * (jax.nn.logsumexp(costs / temperature) - jnp.log(costs.shape[0]))


def _batch_costs(theta, batch, ctx, w, *, gains, cfg):
    def one(p):
        m = ob._rollout(_with_gains(p, gains, theta), ctx, cfg)
        return ob.cost(m, w), m

    return jax.vmap(one)(batch)


def _optimiser(lr):
    return optax.apply_if_finite(optax.adam(lr), max_consecutive_errors=10**9)


def _loss_fn(batch, ctx, w, temperature, gains, cfg, objective):
    def loss(theta):
        c, _ = _batch_costs(theta, batch, ctx, w, gains=gains, cfg=cfg)
        return _agg(c, objective, temperature)

    return loss


def _opt_init(theta0, lr):
    """The optimiser's carry before the first step: theta, optimiser state, best loss and theta."""
    return (theta0, _optimiser(lr).init(theta0), jnp.asarray(jnp.inf, theta0.dtype), theta0)


def _opt_scan(carry, lo, hi, lr, batch, ctx, w, temperature, gains, cfg, objective, n_iters):
    """n_iters projected Adam steps: (carry, per-iteration (training loss, skipped))."""
    opt = _optimiser(lr)
    vg = jax.value_and_grad(_loss_fn(batch, ctx, w, temperature, gains, cfg, objective))

    def body(carry, _):
        theta, state, best_l, best_t = carry
        l, g = vg(theta)
        ok = jnp.isfinite(l) & jnp.all(jnp.isfinite(g))
        better = ok & (l < best_l)
        best_l = jnp.where(better, l, best_l)
        best_t = jnp.where(better, theta, best_t)
        upd, state = opt.update(g, state, theta)
        theta = jnp.clip(optax.apply_updates(theta, upd), lo, hi)  # projection onto the bounds
        return (theta, state, best_l, best_t), (l, ~ok)

    return jax.lax.scan(body, carry, None, length=n_iters)


def _opt_finish(carry, batch, ctx, w, temperature, gains, cfg, objective):
    """The last iterate's loss, kept if it is the lowest: (theta, its training loss)."""
    theta, _, best_l, best_t = carry
    l_final = _loss_fn(batch, ctx, w, temperature, gains, cfg, objective)(theta)
    take = jnp.isfinite(l_final) & (l_final < best_l)
    return jnp.where(take, theta, best_t), jnp.where(take, l_final, best_l)


@functools.partial(jax.jit, static_argnames=("gains", "cfg", "objective", "n_iters"))
def _optimise(theta0, lo, hi, lr, batch, ctx, w, temperature, *, gains, cfg, objective, n_iters):
    """The whole optimisation in one compiled program (run_tuning runs the same steps in parts,
    ``_opt_part``, to report progress between them)."""
    carry, (hist, bad) = _opt_scan(_opt_init(theta0, lr), lo, hi, lr, batch, ctx, w, temperature, gains, cfg,
                                   objective, n_iters)
    return (*_opt_finish(carry, batch, ctx, w, temperature, gains, cfg, objective), hist, bad)


@functools.partial(jax.jit, static_argnames=("gains", "cfg", "objective", "n_iters"))
def _opt_part(carry, lo, hi, lr, batch, ctx, w, temperature, *, gains, cfg, objective, n_iters):
    return _opt_scan(carry, lo, hi, lr, batch, ctx, w, temperature, gains, cfg, objective, n_iters)


@functools.partial(jax.jit, static_argnames=("gains", "cfg", "objective"))
def _opt_end(carry, batch, ctx, w, temperature, *, gains, cfg, objective):
    return _opt_finish(carry, batch, ctx, w, temperature, gains, cfg, objective)


def _run_optimise(theta0, lo, hi, lr, batch, ctx, w, temperature, *, gains, cfg, objective, n_iters, bar):
    """``_optimise`` in parts of equal length (quavjax.mc.progress.part_length), bar fed one part at a
    time (iterations)."""
    L = part_length(n_iters)
    carry = _opt_init(theta0, lr)
    hists, bads = [], []
    for j in range(n_iters // L):
        carry, (h, b) = _opt_part(carry, lo, hi, lr, batch, ctx, w, temperature, gains=gains, cfg=cfg,
                                  objective=objective, n_iters=L)
        hists.append(h)
        bads.append(b)
        if bar.enabled:
            jax.block_until_ready(carry)
        (bar.warm if j == 0 else bar.update)(L)
    theta, best_l = _opt_end(carry, batch, ctx, w, temperature, gains=gains, cfg=cfg, objective=objective)
    return theta, best_l, jnp.concatenate(hists), jnp.concatenate(bads)


@functools.partial(jax.jit, static_argnames=("gains", "cfg", "objective"))
def _evaluate(theta, batch, ctx, w, temperature, *, gains, cfg, objective):
    c, m = _batch_costs(theta, batch, ctx, w, gains=gains, cfg=cfg)
    return c, m, _agg(c, objective, temperature)


def _stats(c: np.ndarray) -> dict:
    fin = c[np.isfinite(c)]
    if fin.size == 0:
        return dict(mean=float("nan"), median=float("nan"), p90=float("nan"), max=float("nan"), n_nonfinite=int(c.size))
    return dict(mean=float(fin.mean()), median=float(np.median(fin)), p90=float(np.percentile(fin, 90)),
                max=float(fin.max()), n_nonfinite=int(c.size - fin.size))


@dataclasses.dataclass(frozen=True)
class Training:
    """How run_tuning trains (each field checked when the tuning starts).

    objective ("mean" | "softmax") and temperature (the softmax's): the cost over
    the training batch; n_train, n_test: training and held-out sample counts; test_seed: the
    held-out set's seed (default: seed + 1); n_iters, lr: the Adam iterations and step.
    """

    objective: str = "mean"
    temperature: float = 0.1
    n_train: int = 32
    n_test: int = 256
    test_seed: Optional[int] = None
    n_iters: int = 60
    lr: float = 0.05


# the ClosedLoop / RK4 fields run_tuning takes by name (besides loop= and solver=)
_FLAT = ("model", "law", "reference", "basis", "disturbance", "dt")


@flat_keywords(_FLAT + option_fields(Training))
def run_tuning(
    params: Optional[Params] = None,
    *,
    box: Optional[dict] = None,
    gains: Sequence[str] = ("kappa1", "kappa2", "gamma", "beta"),
    bounds: Optional[dict] = None,
    seed: int = 0,
    train: Optional[Training] = None,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    t_final: float = 5.0,
    thrust_limit: float = 20.0,
    tilt_limit: float = 1.0,
    weights: Optional[dict] = None,
    progress=None,
    **flat,
) -> TuningResult:
    """Tune `gains` (Params field names, default the position loop's kappa1, kappa2, gamma, beta;
    the full model's attitude gains can be added by name) over the uncertainty `box` (default:
    K in [0, 1]^3, m in [0.4, 0.6], p0 in [0, 0.6]^3, v0 in [0, 1]^3). Reports the tuned gains
    against the base (paper's) gains on a held-out set drawn from test_seed (default seed + 1).
    progress: a line on stderr over the optimisation (iterations/s, ETA), then over the held-out
    runs (samples/s); None (default) when stderr is a terminal, True forced, False off
    (quavjax.mc.progress). The optimisation runs in parts of equal length between which the
    line is updated; no result depends on it.
    train: a Training (objective, sample counts, iterations; or its fields by name: n_iters=...).
    loop, solver: a quavjax.ClosedLoop and an RK4 (default dt = 0.01; or their fields by name)."""
    train = take_group("run_tuning", Training, train, flat)
    objective, temperature, n_iters, lr = train.objective, train.temperature, train.n_iters, train.lr
    n_train, n_test, test_seed = train.n_train, train.n_test, train.test_seed
    loop, solver = loop_and_solver("run_tuning", flat, loop, solver, dt=1e-2, compensated=False,
                                   takes=_FLAT)
    model, law, reference, basis, disturbance = (loop.model, loop.law, loop.reference, loop.basis, loop.disturbance)
    dt = solver.dt
    check_choice("objective", objective, OBJECTIVES)
    gains = tuple(gains)
    if not gains:
        raise ValueError("gains must name at least one Params field")
    bad = [g for g in gains if g not in field_names()]
    if bad:
        raise ValueError(f"gains: Params has no field(s) {bad}; fields are {list(field_names())}")
    if len(set(gains)) != len(gains):
        raise ValueError(f"gains has duplicates: {list(gains)}")
    for name, v, lo in (("n_train", n_train, 2), ("n_test", n_test, 2), ("n_iters", n_iters, 1)):
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    progress_enabled(progress)  # refuse a bad value before any work
    test_seed = seed + 1 if test_seed is None else test_seed
    for name, v in (("seed", seed), ("test_seed", test_seed)):
        if not (isinstance(v, (int, np.integer)) and v >= 0):
            raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
    if test_seed == seed:
        raise ValueError("test_seed must differ from seed: the held-out set must not be the training set")
    for name, v in (("temperature", temperature), ("lr", lr)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    base = (params if params is not None else paper_params()).as_arrays()
    bnds = {}
    for g in gains:
        b = (bounds or {}).get(g, DEFAULT_GAIN_BOUNDS.get(g))
        if b is None:
            nominal = float(np.asarray(getattr(base, g)).reshape(-1)[0])
            b = (nominal / 10.0, nominal * 10.0)
        lo_, hi_ = float(b[0]), float(b[1])
        if not (0 < lo_ < hi_ and math.isfinite(hi_)):
            raise ValueError(f"bounds[{g!r}] must be 0 < low < high < inf, got {b!r}")
        if np.asarray(getattr(base, g)).ndim != 0:
            raise ValueError(f"gain {g!r} is a vector field; tune scalar gains only")
        bnds[g] = (lo_, hi_)
    if bounds:
        extra = set(bounds) - set(gains)
        if extra:
            raise ValueError(f"bounds given for {sorted(extra)}, which are not in gains {list(gains)}")
    bx = ob.make_box(box if box is not None else
                     {"K": (0.0, 1.0), "m": (0.4, 0.6), "p0": (0.0, 0.6), "v0": (0.0, 1.0)})
    clash = sorted({f for f, _ in bx.layout} & set(gains))
    if clash:
        raise ValueError(f"{clash} are both tuned gains and uncertain box entries")
    cfg = ob.SimConfig(t_final=t_final, dt=dt, model=model, law=law)
    dspec = ob.resolve_disturbance(disturbance, base, dt)
    ctx = ob.make_context(reference, basis, 0.0, 0.0, thrust_limit, tilt_limit, dspec)
    w = ob.make_weights(**(weights or {}))
    dtype = jnp.result_type(float)

    def draw(s, n):
        z = jax.random.uniform(jax.random.PRNGKey(s), (n, bx.dim), dtype)
        x = bx.from_unit(z)
        return jax.vmap(lambda xi: bx.to_params(base, xi))(x)

    train, test = draw(seed, n_train), draw(test_seed, n_test)
    theta_paper = jnp.log(jnp.stack([jnp.asarray(getattr(base, g), dtype) for g in gains]))
    lo = jnp.log(jnp.asarray([bnds[g][0] for g in gains], dtype))
    hi = jnp.log(jnp.asarray([bnds[g][1] for g in gains], dtype))
    theta0 = jnp.clip(theta_paper, lo, hi)  # start from the paper's gains (projected)
    T = jnp.asarray(temperature, dtype)
    kw = dict(gains=gains, cfg=cfg, objective=objective)
    with make_progress(progress, n_iters, label="tuning", unit="iterations") as bar:
        theta, best_l, hist, badsteps = _run_optimise(theta0, lo, hi, jnp.asarray(lr, dtype), train, ctx, w, T,
                                                      n_iters=n_iters, bar=bar, **kw)
    if bool(jnp.all(theta0 == theta_paper)):
        l_paper = hist[0]  # the first iterate is the paper's point: its training loss is known
    else:
        _, _, l_paper = _evaluate(theta_paper, train, ctx, w, T, **kw)
    with make_progress(progress, 2 * n_test, label="tuning held-out", unit="samples") as bar:
        cp, mp, _ = _evaluate(theta_paper, test, ctx, w, T, **kw)
        cp = np.asarray(cp, float)
        bar.warm(n_test)
        ct, mt, _ = _evaluate(theta, test, ctx, w, T, **kw)
        ct = np.asarray(ct, float)
        bar.update(n_test)
    tuned = {g: float(np.exp(theta[i])) for i, g in enumerate(gains)}
    paper = {g: float(np.asarray(getattr(base, g))) for g in gains}

    def agg_np(c):
        c = c[np.isfinite(c)]
        if objective == "mean" or c.size == 0:
            return float(c.mean()) if c.size else float("nan")
        return float(temperature * (np.log(np.mean(np.exp((c - c.max()) / temperature))) + c.max() / temperature))

    both = np.isfinite(cp) & np.isfinite(ct)
    d = cp[both] - ct[both]
    n_d = int(d.size)
    se = float(d.std(ddof=1) / math.sqrt(n_d)) if n_d > 1 else float("nan")
    sp, st = _stats(cp), _stats(ct)
    sp["objective"], st["objective"] = agg_np(cp), agg_np(ct)
    for mname in _REPORT_METRICS:
        a, b = np.asarray(getattr(mp, mname), float), np.asarray(getattr(mt, mname), float)
        sp[f"mean {mname}"] = float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")
        st[f"mean {mname}"] = float(np.nanmean(b)) if np.isfinite(b).any() else float("nan")
    summary = dict(
        paper=sp, tuned=st,
        paired_mean_improvement=float(d.mean()) if n_d else float("nan"),
        paired_ci95=[float(d.mean() - 1.96 * se), float(d.mean() + 1.96 * se)] if n_d > 1 else [float("nan")] * 2,
        fraction_improved=float((d > 0).mean()) if n_d else float("nan"),
        n_compared=n_d,
        tuned_beats_paper=False,
    )
    # beats: a lower held-out objective, and for the mean objective a paired 95 % CI above zero
    beats = bool(st["objective"] < sp["objective"])
    if objective == "mean":
        beats = beats and n_d > 1 and bool(d.mean() - 1.96 * se > 0)
    summary["tuned_beats_paper"] = beats

    def conds(gs):
        k1 = gs.get("kappa1", float(np.asarray(base.kappa1)))
        k2 = gs.get("kappa2", float(np.asarray(base.kappa2)))
        be = gs.get("beta", float(np.asarray(base.beta)))
        ga = gs.get("gamma", float(np.asarray(base.gamma)))
        return dict(holds=bool(k1 > 0.5 and k2 > 1 and be > 0 and ga > 0), a=float(rate_a(k1, k2, be)))

    config = dict(disturbance=None if dspec is None else {k: getattr(dspec, k) for k in ("n_gust", "noise", "delay")},
                  gains=list(gains), objective=objective, temperature=temperature, n_train=n_train, n_test=n_test,
                  seed=seed, test_seed=test_seed, n_iters=n_iters, lr=lr, t_final=t_final, dt=dt, model=model,
                  law=law, thrust_limit=thrust_limit, tilt_limit=tilt_limit, box=bx.to_dict(),
                  weights=dict(zip(ob.CostWeights._fields, map(float, w))))
    return TuningResult(
        gains=gains, paper_gains=paper, tuned_gains=tuned, bounds=bnds, objective=objective,
        temperature=temperature, history=np.asarray(hist, float), train_loss_paper=float(l_paper),
        train_loss_tuned=float(best_l), test_cost_paper=cp, test_cost_tuned=ct,
        test_metrics_paper={k: np.asarray(getattr(mp, k), float) for k in _REPORT_METRICS},
        test_metrics_tuned={k: np.asarray(getattr(mt, k), float) for k in _REPORT_METRICS},
        summary_stats=summary, theorem_conditions={"paper": conds(paper), "tuned": conds(tuned)},
        skipped_steps=int(np.asarray(badsteps).sum()), config=config,
    )
