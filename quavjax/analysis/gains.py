"""Gain-condition study: are Theorem 1's kappa1 > 1/2, kappa2 > 1 needed, and where does the
loop break?

Theory (docs/equations.md): with the NN term off, U = -kappa2 e2 is a PD law on position. Per axis
the error dynamics of the `intermediary` model are linear,
    d/dt [e1, e2] = [[-k1, 1], [k1 (k - k1), k1 - k2 - k]] [e1, e2] + forcing,   k = K_i / m,
with trace -(k2 + k) and determinant k1 k2: asymptotically stable iff k1 > 0 and
k2 + K_i/m > 0 (Routh-Hurwitz). So for K >= 0 any k1, k2 > 0 is stable, and the theorem's region
is sufficient, not necessary; negative damping K_i < -m k2 destabilises it. The scalar NN term
only adds damping (gamma psi_hat ||varpi||^2 >= 0 while psi_hat >= 0, and psi_hat(0) > 0 keeps
it so). The ideal_attitude model with thrust and tilt limits is outside this analysis.

`run_gain_conditions` draws kappa1, kappa2 (uniform over the given ranges, across and below
the theorem's region), K (per axis), mass and initial conditions, runs the batch through
quavjax.mc.simulate_batch and classifies each run:
  tracks    ultimate ||e1|| (max over t >= (1 - tail) t_final) <= track_tol
  bounded   finite and ultimate ||e1|| <= diverge_e1, but not tracking
  diverged  non-finite / blow-up (engine status != 0), or ultimate ||e1|| > diverge_e1, or
            perturbations grow: growth_rate > rate_tol and growth_rate_late > rate_tol (below), or
            drifting: the tail's max ||e1|| exceeds `growth` times the max over the window
            before it ([1 - 2 tail, 1 - tail) t_final) and track_tol while growth_rate >= -rate_tol
            (a loop whose linearisation decays is rising toward its offset, not growing)
The growth test (issue 13): growth_rate = (1/tau) log rho(Phi(T, t0)), the spectral radius of
the tangent propagator of the integrator's step over [t0, T], t0 = rate_start T, tau = T - t0,
propagated by jvps of the step in the same scan (quavjax.mc.metrics.GrowthRate);
growth_rate_late is the same over the window's second half. It does not see offsets (the gravity
offset, the reference): only how perturbations grow. Limits:
- linear loop (NN off, intermediary): growth_rate is max Re lambda of the RK4 map, i.e. of the
  loop to O(|lambda|^5 dt^4), for any window, and so are its two halves: measured
  |growth_rate - max Re lambda| <= 2e-5 1/s in float32 for windows tau = 1 s to 15 s
  (benchmarks/growth_verdict.py, rounding), so rate_tol = 1e-4 1/s separates every draw with
  max Re lambda > 1e-4 from every one below -1e-4; a draw inside +-1e-4 1/s (e-folding time
  >= 1e4 s) is beyond what the verdict claims to resolve. The horizon sets only the rounding.
- nonlinear loop (NN active, attitude models, limits): the rate is of the trajectory's own
  linearisation over the window; it tends to an attracting equilibrium's max Re lambda once the
  run sits near it, with an error of order log(transient gain) / tau while the run is still
  travelling; a bounded orbit that is not an equilibrium (a limit cycle) has a neutral direction
  and sits at rate ~ 0 +- O(1/tau). Polynomial growth (a fall at terminal speed) has rate ~ 0:
  the size tests above catch it within the horizon, nothing catches it beyond. Measured at
  gamma = 3 on the same 2000 hover draws, against a 150 s run of each: no miss, 3 of the 537
  bounded draws called diverged (still travelling at 30 s, or spiralling out to a bounded orbit),
  22 of the 23 PD-unstable draws the NN holds bounded not called diverged.
growth_rate_norm (the finite-time Lyapunov exponent, (1/tau) log ||Phi||_2) is kept in the table:
>= growth_rate, biased upward by transient (non-normal) amplification, log(cond) / tau.
Default track_tol = 1 m: with gains of order 1 the steady z-offset g/(kappa1 kappa2) of the
gravity term the NN barely cancels (docs/equations.md) is itself about 1 m; the table keeps
ultimate ||e1|| / (g/(kappa1 kappa2)) for that comparison.
Rates per region come with Clopper-Pearson bounds (stats.rate_with_ci, alternative "auto":
each end a one-sided bound at the level; stats.interval_guarantee says what the pair covers).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np

from ..options import RK4, ClosedLoop, field_names, flat_keywords, loop_and_solver, take_group
from .._meta import jsonable
from .. import stats
from ..params import Params, broadcast_batch, paper_params

CLASSES = ("tracks", "bounded", "diverged")

__all__ = ["CLASSES", "GainResult", "linear_prediction", "run_gain_conditions", "run_gain_study", "SCENARIOS"]


@dataclasses.dataclass(frozen=True)
class WindowMaxE1:
    """e1_window_max [m]: max ||e1|| over start_frac * t_final <= t < end_frac * t_final."""

    start_frac: float = 0.5
    end_frac: float = 0.75
    name: str = "e1_window_max"

    def init(self, sig, y, ctx):
        import jax.numpy as jnp

        return jnp.zeros((), sig.e1.dtype)

    def update(self, carry, k, t, sig, y, ctx):
        import jax.numpy as jnp

        k0 = int(round(self.start_frac * ctx.n_steps))
        k1 = int(round(self.end_frac * ctx.n_steps))
        inside = (k >= k0) & (k < k1)
        return jnp.where(inside, jnp.maximum(carry, jnp.sum(sig.e1 * sig.e1)), carry)

    def finalize(self, carry, ctx):
        import jax.numpy as jnp

        return {"e1_window_max": jnp.sqrt(carry)}


def linear_prediction(kappa1, kappa2, K, m):
    """True where the PD error dynamics (NN off, intermediary model) are asymptotically stable
    on every axis: kappa1 > 0 and kappa2 + K_i / m > 0."""
    kappa1 = np.asarray(kappa1, float)
    kappa2 = np.asarray(kappa2, float)
    K = np.asarray(K, float).reshape(kappa1.shape + (3,))
    m = np.asarray(m, float)
    return (kappa1 > 0) & np.all(kappa2[..., None] + K / m[..., None] > 0, axis=-1)


def _range(name, r, positive=False):
    try:
        lo, hi = (float(x) for x in r)
    except Exception:
        raise ValueError(f"{name} must be a pair (low, high), got {r!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi >= lo):
        raise ValueError(f"{name} must be finite with low <= high, got {r!r}")
    if positive and lo <= 0:
        raise ValueError(f"{name} must lie in (0, inf), got {r!r}")
    return lo, hi


@dataclasses.dataclass
class GainResult:
    """One scenario: per-sample table (dict of NumPy arrays) and its settings."""

    name: str
    config: dict
    table: dict
    level: float = 0.95

    @property
    def n(self) -> int:
        return int(self.table["kappa1"].shape[0])

    def region_masks(self) -> dict:
        t = self.table
        inside = (t["kappa1"] > 0.5) & (t["kappa2"] > 1.0)
        return {"theorem region (k1 > 1/2, k2 > 1)": inside, "outside the theorem region": ~inside,
                "PD-stable by the linear test": t["linear_stable"], "PD-unstable by the linear test": ~t["linear_stable"]}

    def rates(self) -> dict:
        out = {}
        cls = self.table["cls"]
        for region, mask in self.region_masks().items():
            if mask.sum() == 0:
                out[region] = {"n": 0}
                continue
            out[region] = {c: stats.rate_with_ci(cls == c, self.level, valid=mask) for c in CLASSES}
            out[region]["n"] = int(mask.sum())
        pred = self.table["linear_stable"]
        stable_emp = cls != "diverged"
        out["linear test agrees"] = stats.rate_with_ci(pred == stable_emp, self.level)
        return out

    def verdicts(self) -> list:
        t = self.table
        cls = t["cls"]
        v = []
        r = self.rates()
        ins = r["theorem region (k1 > 1/2, k2 > 1)"]
        outs = r["outside the theorem region"]
        if ins.get("n"):
            v.append(f"[{self.name}] inside the theorem's region: "
                     + stats.describe_rate(ins["diverged"], "runs diverged") + "; "
                     + stats.describe_rate(ins["tracks"], f"runs track within {self.config['track_tol']} m"))
        if outs.get("n"):
            v.append(f"[{self.name}] outside the theorem's region: "
                     + stats.describe_rate(outs["diverged"], "runs diverged") + "; "
                     + stats.describe_rate(outs["tracks"], f"runs track within {self.config['track_tol']} m"))
        kpos = np.all(t["K"] >= 0, axis=-1)
        below = ~((t["kappa1"] > 0.5) & (t["kappa2"] > 1.0)) & kpos
        if below.sum():
            rr = stats.rate_with_ci(cls[below] == "diverged", self.level)
            claim = "holds" if rr["k"] == 0 else "FAILS"
            v.append(f"[{self.name}] 'PD law stable for any kappa > 0 when K >= 0' {claim} here: among "
                     f"{rr['n']} runs with K >= 0 outside the theorem's region, "
                     + stats.describe_rate(rr, "diverged"))
        nd = cls != "diverged"
        if nd.any():
            q = np.percentile(t["ult_over_offset"][nd], [5, 50, 95])
            v.append(f"[{self.name}] non-diverged runs: ultimate ||e1|| / (g/(kappa1 kappa2)) = {q[1]:.3g} at the "
                     f"median (5-95 %: {q[0]:.3g} .. {q[2]:.3g}; n = {int(nd.sum())}): the gravity offset sets the "
                     "tracking error at these gains")
        d = cls == "diverged"
        if d.any():
            T = self.config["t_final"]
            fell = d & (t["time_uz_nonpos"] >= 0.5 * T)
            size = (t["status"] != 0) | ~(t["ultimate_e1"] <= self.config["diverge_e1"])
            v.append(f"[{self.name}] of the {int(d.sum())} diverged runs, {int(fell.sum())} requested Uz <= 0 "
                     f"(no upward thrust) for more than half the run; {int((d & ~size & t['rate_grows']).sum())} "
                     f"were flagged by the growth rate of perturbations (> {self.config['rate_tol']:g} 1/s) and "
                     f"{int((d & ~size & ~t['rate_grows'] & t['growing']).sum())} by drift rather than by size")
        dis = (t["linear_stable"] != (cls != "diverged"))
        v.append(f"[{self.name}] the linear PD test (k2 + K/m > 0) disagrees with the simulation in "
                 f"{int(dis.sum())}/{self.n} runs ({int((dis & t['linear_stable']).sum())} predicted stable but "
                 f"diverged, {int((dis & ~t['linear_stable']).sum())} predicted unstable but not diverged "
                 f"within {self.config['t_final']} s)")
        return v

    def summary(self) -> dict:
        t = self.table
        counts = {c: int((t["cls"] == c).sum()) for c in CLASSES}
        return {"name": self.name, "n": self.n, "config": self.config, "counts": counts,
                "rates": jsonable(self.rates()), "verdicts": self.verdicts()}


@dataclasses.dataclass(frozen=True)
class GainDraws:
    """What run_gain_conditions draws (NumPy default_rng(seed)): kappa1 ~ U(kappa1_range), kappa2 ~
    U(kappa2_range), K_i ~ U(K_range) per axis, m ~ U(mass_range), p0 = base p0 + U(-p0_spread,
    p0_spread)^3, v0 likewise. draws: optional dict replacing some of these draws by given values
    (kappa1, kappa2, m: shape (n,); K, p0, v0: (n, 3)), e.g. to re-run one reported draw; the
    others are drawn as without it."""

    kappa1_range: tuple = (0.05, 3.0)
    kappa2_range: tuple = (0.05, 4.0)
    K_range: tuple = (0.0, 1.0)
    mass_range: tuple = (0.3, 1.0)
    p0_spread: float = 1.0
    v0_spread: float = 1.0
    draws: Optional[dict] = None


@dataclasses.dataclass(frozen=True)
class Classify:
    """How each run is classified (module doc): track_tol [m] (tracking), diverge_e1 [m], growth,
    tail (the window's fraction), rate_tol [1/s] and rate_start (the growth test: diverged if the
    growth rate of perturbations over [rate_start t_final, t_final] exceeds rate_tol)."""

    track_tol: float = 1.0
    diverge_e1: float = 1e3
    growth: float = 2.0
    tail: float = 0.25
    rate_tol: float = 1e-4
    rate_start: float = 0.5


# the ClosedLoop / RK4 fields run_gain_conditions takes by name (besides loop= and solver=)
_FLAT = ("model", "law", "reference", "basis", "dt")
_DT, _T_FINAL = 5e-3, 20.0  # its default step and horizon


@flat_keywords(_FLAT + field_names(GainDraws, Classify))
def run_gain_conditions(
    n: int = 512,
    seed: int = 0,
    *,
    draw: Optional[GainDraws] = None,
    classify: Optional[Classify] = None,
    thrust_to_weight: float = math.inf,
    tilt_max: float = math.inf,
    base: Optional[Params] = None,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    t_final: float = _T_FINAL,
    level: float = 0.95,
    name: Optional[str] = None,
    chunk_size: Optional[int] = None,
    progress=None,
    **flat,
) -> GainResult:
    """Sample gains across and below Theorem 1's region and classify each run (module doc).

    draw: a GainDraws (the ranges drawn from, optional given draws); classify: a Classify (the
    tolerances of the classes); or their fields by name (kappa1_range=..., track_tol=...).
    thrust_to_weight: thrust_max = ratio * m * g (ideal_attitude only; inf = none); tilt_max
    [rad]. Everything else from `base` (default: the paper's values). loop, solver: a
    quavjax.ClosedLoop and an RK4 (default dt = 5e-3; or their fields by name).
    progress: a line on stderr over the batch's chunks (samples/s, sample-steps/s, ETA); None
    (default) when stderr is a terminal, True forced, False off, or a quavjax.mc.progress.Progress
    to count into (run_gain_study: one line over all scenarios).
    """
    draw = take_group("run_gain_conditions", GainDraws, draw, flat)
    classify = take_group("run_gain_conditions", Classify, classify, flat)
    kappa1_range, kappa2_range, K_range = draw.kappa1_range, draw.kappa2_range, draw.K_range
    mass_range, p0_spread, v0_spread, draws = draw.mass_range, draw.p0_spread, draw.v0_spread, draw.draws
    track_tol, diverge_e1, growth, tail = classify.track_tol, classify.diverge_e1, classify.growth, classify.tail
    rate_tol, rate_start = classify.rate_tol, classify.rate_start
    loop, solver = loop_and_solver("run_gain_conditions", flat, loop, solver, dt=_DT, compensated=False,
                                   takes=_FLAT)
    model, law, reference, basis = (loop.model, loop.law, loop.reference, loop.basis)
    dt = solver.dt
    from ..mc.engine import simulate_batch
    from ..mc.progress import chunk_feed, make_progress, progress_enabled
    from ..sim import steps_for
    from .. import disturbance as dist_mod
    from ..mc.metrics import FinalE1, GrowthRate, MaxAdapt, MaxE1, MaxNN, TimeUzNonpos, UltimateE1

    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    k1r = _range("kappa1_range", kappa1_range, positive=True)
    k2r = _range("kappa2_range", kappa2_range, positive=True)
    Kr = _range("K_range", K_range)
    mr = _range("mass_range", mass_range, positive=True)
    for nm, v in (("p0_spread", p0_spread), ("v0_spread", v0_spread)):
        if not (v >= 0 and math.isfinite(v)):
            raise ValueError(f"{nm} must be finite and >= 0, got {v}")
    if not (thrust_to_weight > 1.0):
        raise ValueError(f"thrust_to_weight must be > 1 (or inf), got {thrust_to_weight}")
    if not (tilt_max > 0):
        raise ValueError(f"tilt_max must be > 0 (or inf), got {tilt_max}")
    if (math.isfinite(thrust_to_weight) or math.isfinite(tilt_max)) and model == "intermediary":
        raise ValueError("thrust_to_weight / tilt_max act only in model='ideal_attitude'")
    if not (track_tol > 0 and diverge_e1 > track_tol):
        raise ValueError(f"need 0 < track_tol < diverge_e1, got {track_tol}, {diverge_e1}")
    if not (0 < tail < 0.5):
        raise ValueError(f"tail must lie in (0, 0.5), got {tail}")
    if not (growth > 1):
        raise ValueError(f"growth must be > 1, got {growth}")
    if not (rate_tol >= 0 and math.isfinite(rate_tol)):
        raise ValueError(f"rate_tol must be finite and >= 0, got {rate_tol}")
    if not (0 <= rate_start < 1):
        raise ValueError(f"rate_start must lie in [0, 1), got {rate_start}")
    progress_enabled(progress)  # refuse a bad value before any work

    rng = np.random.default_rng(seed)
    k1 = rng.uniform(*k1r, n)
    k2 = rng.uniform(*k2r, n)
    K = rng.uniform(*Kr, (n, 3))
    m = rng.uniform(*mr, n)
    base = (base or paper_params())
    p0 = np.asarray(base.p0, float) + rng.uniform(-p0_spread, p0_spread, (n, 3))
    v0 = np.asarray(base.v0, float) + rng.uniform(-v0_spread, v0_spread, (n, 3))
    if draws:
        given = dict(kappa1=k1, kappa2=k2, K=K, m=m, p0=p0, v0=v0)
        for key, val in draws.items():
            if key not in given:
                raise ValueError(f"draws: unknown key {key!r}; known: {sorted(given)}")
            val = np.asarray(val, float)
            if val.shape != given[key].shape:
                raise ValueError(f"draws[{key!r}] must have shape {given[key].shape}, got {val.shape}")
            given[key] = val
        k1, k2, K, m, p0, v0 = (given[k] for k in ("kappa1", "kappa2", "K", "m", "p0", "v0"))
    g = float(np.asarray(base.g))
    pb = broadcast_batch(base, n)
    pb = pb.replace(kappa1=k1, kappa2=k2, K=K, m=m, p0=p0, v0=v0,
                    thrust_max=np.full(n, thrust_to_weight) * m * g, tilt_max=np.full(n, float(tilt_max)))
    # the growth metric steps the engine's own closed loop: same reference, basis, disturbance
    spec = dist_mod.spec_for(pb, dt)
    rate_metric = GrowthRate.for_run(model=model, law=law, reference=reference, basis=basis, disturbance=spec,
                                     start_frac=rate_start)
    with make_progress(progress, n, label="gain_conditions" + (f" {name}" if name else ""),
                       n_steps=steps_for(t_final, dt)) as bar:
        res = simulate_batch(pb, t_final=t_final, dt=dt, model=model, law=law, reference=reference, basis=basis,
                             disturbance=spec,
                             metrics=[MaxE1(), FinalE1(), UltimateE1(fraction=tail), MaxAdapt(), MaxNN(),
                                      TimeUzNonpos(), WindowMaxE1(1.0 - 2.0 * tail, 1.0 - tail), rate_metric],
                             progress=False, chunk_size=chunk_size, on_chunk=chunk_feed(bar, n))
    t = res.table
    status = np.asarray(t["status"])
    ult = np.asarray(t["ultimate_e1"], float)
    win = np.asarray(t["e1_window_max"], float)
    rate = np.asarray(t["growth_rate"], float)
    mism = np.asarray(t["growth_step_mismatch"], float)
    # another model / law / setup shows as O(dt) relative differences; rounding and XLA's fusion
    # choices as 1e-9 (float64) .. 1e-5 (float32)
    if np.any((status == 0) & ~(mism <= 1e-4)):
        raise RuntimeError(f"run_gain_conditions: the growth metric's step disagrees with the engine's "
                           f"(max relative mismatch {np.nanmax(mism):.3g}); its rate would be of another loop")
    late = np.asarray(t["growth_rate_late"], float)
    # growth over the window that persists into its second half (for a linear loop the two are
    # the same number; a nonlinear run whose late propagator contracts is settling)
    rate_grows = (status == 0) & (rate > rate_tol) & ~(late <= rate_tol)
    # the 2x size test only where the linearisation along the run does not decay (a drift, a
    # fall: rate ~ 0); a decaying loop that rises toward its offset is not growing
    growing = (ult > growth * win) & (ult > track_tol) & ~(rate < -rate_tol)
    diverged = (status != 0) | ~np.isfinite(ult) | (ult > diverge_e1) | growing | rate_grows
    tracks = ~diverged & (ult <= track_tol)
    cls = np.where(diverged, "diverged", np.where(tracks, "tracks", "bounded"))
    table = dict(kappa1=k1, kappa2=k2, K=K, m=m, p0=p0, v0=v0, cls=cls, status=status,
                 ultimate_e1=ult, max_e1=np.asarray(t["max_e1"], float), final_e1=np.asarray(t["final_e1"], float),
                 max_adapt=np.asarray(t["max_adapt"], float), max_nn=np.asarray(t["max_nn"], float),
                 time_uz_nonpos=np.asarray(t["time_uz_nonpos"], float),
                 linear_stable=linear_prediction(k1, k2, K, m),
                 z_offset_pred=g / (k1 * k2), ult_over_offset=ult / (g / (k1 * k2)),
                 e1_window_max=win, growing=growing, growth_rate=rate,
                 growth_rate_norm=np.asarray(t["growth_rate_norm"], float),
                 growth_window=np.asarray(t["growth_window"], float),
                 growth_flow_rate=np.asarray(t["growth_flow_rate"], float),
                 growth_rate_early=np.asarray(t["growth_rate_early"], float),
                 growth_rate_late=np.asarray(t["growth_rate_late"], float), rate_grows=rate_grows)
    config = dict(n=n, seed=seed, kappa1_range=k1r, kappa2_range=k2r, K_range=Kr, mass_range=mr,
                  p0_spread=p0_spread, v0_spread=v0_spread, model=model, law=law,
                  thrust_to_weight=thrust_to_weight if math.isfinite(thrust_to_weight) else "inf",
                  tilt_max=tilt_max if math.isfinite(tilt_max) else "inf", t_final=t_final, dt=dt,
                  track_tol=track_tol, diverge_e1=diverge_e1, growth=growth, tail=tail, rate_tol=rate_tol,
                  rate_start=rate_start, level=level)
    nm = name or (f"{model}, K in [{Kr[0]:g}, {Kr[1]:g}]"
                  + (f", T/W {thrust_to_weight:g}" if math.isfinite(thrust_to_weight) else "")
                  + (f", tilt <= {tilt_max:.2g} rad" if math.isfinite(tilt_max) else ""))
    return GainResult(nm, config, table, level)


SCENARIOS = {
    "pd_nonneg_damping": dict(model="intermediary", K_range=(0.0, 1.0)),
    "negative_damping": dict(model="intermediary", K_range=(-3.0, 0.0)),
    "ideal_attitude_limits": dict(model="ideal_attitude", K_range=(0.0, 1.0), thrust_to_weight=2.0, tilt_max=0.6),
}


def run_gain_study(n: int = 512, seed: int = 0, scenarios=None, progress=None, **kw) -> list:
    """The three scenarios of the issue (SCENARIOS), each a GainResult, same draws per seed.
    progress: one line over all scenarios' samples (run_gain_conditions)."""
    import dataclasses

    from ..mc.progress import make_progress
    from ..sim import steps_for

    scenarios = SCENARIOS if scenarios is None else scenarios
    out = []
    dt = kw["solver"].dt if kw.get("solver") is not None else kw.get("dt", _DT)
    n_steps = steps_for(kw.get("t_final", _T_FINAL), dt)
    with make_progress(progress, n * len(scenarios), label="gain_conditions", n_steps=n_steps) as bar:
        for name, sc in scenarios.items():
            args = dict(kw)
            sc = dict(sc)
            if args.get("loop") is not None and "model" in sc:  # the scenario's model, in the given loop
                args["loop"] = dataclasses.replace(args["loop"], model=sc.pop("model"))
            args.update(sc)
            out.append(run_gain_conditions(n, seed, name=name, progress=bar, **args))
    return out
