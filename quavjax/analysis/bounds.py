"""Theorem 1 held against simulation, sample by sample: the SGUUB constants and the bound.

Per sample (docs/equations.md, (3.12)-(3.27)):
  a  = min{2 kappa1 - 1, 2 kappa2 - 2, beta}                       (3.26)  no bound if a <= 0
  f(chi) = -(1/m) K v - g e3 - d alpha_e/dt (+ wind)              (3.12), chi = [v, d alpha_e/dt]
  eps(chi) = f(chi) - Psi^T varpi(chi) on a compact set Omega      (3.13)
  psi* = ||Psi||_F^2,  c = (beta/2) psi*^2 + 1/2 sup_Omega ||eps||^2 + 1/gamma     (3.26)
  L2(t) <= e^{-a t} L2(0) + (c/a)(1 - e^{-a t})                    (3.27)

Omega: "visited" (the NN inputs chi the sample's own run visits: the a-posteriori check) or a
user box dict(low=..., high=..., n_points=..., seed=...) sampled uniformly.
Psi, three choices, all reported: "zero" (Psi = 0), "ridge" (regularised least squares), and
"min_c" (the Psi minimising c itself: optax Adam on a smooth p-norm surrogate of the sup,
the iterate with the smallest EXACT c kept, started from the better of zero and ridge).

Two passes over each run, no stored trajectory in either:
  pass 1 (ChiCollector): chi decimated every `omega_every` steps -> the fits of Psi.
  pass 2 (BoundMetric): streaming in the scan carry, per Psi choice: L2(t); dL2/dt exactly by
    forward-mode differentiation (jax.jvp) along the state rate of quavjax.sim.signals_and_rate;
    the largest r(t) = dL2/dt + a L2 (the inequality (3.26) holds at every step iff
    max r <= c); the smallest c for which the envelope holds, c_env_needed =
    max_{t>0} (L2(t) - e^{-at} L2(0)) / ((1 - e^{-at})/a) (the envelope holds iff
    c_env_needed <= c); the exact sup ||eps||^2 over EVERY integration step (so with
    Omega = visited, c rests on all visited points, not only the decimated ones); the largest
    L2/envelope after t = 0 and when; L2 and ||e1|| over the tail of the run.
The inequality is checked pointwise at the integrator's states, where it is an identity
of the closed-loop equations (not of the integrator), so the tolerance only covers roundoff
(`ineq_rtol`, default 1e4 * machine epsilon relative to the size of the terms).
A violation is a counterexample: its sample is recorded and its trace re-simulated and kept.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..options import RK4, ClosedLoop, field_names as option_fields, flat_keywords, loop_and_solver, take_group
from .._meta import jsonable
from .. import basis as rbf
from .. import controller, plant, theory
from .. import stats
from ..params import Params, field_names, paper_params
from ..kernel import simulate
from ..sim import Setup, check_choice, make_setup, signals_and_rate, steps_for

PSI_CHOICES = ("zero", "ridge", "min_c")

__all__ = [
    "PSI_CHOICES",
    "f_target",
    "c_exact",
    "fit_ridge",
    "fit_min_c",
    "ChiCollector",
    "BoundMetric",
    "BoundExtras",
    "Ctx",
    "run_metrics",
    "BoundCheckResult",
    "run_bound_check",
]


# ----------------------------------------------------------------------------- the NN target


def f_target(chi, params):
    """f(chi) = -(1/m) K v - g e3 - d alpha_e/dt + wind   (3.12); chi = [v, d alpha_e/dt] (3.13).

    The plant's wind (a constant acceleration, zero in the paper) is part of the unknown f.
    """
    v, dalpha = chi[..., :3], chi[..., 3:]
    e3 = jnp.array([0.0, 0.0, 1.0], dtype=chi.dtype)
    return -params.K * v / params.m - params.g * e3 - dalpha + params.wind


def _phi_F(chis, params, basis):
    """Features (n, P) and targets (n, 3) at the points chis (n, 6) for one sample."""
    phi = jax.vmap(lambda x: rbf.features(basis, x))(chis)
    F = jax.vmap(lambda x: f_target(x, params))(chis)
    return phi, F


def c_exact(Psi, phi, F, beta, gamma, mask=None):
    """(c, psi*, sup ||eps||) for one Psi (P, 3) at points (phi (n,P), F (n,3))   (3.26).

    mask (n,): points that count (the collected ones); sup over those only.
    Psi = None means Psi = 0 (eps = f).
    """
    if Psi is None:
        Psi = jnp.zeros((phi.shape[1], F.shape[1]), phi.dtype)
        eps2 = jnp.sum(F * F, axis=-1)
    else:
        eps2 = jnp.sum((F - phi @ Psi) ** 2, axis=-1)
    if mask is not None:
        eps2 = jnp.where(mask, eps2, 0.0)
    sup2 = jnp.max(eps2)
    psi_star = jnp.sum(Psi * Psi)
    return theory.constant_c(psi_star, jnp.sqrt(sup2), beta, gamma), psi_star, jnp.sqrt(sup2)


def fit_ridge(phi, F, ridge, mask=None):
    """argmin_Psi mean_j ||F_j - Psi^T phi_j||^2 + ridge ||Psi||_F^2 (per-point ridge)."""
    w = jnp.ones(phi.shape[0], phi.dtype) if mask is None else mask.astype(phi.dtype)
    n = jnp.maximum(jnp.sum(w), 1.0)
    G = (phi * w[:, None]).T @ phi / n
    B = (phi * w[:, None]).T @ F / n
    P = phi.shape[1]
    return jnp.linalg.solve(G + ridge * jnp.eye(P, dtype=phi.dtype), B)


def fit_min_c(phi, F, beta, gamma, Psi_start, *, mask=None, steps=400, p_start=8.0, p_end=512.0, lr_frac=0.02):
    """The Psi that minimises c(Psi) = (beta/2)||Psi||^4 + 1/2 sup ||eps||^2 + 1/gamma.

    c is convex but nonsmooth (the sup); Adam minimises the smooth surrogate with the sup
    replaced by a p-norm of the ||eps_j||^2 (p raised geometrically from p_start to p_end),
    and the iterate with the smallest EXACT c (true max) is returned. The Adam step is scaled
    to the radius (2 c(Psi_start)/beta)^(1/4) beyond which (beta/2)||Psi||^4 alone exceeds
    the starting c. Returns (Psi, c).
    """
    import optax

    w = jnp.ones(phi.shape[0], bool) if mask is None else mask

    def exact(Psi):
        return c_exact(Psi, phi, F, beta, gamma, w)[0]

    def surrogate(Psi, p):
        eps2 = jnp.sum((F - phi @ Psi) ** 2, axis=-1)
        s = jax.lax.stop_gradient(jnp.max(jnp.where(w, eps2, 0.0))) + 1e-30
        logs = jnp.where(w, p * jnp.log(eps2 / s + 1e-300), -jnp.inf)
        n = jnp.sum(w)
        pnorm = s * jnp.exp((jax.scipy.special.logsumexp(logs) - jnp.log(n)) / p)
        return 0.5 * beta * jnp.sum(Psi * Psi) ** 2 + 0.5 * pnorm

    c0 = exact(Psi_start)
    radius = (2.0 * c0 / beta) ** 0.25
    opt = optax.adam(1.0)
    state0 = opt.init(Psi_start)
    ratio = (p_end / p_start) ** (1.0 / max(steps - 1, 1))

    def body(carry, i):
        Psi, st, best, best_c = carry
        p = p_start * ratio**i
        g = jax.grad(surrogate)(Psi, p)
        upd, st = opt.update(g, st, Psi)
        lr = lr_frac * radius * (1.0 - 0.9 * i / steps)
        Psi = Psi + lr * upd
        ci = exact(Psi)
        better = ci < best_c
        best = jnp.where(better, Psi, best)
        best_c = jnp.where(better, ci, best_c)
        return (Psi, st, best, best_c), None

    (_, _, best, best_c), _ = jax.lax.scan(
        body, (Psi_start, state0, Psi_start, c0), jnp.arange(steps, dtype=phi.dtype)
    )
    return best, best_c


# ----------------------------------------------------------------------------- streaming metrics


from ..mc.metrics import Ctx  # noqa: E402  (the Metric protocol's context)


@dataclasses.dataclass(frozen=True)
class ChiCollector:
    """Pass 1: chi every `every` steps (k = 0, every, 2 every, ...), n_steps // every + 1 rows."""

    every: int
    n_keep: int
    name: str = "chi"

    def init(self, sig, y, ctx):
        return jnp.zeros((self.n_keep, 6), sig.chi.dtype)

    def update(self, carry, k, t, sig, y, ctx):
        idx = jnp.minimum(k // self.every, self.n_keep - 1)
        row = jnp.where(k % self.every == 0, sig.chi, carry[idx])
        return jax.lax.dynamic_update_slice(carry, row[None], (idx, jnp.zeros_like(idx)))

    def finalize(self, carry, ctx):
        return {"chi": carry}


class BoundExtras(NamedTuple):
    """Per-sample inputs of BoundMetric (vmapped with the batch). C = number of Psi choices."""

    setup: Setup  # reference, basis (psi_star there unused); must equal the run's setup
    a: jnp.ndarray  # ()
    psi_star: jnp.ndarray  # (C,)
    Psi: jnp.ndarray  # (C, P, 3)
    c_env: jnp.ndarray  # (C,) c used for the running L2/envelope ratio (from pass 1)
    box_low: jnp.ndarray  # (6,) Omega box (-inf for "visited")
    box_high: jnp.ndarray  # (6,)


class _BoundCarry(NamedTuple):
    L2_0: Any
    L2_last: Any
    max_ratio: Any
    t_max_ratio: Any
    c_env_needed: Any  # max_{t>0} (L2 - e^{-at} L2_0) / ((1 - e^{-at})/a)
    t_c_env_needed: Any
    scale_env: Any  # roundoff scale of c_env_needed at its max
    max_r: Any  # max dL2/dt + a L2 over steps inside Omega
    t_max_r: Any
    scale_r: Any  # size of the terms at that max (for the roundoff tolerance)
    max_r_all: Any  # same over all steps
    max_local: Any  # max of r - [(beta/2)psi*^2 + 1/2||eps(chi_t)||^2 + 1/gamma] (must be <= 0)
    t_max_local: Any
    scale_local: Any
    sup_eps2: Any  # sup ||eps||^2 over the steps inside Omega
    t_sup_eps: Any
    n_env_viol: Any  # steps with L2 > envelope(c_env)
    n_ineq_viol: Any  # steps with r > c_env (inside Omega)
    n_outside: Any
    tail_max_L2: Any
    tail_max_e1: Any
    max_e1: Any
    final_e1: Any
    finite: Any


@dataclasses.dataclass(frozen=True)
class BoundMetric:
    """Pass 2: the streaming checks of Theorem 1 for C Psi choices at once (see module doc).

    Follows the Metric protocol of quavjax.mc.metrics (update sees every state k = 0..n_steps;
    init only reads y(0) for L2(0), the envelope's start).
    model, law: of the closed loop (law must be "scalar": the theorem's law).
    tail_frac: the "ultimate" window is t >= tail_frac * t_final.
    """

    model: str = "intermediary"
    law: str = "scalar"
    tail_frac: float = 0.75
    name: str = "bound"

    def _eval(self, t, y, ctx):
        ex = ctx.extras
        params = ctx.params
        setup = ex.setup
        sig, rate = signals_and_rate(t, y, params, setup, model=self.model, law=self.law)

        def lyap(tt, yy):
            err = controller.errors(yy.p, yy.v, setup.reference(tt), params)
            return theory.lyapunov(err.e1[None], err.e2[None], (yy.adapt - ex.psi_star) ** 2)  # (3.22)

        L2, dL2 = jax.jvp(lyap, (t, y), (jnp.ones_like(t), rate))  # exact dL2/dt, chain rule
        phi = rbf.features(setup.basis, sig.chi)
        f = f_target(sig.chi, params)
        eps2 = jnp.sum((f[None] - jnp.einsum("cpk,p->ck", ex.Psi, phi)) ** 2, -1)  # (C,)
        inside = jnp.all((sig.chi >= ex.box_low) & (sig.chi <= ex.box_high))
        a = ex.a
        r = dL2 + a * L2  # (3.26): dL2/dt <= -a L2 + c  <=>  r <= c
        base = theory.c_base(ex.psi_star, params.beta, params.gamma)  # (3.26) without the NN error
        local = r - (base + 0.5 * eps2)
        scale = jnp.abs(dL2) + jnp.abs(a * L2) + base + 0.5 * eps2
        e1n = jnp.sqrt(jnp.sum(sig.e1**2))
        return L2, r, local, scale, eps2, inside, e1n

    def init(self, sig, y, ctx):
        t = jnp.zeros((), sig.chi.dtype)
        L2 = self._eval(t, y, ctx)[0]
        C = L2.shape[0]
        z = jnp.zeros(C, L2.dtype)
        ninf = jnp.full(C, -jnp.inf, L2.dtype)
        zi = jnp.zeros(C, jnp.int32)
        s = jnp.zeros((), L2.dtype)
        return _BoundCarry(
            L2_0=L2, L2_last=L2, max_ratio=ninf, t_max_ratio=z, c_env_needed=ninf, t_c_env_needed=z,
            scale_env=z, max_r=ninf, t_max_r=z, scale_r=z, max_r_all=ninf, max_local=ninf, t_max_local=z,
            scale_local=z, sup_eps2=z, t_sup_eps=z, n_env_viol=zi, n_ineq_viol=zi,
            n_outside=jnp.zeros((), jnp.int32), tail_max_L2=ninf, tail_max_e1=s - jnp.inf, max_e1=s, final_e1=s,
            finite=jnp.ones((), bool),
        )

    def update(self, c: _BoundCarry, k, t, sig, y, ctx):
        ex = ctx.extras
        L2, r, local, scale, eps2, inside, e1n = self._eval(t, y, ctx)
        a = ex.a
        pos = k >= 1  # the envelope equals L2(0) at t = 0: only t > 0 counts
        decay = jnp.exp(-a * t)
        grow = jnp.where(pos, theory.envelope_gain(t, a), 1.0)  # (1 - e^{-at})/a
        env = theory.envelope(t, c.L2_0, a, ex.c_env)  # (3.27)
        ratio = jnp.where(pos, L2 / env, -jnp.inf)
        need = jnp.where(pos, (L2 - decay * c.L2_0) / grow, -jnp.inf)
        s_env = (jnp.abs(L2) + decay * c.L2_0) / grow
        tail = k >= int(math.ceil(self.tail_frac * ctx.n_steps))

        def upd_max(old, told, new, *others):
            better = new > old
            return (jnp.where(better, new, old), jnp.where(better, t, told)) + tuple(
                jnp.where(better, n_, o_) for o_, n_ in others
            )

        max_ratio, t_max_ratio = upd_max(c.max_ratio, c.t_max_ratio, ratio)
        c_need, t_need, scale_env = upd_max(c.c_env_needed, c.t_c_env_needed, need, (c.scale_env, s_env))
        max_r, t_max_r, scale_r = upd_max(c.max_r, c.t_max_r, jnp.where(inside, r, -jnp.inf), (c.scale_r, scale))
        max_local, t_local, scale_local = upd_max(
            c.max_local, c.t_max_local, jnp.where(inside, local, -jnp.inf), (c.scale_local, scale)
        )
        sup_eps2, t_sup = upd_max(c.sup_eps2, c.t_sup_eps, jnp.where(inside, eps2, 0.0))
        return _BoundCarry(
            L2_0=c.L2_0, L2_last=L2, max_ratio=max_ratio, t_max_ratio=t_max_ratio,
            c_env_needed=c_need, t_c_env_needed=t_need, scale_env=scale_env,
            max_r=max_r, t_max_r=t_max_r, scale_r=scale_r, max_r_all=jnp.maximum(c.max_r_all, r),
            max_local=max_local, t_max_local=t_local, scale_local=scale_local,
            sup_eps2=sup_eps2, t_sup_eps=t_sup,
            n_env_viol=c.n_env_viol + (pos & (L2 > env)).astype(jnp.int32),
            n_ineq_viol=c.n_ineq_viol + (inside & (r > ex.c_env)).astype(jnp.int32),
            n_outside=c.n_outside + jnp.where(inside, 0, 1).astype(jnp.int32),
            tail_max_L2=jnp.where(tail, jnp.maximum(c.tail_max_L2, L2), c.tail_max_L2),
            tail_max_e1=jnp.where(tail, jnp.maximum(c.tail_max_e1, e1n), c.tail_max_e1),
            max_e1=jnp.maximum(c.max_e1, e1n), final_e1=e1n,
            finite=c.finite & jnp.all(jnp.isfinite(L2)),
        )

    def finalize(self, c: _BoundCarry, ctx):
        return {"bc_" + k: v for k, v in c._asdict().items()}


# ----------------------------------------------------------------------------- the driver


def run_metrics(params_batch, setup_args, metrics, extras, *, t_final, dt, model, law, compensated=False,
                bar=None):
    """Run the batch through quavjax.mc.simulate_batch with these metrics; returns its table
    (a dict of NumPy arrays with the sample axis; 'status' 0 = ok). bar: a
    quavjax.mc.progress.Progress fed after each chunk (None: no progress)."""
    from ..mc.engine import simulate_batch
    from ..mc.progress import chunk_feed

    n = int(np.shape(params_batch.kappa1)[0])
    res = simulate_batch(
        params_batch, t_final=t_final, dt=dt, model=model, law=law, reference=setup_args["reference"],
        basis=setup_args["basis"], metrics=list(metrics), extras=extras, progress=False,
        compensated=compensated, on_chunk=None if bar is None else chunk_feed(bar, n),
    )
    return res.table


# ----------------------------------------------------------------------------- the analysis


def _as_batch(params):
    if params is None:
        params = paper_params()
    if not isinstance(params, Params):
        raise ValueError(f"params must be a quavjax.params.Params (single or batch) or None, got {type(params).__name__}")
    p = params.as_arrays()
    if jnp.ndim(p.kappa1) == 0:
        p = jax.tree.map(lambda x: x[None], p)
    return p


def _take(batch, i):
    return jax.tree.map(lambda x: x[i], batch)


def _parse_omega(omega):
    if omega == "visited":
        return None
    if isinstance(omega, dict) or hasattr(omega, "keys"):
        d = dict(omega)
        unknown = set(d) - {"low", "high", "n_points", "seed", "kind"}
        if unknown:
            raise ValueError(f"omega: unknown keys {sorted(unknown)}; allowed low, high, n_points, seed")
        if d.get("kind", "box") == "visited":
            return None
        if "low" not in d or "high" not in d:
            raise ValueError("omega box needs 'low' and 'high' (scalars or 6-vectors)")
        def vec6(x, name):
            x = [float(v) for v in x] if hasattr(x, "__iter__") and not isinstance(x, str) else float(x)
            try:
                return np.broadcast_to(np.asarray(x, float), (6,)).copy()
            except ValueError:
                raise ValueError(f"omega.{name} must be a scalar or 6 numbers, got {x!r}") from None

        low, high = vec6(d["low"], "low"), vec6(d["high"], "high")
        if not np.all(np.isfinite(low)) or not np.all(np.isfinite(high)) or not np.all(high > low):
            raise ValueError(f"omega box needs finite low < high per axis, got low={low}, high={high}")
        n_points = int(d.get("n_points", 4096))
        if n_points < 1:
            raise ValueError(f"omega.n_points must be >= 1, got {n_points}")
        return dict(low=low, high=high, n_points=n_points, seed=int(d.get("seed", 0)))
    raise ValueError(f"omega must be 'visited' or dict(low=..., high=...), got {omega!r}")


@dataclasses.dataclass
class BoundCheckResult:
    """Per-sample tables of the bound check. `table` maps a name to an array with a leading
    sample axis; per-choice entries are (N, C) with C = len(choices)."""

    choices: tuple
    config: dict
    table: dict
    traces: list  # dicts for chosen samples (t, L2 per choice, envelope per choice, e1 norm)
    counterexamples: list  # dicts: sample, choice, what failed, numbers, trace
    level: float = 0.95

    @property
    def n(self) -> int:
        return int(self.table["a"].shape[0])

    def choice_table(self, choice: str) -> dict:
        j = self.choices.index(choice)
        return {k: (v[:, j] if v.ndim == 2 else v) for k, v in self.table.items()}

    def rates(self, choice: str) -> dict:
        """Violation rates among the samples with a bound (a > 0), with Clopper-Pearson bounds
        (each end one-sided at the level)."""
        t = self.choice_table(choice)
        has = t["bound_exists"] & t["finite"]
        out = {"n_with_bound": int(has.sum()), "n_no_bound": int((~t["bound_exists"]).sum()),
               "n_nonfinite": int((~t["finite"]).sum())}
        if has.sum() == 0:
            return out
        for key in ("ineq_violated", "envelope_violated", "ultimate_L2_violated", "ultimate_e1_violated",
                    "local_ineq_violated", "any_violation"):
            out[key] = stats.rate_with_ci(t[key], self.level, valid=has)
        return out

    def summary(self) -> dict:
        """JSON-able: per choice the constants and checks (floats when N = 1, else percentiles
        with their sample counts), violation rates with Clopper-Pearson bounds, verdicts."""
        keys = ("a", "c", "c_over_a", "psi_star", "sup_eps", "L2_0", "L2_final", "max_L2_over_envelope",
                "t_max_L2_over_envelope", "c_env_needed", "max_r", "c_pass1", "ultimate_L2", "ultimate_e1",
                "e1_bound", "final_e1", "outside_fraction")
        out = {"n": self.n, "config": self.config, "level": self.level, "choices": {}}
        for ch in self.choices:
            t = self.choice_table(ch)
            d = {}
            for k in keys:
                v = np.asarray(t[k], float)
                if self.n == 1:
                    d[k] = jsonable(v[0])
                else:
                    d[k] = stats.percentiles(v, (0, 50, 100), level=None)
            d["bound_exists"] = bool(t["bound_exists"][0]) if self.n == 1 else int(t["bound_exists"].sum())
            d["rates"] = self.rates(ch)
            d["verdict"] = self.verdict(ch)
            out["choices"][ch] = d
        out["counterexamples"] = [
            {k: jsonable(v) for k, v in ce.items() if k != "trace"} for ce in self.counterexamples
        ]
        return out

    def verdict(self, choice: str) -> str:
        t = self.choice_table(choice)
        n = self.n
        nb = int((~t["bound_exists"]).sum())
        has = t["bound_exists"] & t["finite"]
        parts = []
        if nb:
            parts.append(f"{nb}/{n} samples have a <= 0: Theorem 1 gives no bound for them")
        if has.sum():
            r_any = stats.rate_with_ci(t["any_violation"], self.level, valid=has)
            r_ineq = stats.rate_with_ci(t["ineq_violated"], self.level, valid=has)
            r_env = stats.rate_with_ci(t["envelope_violated"], self.level, valid=has)
            held = r_any["n"] - r_any["k"]
            parts.append(f"Psi={choice}: bound held in {held}/{r_any['n']} samples with a > 0")
            parts.append("inequality (3.26): " + stats.describe_rate(r_ineq, "samples violating it"))
            parts.append("envelope (3.27): " + stats.describe_rate(r_env, "samples violating it"))
            ca = np.asarray(t["c_over_a"])[has]
            ul = np.asarray(t["ultimate_L2"])[has]
            cons = ca / np.maximum(ul, 1e-300)
            parts.append(
                f"conservatism: c/a over the tail's max L2 is {np.median(cons):.3g} at the median "
                f"(range {cons.min():.3g} .. {cons.max():.3g})"
            )
        nf = int((~t["finite"]).sum())
        if nf:
            parts.append(f"{nf}/{n} samples diverged (non-finite L2)")
        return "; ".join(parts) + "."


@dataclasses.dataclass(frozen=True)
class BoundFit:
    """How run_bound_check builds and checks the bound (each field checked when the check starts).

    omega: "visited" or dict(low, high, n_points=4096, seed=0) (a box in chi-space).
    psi_choices: any of "zero", "ridge", "min_c" (in the order given).
    omega_every: decimation of the chi collected for the Psi fits (pass 1); default: about 500
        points per run (the sup in c is taken over every integration step in pass 2 anyway).
    ridge: per-point ridge weight of the least-squares fit; min_c_steps: the Adam steps of the
        "min_c" fit (fit_min_c).
    tail_frac: "ultimate" = t >= tail_frac * t_final.
    ineq_rtol: the roundoff tolerance of the pointwise inequality (default 1e4 machine epsilon).
    level: the confidence level of the violation rates' intervals.
    """

    omega: Any = "visited"
    psi_choices: Sequence[str] = PSI_CHOICES
    omega_every: Optional[int] = None
    ridge: float = 1e-2
    min_c_steps: int = 400
    tail_frac: float = 0.75
    ineq_rtol: Optional[float] = None
    level: float = 0.95


# the ClosedLoop / RK4 fields run_bound_check takes by name (besides loop= and solver=)
_FLAT = ("model", "law", "reference", "basis", "dt", "compensated")


@flat_keywords(_FLAT + option_fields(BoundFit))
def run_bound_check(
    params=None,
    *,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    t_final: float = 20.0,
    fit: Optional[BoundFit] = None,
    n_traces: int = 2,
    save_every: int = 10,
    max_counterexample_traces: int = 5,
    c_override=None,
    progress=None,
    **flat,
) -> BoundCheckResult:
    """Check Theorem 1 on one sample or a batch (see the module docstring).

    params: None (the paper's case), a Params, or a batched Params.
    fit: a BoundFit (Omega, the Psi choices and fits, tolerances; or its fields by name: omega=...).
    loop, solver: a quavjax.ClosedLoop and an RK4 (default dt = 1e-3; or their fields by name);
        the loop's basis: a quavjax.basis.Basis, a dict for quavjax.basis.make_basis
        (kind=..., count=...), or None.
    c_override: (for tests / what-ifs) a scalar or (N, C) array replacing c in every check,
        e.g. a too-small c to see the check fire.
    n_traces: samples (the first ones) whose trace is re-simulated for the figures.
    progress: one line on stderr over both passes' runs (samples/s, sample-steps/s, ETA), updated
    per chunk; None (default) when stderr is a terminal, True forced, False off
    (quavjax.mc.progress).
    """
    fit = take_group("run_bound_check", BoundFit, fit, flat)
    omega, psi_choices, omega_every, ridge = fit.omega, fit.psi_choices, fit.omega_every, fit.ridge
    min_c_steps, tail_frac, ineq_rtol, level = fit.min_c_steps, fit.tail_frac, fit.ineq_rtol, fit.level
    loop, solver = loop_and_solver("run_bound_check", flat, loop, solver, dt=1e-3, compensated=False,
                                   takes=_FLAT)
    model, law, reference, basis = (loop.model, loop.law, loop.reference, loop.basis)
    dt = solver.dt
    compensated = solver.compensated
    from ..mc.progress import make_progress, progress_enabled

    progress_enabled(progress)  # refuse a bad value before any work
    check_choice("model", model, plant.MODELS)
    if law != "scalar":
        raise ValueError(f"law must be 'scalar' for the bound check (Theorem 1 covers the scalar law), got {law!r}")
    psi_choices = tuple(psi_choices)
    if not psi_choices:
        raise ValueError("psi_choices must name at least one of " + ", ".join(PSI_CHOICES))
    for ch in psi_choices:
        check_choice("psi_choices", ch, PSI_CHOICES)
    if len(set(psi_choices)) != len(psi_choices):
        raise ValueError(f"psi_choices has duplicates: {psi_choices}")
    n_steps = steps_for(t_final, dt)
    if omega_every is None:
        omega_every = max(1, n_steps // 500)
    if isinstance(basis, dict) or (basis is not None and hasattr(basis, "keys")):
        basis = rbf.make_basis(**dict(basis))
    if not (isinstance(omega_every, int) and 1 <= omega_every <= n_steps):
        raise ValueError(f"omega_every must be an int in [1, n_steps={n_steps}], got {omega_every!r}")
    if not (ridge > 0):
        raise ValueError(f"ridge must be > 0, got {ridge}")
    if not (0.0 < tail_frac < 1.0):
        raise ValueError(f"tail_frac must lie in (0, 1), got {tail_frac}")
    if not (isinstance(save_every, int) and save_every >= 1 and n_steps % save_every == 0):
        raise ValueError(f"save_every must be an int >= 1 dividing n_steps={n_steps}, got {save_every!r}")
    level = float(level)
    if not (0 < level < 1):
        raise ValueError(f"level must lie in (0, 1), got {level}")
    box = _parse_omega(omega)

    pb = _as_batch(params)
    N = int(pb.kappa1.shape[0])
    dtype = pb.kappa1.dtype
    eps_mach = float(jnp.finfo(dtype).eps)
    rtol = 1e4 * eps_mach if ineq_rtol is None else float(ineq_rtol)
    setup = make_setup(reference, basis, 0.0)
    setup_args = dict(reference=setup.reference, basis=setup.basis)
    C = len(psi_choices)
    bar = make_progress(progress, N * (2 if box is None else 1), label="bound_check", n_steps=n_steps)

    # ---- Omega points and the fits (pass 1 for "visited")
    if box is None:
        n_keep = n_steps // omega_every + 1
        res1 = run_metrics(pb, setup_args, (ChiCollector(omega_every, n_keep),), None,
                           t_final=t_final, dt=dt, model=model, law=law, compensated=compensated, bar=bar)
        chis = jnp.asarray(res1["chi"], dtype)  # (N, n_keep, 6)
        mask = jnp.all(jnp.isfinite(chis), -1)
        chis = jnp.where(mask[..., None], chis, 0.0)
        box_low = jnp.full((N, 6), -jnp.inf, dtype)
        box_high = jnp.full((N, 6), jnp.inf, dtype)
    else:
        rng = np.random.default_rng(box["seed"])
        pts = rng.uniform(box["low"], box["high"], size=(box["n_points"], 6))
        chis = jnp.broadcast_to(jnp.asarray(pts, dtype), (N,) + pts.shape)
        mask = jnp.ones(chis.shape[:2], bool)
        box_low = jnp.broadcast_to(jnp.asarray(box["low"], dtype), (N, 6))
        box_high = jnp.broadcast_to(jnp.asarray(box["high"], dtype), (N, 6))

    Psis, c1s_dev = _fit_all(pb, setup.basis, chis, mask, psi_choices, jnp.asarray(ridge, dtype), min_c_steps)
    # c on the pass-1 points recomputed on the host in NumPy from the fitted Psi: an independent
    # check of the device value, and the value used from here on. (A 1e87 for Psi = 0 was seen
    # once in the first round, before the 512-bit vector flag existed and in a path without
    # arctan; it does not reproduce under any XLA setting now: device and host agree to 1.5e-7.)
    c1_host = _c_host(np.asarray(Psis), np.asarray(chis), np.asarray(mask), pb, setup.basis)
    with np.errstate(divide="ignore", invalid="ignore"):
        c1_discrepancy = float(np.nanmax(np.abs(np.asarray(c1s_dev) - c1_host) / np.abs(c1_host)))
    c1s = jnp.asarray(c1_host, dtype)
    psi_star = jnp.sum(Psis**2, axis=(-2, -1))  # (N, C)
    a = theory.rate_a(pb.kappa1, pb.kappa2, pb.beta)  # (N,)
    c_env = c1s if c_override is None else jnp.broadcast_to(jnp.asarray(c_override, dtype), (N, C))

    setup_b = jax.tree.map(lambda x: jnp.broadcast_to(x, (N,) + jnp.shape(x)), setup)
    extras = BoundExtras(setup_b, a, psi_star, Psis, c_env, box_low, box_high)
    metric = BoundMetric(model=model, law=law, tail_frac=float(tail_frac))
    res2 = run_metrics(pb, setup_args, (metric,), extras, t_final=t_final, dt=dt, model=model, law=law,
                       compensated=compensated, bar=bar)
    bar.close()
    r = {k[3:]: np.asarray(v) for k, v in res2.items() if k.startswith("bc_")}
    status = np.asarray(res2["status"])

    # ---- the constants on the whole Omega and the verdicts
    beta = np.asarray(pb.beta)[:, None]
    gamma = np.asarray(pb.gamma)[:, None]
    a_np = np.asarray(a)
    ps = np.asarray(psi_star)
    c1 = np.asarray(c1s)
    base = theory.c_base(ps, beta, gamma)
    # c1 = base + 1/2 sup over the Omega points (decimated for "visited", the samples of a box)
    sup1 = np.maximum(2.0 * (c1 - base), 0.0)
    sup2 = np.maximum(sup1, r["sup_eps2"])  # plus every integration step inside Omega
    c = base + 0.5 * sup2  # (3.26)
    if c_override is not None:
        c = np.broadcast_to(np.asarray(c_override, float), (N, C)).copy()
    bound_exists = a_np > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        c_over_a = np.where(bound_exists[:, None], c / a_np[:, None], np.nan)
        ineq_violated = bound_exists[:, None] & (r["max_r"] > c + rtol * r["scale_r"])
        local_violated = bound_exists[:, None] & (r["max_local"] > rtol * r["scale_local"])
        env_violated = bound_exists[:, None] & (r["c_env_needed"] > c * (1 + rtol) + rtol * r["scale_env"])
        ult_L2_violated = bound_exists[:, None] & (r["tail_max_L2"] > c_over_a * (1 + rtol))
        e1_bound = np.where(bound_exists[:, None], theory.ultimate_e1_bound(c, a_np[:, None]), np.nan)
        ult_e1_violated = bound_exists[:, None] & (r["tail_max_e1"][:, None] > e1_bound * (1 + rtol))
    finite = np.asarray(r["finite"], bool) & (status == 0)
    any_v = ineq_violated | env_violated | ult_L2_violated | ult_e1_violated
    if model != "intermediary":
        pass  # the theorem's proof covers the intermediary model only; violations are still reported
    nb = np.repeat(bound_exists[:, None], C, 1)
    table = dict(
        a=a_np, bound_exists=bound_exists, finite=finite,
        c=c, c_pass1=c1, c_over_a=c_over_a, psi_star=ps, sup_eps=np.sqrt(sup2),
        sup_eps_pass1=np.sqrt(sup1), sup_eps_steps=np.sqrt(r["sup_eps2"]),
        L2_0=r["L2_0"], L2_final=r["L2_last"],
        max_L2_over_envelope=np.where(nb, r["max_ratio"], np.nan),
        t_max_L2_over_envelope=np.where(nb, r["t_max_ratio"], np.nan),
        c_env_needed=np.where(nb, r["c_env_needed"], np.nan), t_c_env_needed=r["t_c_env_needed"],
        max_r=r["max_r"], t_max_r=r["t_max_r"], max_local_margin=r["max_local"], t_max_local=r["t_max_local"],
        t_sup_eps=r["t_sup_eps"], n_env_viol_steps=r["n_env_viol"], n_ineq_viol_steps=r["n_ineq_viol"],
        outside_fraction=r["n_outside"] / float(n_steps + 1),
        ultimate_L2=r["tail_max_L2"], ultimate_e1=r["tail_max_e1"], e1_bound=e1_bound,
        max_e1=r["max_e1"], final_e1=r["final_e1"],
        ineq_violated=ineq_violated, local_ineq_violated=local_violated, envelope_violated=env_violated,
        ultimate_L2_violated=ult_L2_violated, ultimate_e1_violated=ult_e1_violated, any_violation=any_v,
        Psi=np.asarray(Psis),
    )
    config = dict(
        t_final=t_final, dt=dt, model=model, law=law, omega="visited" if box is None else
        dict(low=box["low"].tolist(), high=box["high"].tolist(), n_points=box["n_points"], seed=box["seed"]),
        psi_choices=list(psi_choices), omega_every=omega_every, ridge=ridge, min_c_steps=min_c_steps,
        tail_frac=tail_frac, ineq_rtol=rtol, dtype=str(np.dtype(dtype)), n=N,
        c_pass1_device_vs_host_rel=c1_discrepancy,
        c_override=None if c_override is None else "set", theorem_covers_model=model == "intermediary",
    )

    # ---- traces: chosen samples and counterexamples
    def trace(i):
        tr = simulate(_take(pb, i), t_final=t_final, dt=dt, save_every=save_every, model=model, law=law,
                      reference=setup.reference, basis=setup.basis, psi_star=0.0, compensated=compensated)
        tt = np.asarray(tr.t)
        psi_hat = np.asarray(tr.psi_hat)
        L2base = np.asarray(tr.L2) - 0.5 * psi_hat**2
        L2s = np.stack([L2base + 0.5 * (psi_hat - ps[i, j]) ** 2 for j in range(C)])
        ai = a_np[i]
        if ai > 0:
            envs = np.stack([theory.envelope(tt, L2s[j, 0], ai, c[i, j]) for j in range(C)])  # (3.27)
        else:
            envs = np.full_like(L2s, np.nan)
        return dict(sample=int(i), t=tt, L2=L2s, envelope=envs, e1=np.linalg.norm(np.asarray(tr.e1), axis=-1),
                    psi_hat=psi_hat, choices=list(psi_choices), a=float(ai), c=c[i].tolist())

    traces = [trace(i) for i in range(min(n_traces, N))]
    counterexamples = []
    bad = np.argwhere(any_v | local_violated)
    for i, j in bad:
        what = [name for name, m in (("inequality (3.26)", ineq_violated), ("envelope (3.27)", env_violated),
                                     ("ultimate L2 <= c/a", ult_L2_violated),
                                     ("ultimate ||e1|| <= sqrt(2c/a)", ult_e1_violated),
                                     ("pointwise inequality with local eps", local_violated)) if m[i, j]]
        ce = dict(sample=int(i), choice=psi_choices[j], failed=what, a=float(a_np[i]), c=float(c[i, j]),
                  max_r=float(r["max_r"][i, j]), t_max_r=float(r["t_max_r"][i, j]),
                  c_env_needed=float(r["c_env_needed"][i, j]), t_c_env_needed=float(r["t_c_env_needed"][i, j]),
                  params={f: np.asarray(getattr(pb, f))[i].tolist() for f in field_names()})
        if len(counterexamples) < max_counterexample_traces:
            ce["trace"] = trace(i)
        counterexamples.append(ce)
    return BoundCheckResult(psi_choices, config, table, traces, counterexamples, level)


def _c_host(Psis, chis, mask, pb, basis, chunk=64):
    """c(Psi) on the pass-1 points, NumPy float64: (N, C)."""
    centres = np.asarray(basis.centres, float)
    w = float(np.asarray(basis.width))
    K, m, g = np.asarray(pb.K, float), np.asarray(pb.m, float), np.asarray(pb.g, float)
    wind, beta, gamma = np.asarray(pb.wind, float), np.asarray(pb.beta, float), np.asarray(pb.gamma, float)
    N, C = Psis.shape[:2]
    out = np.empty((N, C))
    e3 = np.array([0.0, 0.0, 1.0])
    for lo in range(0, N, chunk):
        sl = slice(lo, min(lo + chunk, N))
        x = np.asarray(chis[sl], float)  # (n, T, 6)
        d2 = np.sum((x[:, :, None, :] - centres[None, None]) ** 2, -1)  # (n, T, P)
        phi = np.exp(-d2 / (2 * w * w))
        F = (-K[sl, None, :] * x[..., :3] / m[sl, None, None] - g[sl, None, None] * e3 - x[..., 3:]
             + wind[sl, None, :])  # (3.12)
        pred = np.einsum("ntp,ncpk->nctk", phi, Psis[sl])
        eps2 = np.sum((F[:, None] - pred) ** 2, -1)  # (n, C, T)
        eps2 = np.where(mask[sl, None, :], eps2, 0.0)
        psi_star = np.sum(Psis[sl] ** 2, axis=(-2, -1))
        out[sl] = theory.c_base(psi_star, beta[sl, None], gamma[sl, None]) + 0.5 * eps2.max(-1)  # (3.26)
    return out


@functools.partial(jax.jit, static_argnames=("choices", "min_c_steps"))
def _fit_all(pb, basis, chis, mask, choices, ridge, min_c_steps):
    def one(params, x, m):
        phi, F = _phi_F(x, params, basis)
        P = phi.shape[1]
        zero = jnp.zeros((P, 3), phi.dtype)
        out_Psi, out_c = [], []
        cz = c_exact(None, phi, F, params.beta, params.gamma, m)[0]
        Pr = fit_ridge(phi, F, ridge, m)
        cr = c_exact(Pr, phi, F, params.beta, params.gamma, m)[0]
        for ch in choices:
            if ch == "zero":
                out_Psi.append(zero)
                out_c.append(cz)
            elif ch == "ridge":
                out_Psi.append(Pr)
                out_c.append(cr)
            else:
                start = jnp.where(cr < cz, Pr, zero)
                Pm, cm = fit_min_c(phi, F, params.beta, params.gamma, start, mask=m, steps=min_c_steps)
                out_Psi.append(Pm)
                out_c.append(cm)
        return jnp.stack(out_Psi), jnp.stack(out_c)

    return jax.vmap(one)(pb, chis, mask)
