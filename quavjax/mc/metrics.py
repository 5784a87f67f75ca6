"""Streaming per-sample metrics, reduced inside the ``lax.scan`` carry (no stored trajectory).

The protocol (one sample; ``simulate_batch`` vmaps it over the batch)::

    class Metric(Protocol):
        name: str
        def init(self, sig: Signals, y: State, ctx: Ctx) -> carry
        def update(self, carry, k, t, sig: Signals, y: State, ctx: Ctx) -> carry
        def finalize(self, carry, ctx: Ctx) -> dict[str, jnp scalar]

Contract:
- ``init`` returns the neutral carry (a pytree of arrays). It gets the signals and state at
  t = 0 for shapes and dtypes; it must NOT count them: ``update`` is called for every state.
- ``update`` is called once for each state k = 0, 1, ..., n_steps of the run (t = k * dt,
  k an int32 scalar, t in the float dtype), with that state's Signals (the same evaluation
  the RK4 first stage uses). After a sample fails (diverged / non-finite) its updates stop:
  the carry keeps what it had at the last good state.
- ``finalize`` turns the carry into named scalars (the table's columns); names must be
  unique across the metrics of one run.
- ``ctx = Ctx(params, extras, dt, n_steps)``: this sample's Params, its slice of the
  caller's ``extras`` pytree (or None), and the static step size and step count (Python
  numbers, so thresholds derived from them are compile-time constants).
- Metric objects are static (compile-time) configuration: make them hashable, e.g. frozen
  dataclasses; numbers they hold (a tolerance) are baked into the compiled kernel.

Cheap streaming forms: maxima of squared norms (sqrt at the end), the minimum of
cos(phi) cos(theta) for the tilt (arccos at the end).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Optional, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..kernel import Ctx  # noqa: F401  (re-exported: the Metric protocol's context)
from ..sim import Signals, State


@runtime_checkable
class Metric(Protocol):
    name: str

    def init(self, sig: Signals, y: State, ctx: Ctx) -> Any: ...

    def update(self, carry, k, t, sig: Signals, y: State, ctx: Ctx) -> Any: ...

    def finalize(self, carry, ctx: Ctx) -> dict: ...


def _sq(x):
    return jnp.sum(x * x)


def _zero(sig):
    return jnp.zeros((), sig.e1.dtype)


def settle_step(settle_time: Optional[float], ctx: Ctx) -> int:
    """First step index at or after the settling time (default: half the horizon)."""
    T = ctx.n_steps * ctx.dt
    ts = 0.5 * T if settle_time is None else float(settle_time)
    return int(min(max(round(ts / ctx.dt), 0), ctx.n_steps))


class _MaxOf:
    """Helper base: running max of a per-state scalar ``value(sig, y)``, sqrt'ed if squared."""

    key: ClassVar[str]
    squared: ClassVar[bool] = False

    def value(self, sig, y):  # pragma: no cover - abstract
        raise NotImplementedError

    def init(self, sig, y, ctx):
        return jnp.full((), -jnp.inf, sig.e1.dtype)

    def update(self, carry, k, t, sig, y, ctx):
        return jnp.maximum(carry, self.value(sig, y))

    def finalize(self, carry, ctx):
        return {self.key: jnp.sqrt(carry) if self.squared else carry}


@dataclasses.dataclass(frozen=True)
class RmsE1:
    """rms_e1 [m]: sqrt of the mean of ||e1||^2 over the n_steps + 1 states."""

    name: ClassVar[str] = "rms_e1"

    def init(self, sig, y, ctx):
        return _zero(sig)

    def update(self, carry, k, t, sig, y, ctx):
        return carry + _sq(sig.e1)

    def finalize(self, carry, ctx):
        return {"rms_e1": jnp.sqrt(carry / (ctx.n_steps + 1))}


@dataclasses.dataclass(frozen=True)
class MaxE1(_MaxOf):
    """max_e1 [m]: max ||e1|| over the run."""

    name: ClassVar[str] = "max_e1"
    key: ClassVar[str] = "max_e1"
    squared: ClassVar[bool] = True

    def value(self, sig, y):
        return _sq(sig.e1)


@dataclasses.dataclass(frozen=True)
class FinalE1:
    """final_e1 [m]: ||e1|| at t_final (at the last good state if the sample failed)."""

    name: ClassVar[str] = "final_e1"

    def init(self, sig, y, ctx):
        return _zero(sig)

    def update(self, carry, k, t, sig, y, ctx):
        return _sq(sig.e1)

    def finalize(self, carry, ctx):
        return {"final_e1": jnp.sqrt(carry)}


@dataclasses.dataclass(frozen=True)
class MaxE1After:
    """max_e1_after [m]: max ||e1|| over t >= settle_time (None: half the horizon)."""

    settle_time: Optional[float] = None
    name: ClassVar[str] = "max_e1_after"

    def init(self, sig, y, ctx):
        return jnp.full((), -jnp.inf, sig.e1.dtype)

    def update(self, carry, k, t, sig, y, ctx):
        ks = settle_step(self.settle_time, ctx)
        return jnp.where(k >= ks, jnp.maximum(carry, _sq(sig.e1)), carry)

    def finalize(self, carry, ctx):
        return {"max_e1_after": jnp.sqrt(carry)}  # NaN if the window was never reached (failed early)


def ultimate_start(n_steps: int, fraction: float = 0.25) -> int:
    """The first step of the 'ultimate' window, the last ``fraction`` of the horizon: every
    ultimate_* quantity (the table's and the analyses' objective) starts here."""
    return n_steps - int(round(fraction * n_steps))


@dataclasses.dataclass(frozen=True)
class UltimateE1:
    """ultimate_e1 [m] (max) and ultimate_rms_e1 [m] of ||e1|| over the last ``fraction`` of the
    horizon (default 25 %: t >= 0.75 t_final)."""

    fraction: float = 0.25
    name: ClassVar[str] = "ultimate_e1"

    def _k0(self, ctx):
        return ultimate_start(ctx.n_steps, self.fraction)

    def init(self, sig, y, ctx):
        return (jnp.zeros((), sig.e1.dtype), jnp.zeros((), sig.e1.dtype))

    def update(self, carry, k, t, sig, y, ctx):
        mx, s = carry
        e = _sq(sig.e1)
        inside = k >= self._k0(ctx)
        return (jnp.where(inside, jnp.maximum(mx, e), mx), jnp.where(inside, s + e, s))

    def finalize(self, carry, ctx):
        mx, s = carry
        count = ctx.n_steps - self._k0(ctx) + 1
        return {"ultimate_e1": jnp.sqrt(mx), "ultimate_rms_e1": jnp.sqrt(s / count)}


@dataclasses.dataclass(frozen=True)
class MaxU(_MaxOf):
    """max_U [m/s^2]: max ||U|| of the requested intermediary control (3.14)."""

    name: ClassVar[str] = "max_U"
    key: ClassVar[str] = "max_U"
    squared: ClassVar[bool] = True

    def value(self, sig, y):
        return _sq(sig.U)


@dataclasses.dataclass(frozen=True)
class MaxThrust(_MaxOf):
    """max_thrust [N]: max u_p (3.3)."""

    name: ClassVar[str] = "max_thrust"
    key: ClassVar[str] = "max_thrust"

    def value(self, sig, y):
        return sig.thrust


@dataclasses.dataclass(frozen=True)
class MaxTilt:
    """max_tilt [rad]: max angle between the realised input acceleration R(Theta) e3 u_p / m
    (``Signals.accel_in``; = U for the intermediary model) and the vertical. Above pi/2 the
    demand points downward (Uz < 0), which a quadrotor cannot produce. Streamed as the minimum
    of c |c|, c = a_z / ||a|| (one division per step; no trigonometry in the loop)."""

    name: ClassVar[str] = "max_tilt"

    def init(self, sig, y, ctx):
        return jnp.ones((), sig.e1.dtype)

    def update(self, carry, k, t, sig, y, ctx):
        a = sig.accel_in
        q = a[2] * jnp.abs(a[2]) / jnp.maximum(_sq(a), 1e-30)
        return jnp.minimum(carry, q)

    def finalize(self, carry, ctx):
        c = jnp.sign(carry) * jnp.sqrt(jnp.abs(carry))
        return {"max_tilt": jnp.arccos(jnp.clip(c, -1.0, 1.0))}


@dataclasses.dataclass(frozen=True)
class TimeUzNonpos:
    """time_uz_nonpos [s]: time with Uz <= 0 (the quadrotor cannot push down), dt per state
    k = 0 .. n_steps - 1."""

    name: ClassVar[str] = "time_uz_nonpos"

    def init(self, sig, y, ctx):
        return jnp.zeros((), jnp.int32)

    def update(self, carry, k, t, sig, y, ctx):
        return carry + ((sig.U[2] <= 0) & (k < ctx.n_steps)).astype(jnp.int32)

    def finalize(self, carry, ctx):
        return {"time_uz_nonpos": carry.astype(jnp.result_type(float)) * ctx.dt}


@dataclasses.dataclass(frozen=True)
class MaxAdapt(_MaxOf):
    """max_adapt: max |psi_hat| (scalar law) or max ||W_hat||_F (matrix law)."""

    name: ClassVar[str] = "max_adapt"
    key: ClassVar[str] = "max_adapt"

    def value(self, sig, y):
        return jnp.abs(sig.adapt_norm)


@dataclasses.dataclass(frozen=True)
class MaxNN(_MaxOf):
    """max_nn: peak NN term, gamma psi_hat ||varpi||^2 [1/s] (scalar law) or ||W^T varpi|| [m/s^2]."""

    name: ClassVar[str] = "max_nn"
    key: ClassVar[str] = "max_nn"

    def value(self, sig, y):
        return jnp.abs(sig.nn_term)


@dataclasses.dataclass(frozen=True)
class MaxL2(_MaxOf):
    """max_L2: max of the Lyapunov function L2 (3.22)."""

    name: ClassVar[str] = "max_L2"
    key: ClassVar[str] = "max_L2"

    def value(self, sig, y):
        return sig.L2


@dataclasses.dataclass(frozen=True)
class SettlingTime:
    """settling_time [s]: the time after which ||e1|| stays <= tol to the end of the run
    (0 if always inside; +inf if outside at t_final, i.e. not settled within the horizon)."""

    tol: float = 0.05
    name: ClassVar[str] = "settling_time"

    def init(self, sig, y, ctx):
        return jnp.full((), -1, jnp.int32)

    def update(self, carry, k, t, sig, y, ctx):
        return jnp.where(_sq(sig.e1) > self.tol * self.tol, k, carry)

    def finalize(self, carry, ctx):
        dtype = jnp.result_type(float)
        ts = (carry + 1).astype(dtype) * ctx.dt
        ts = jnp.where(carry >= ctx.n_steps, jnp.inf, ts)
        return {"settling_time": jnp.where(carry < 0, 0.0, ts).astype(dtype)}


def default_metrics(settle_time: Optional[float] = None, tol: float = 0.05) -> tuple:
    """The issue's standard set. settle_time: start of the max_e1_after window (None = half the
    horizon); tol: the settling-time tolerance [m]."""
    return (
        RmsE1(),
        MaxE1(),
        FinalE1(),
        MaxE1After(settle_time),
        UltimateE1(),
        MaxU(),
        MaxThrust(),
        MaxTilt(),
        TimeUzNonpos(),
        MaxAdapt(),
        MaxNN(),
        MaxL2(),
        SettlingTime(tol),
    )


REGISTRY = {
    cls.name: cls
    for cls in (RmsE1, MaxE1, FinalE1, MaxE1After, UltimateE1, MaxU, MaxThrust, MaxTilt, TimeUzNonpos,
                MaxAdapt, MaxNN, MaxL2, SettlingTime)
}

UNITS = {
    "rms_e1": "m", "max_e1": "m", "final_e1": "m", "max_e1_after": "m", "ultimate_e1": "m",
    "ultimate_rms_e1": "m", "max_U": "m/s²", "max_thrust": "N", "max_tilt": "rad",
    "time_uz_nonpos": "s", "max_adapt": "", "max_nn": "", "max_L2": "", "settling_time": "s",
}


def resolve(metrics) -> tuple:
    """'default' | a list of Metric objects and/or registry names -> tuple of Metric objects."""
    if isinstance(metrics, str):
        if metrics == "default":
            return default_metrics()
        metrics = [metrics]
    out = []
    for m in metrics:
        if isinstance(m, str):
            if m not in REGISTRY:
                raise ValueError(f"metrics: unknown metric {m!r}; known: {sorted(REGISTRY)} (or pass Metric objects)")
            m = REGISTRY[m]()
        if not isinstance(m, Metric):
            raise ValueError(
                f"metrics: {m!r} does not implement the Metric protocol (name, init, update, finalize)"
            )
        try:
            hash(m)
        except TypeError:
            raise ValueError(f"metrics: {m!r} must be hashable (static config; use a frozen dataclass)") from None
        out.append(m)
    names = [m.name for m in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"metrics: duplicate metric name(s) {dup}")
    return tuple(out)


# --- growth rate of perturbations (opt-in: needs the run's closed loop) ------------------------


def _log_spectral_radius(M, squarings: int = 48):
    """log rho(M) by repeated squaring with renormalisation: log ||M^(2^j)||_F / 2^j, j = squarings
    (converges to log rho from above by log(cond) / 2^j: exact to rounding at j = 48). -inf if M
    is nilpotent to rounding."""
    tiny = jnp.finfo(M.dtype).tiny

    def body(carry, _):
        P, r, w = carry
        Q = P @ P
        n = jnp.sqrt(jnp.sum(Q * Q))
        ok = n > tiny
        r = r + w * jnp.log(jnp.maximum(n, tiny))
        return (jnp.where(ok, Q / jnp.maximum(n, tiny), Q), jnp.where(ok, r, -jnp.inf), 0.5 * w), None

    n0 = jnp.sqrt(jnp.sum(M * M))
    P0 = M / jnp.maximum(n0, tiny)
    r0 = jnp.where(n0 > tiny, jnp.log(jnp.maximum(n0, tiny)), -jnp.inf)
    # s_j = log ||M^(2^j)|| = 2 s_(j-1) + log ||P_(j-1)^2||; r_j = s_j / 2^j accumulates w = 2^-j
    (_, r, _), _ = jax.lax.scan(body, (P0, r0, jnp.asarray(0.5, M.dtype)), None, length=squarings)
    return r


class GrowthRate:
    """Growth rate of perturbations of the closed loop [1/s], offset-free (opt-in: it needs the
    run's model, law and Setup, so build it with ``GrowthRate.for_run``; not in REGISTRY).

    Along the run, the tangent propagator Phi(t, t0) of the integrator's one-step map (RK4 of
    step dt of ``sim.signals_and_rate``; jax.linearize of the step at each state, applied to
    every column of a full tangent basis, so d = state size jvps per step) is carried from
    t0 = start_frac * t_final (Phi(t0, t0) = I) with a scalar renormalisation every step
    (Phi = M exp(log_scale), ||M||_F = 1), in the same scan as the other metrics. Outputs:

      growth_rate       (1/tau) log rho(Phi(T, t0)), tau = T - t0: the spectral radius of the
                        propagator over the window (repeated squaring, no eigensolver). For a
                        linear time-invariant loop (NN off, intermediary) Phi = A_d^N and this is
                        max Re lambda of the RK4 map, i.e. of the loop to O(|lambda|^5 dt^4), for
                        any window and any forcing (gravity offset, reference): independent of
                        offsets and of the horizon. On a trajectory that settles to an
                        equilibrium it tends to the equilibrium's max Re lambda.
      growth_rate_norm  (1/tau) log ||Phi(T, t0)||_2 (the finite-time Lyapunov exponent): >=
                        growth_rate; the gap is transient (non-normal) amplification, at most
                        log(cond of the eigenvectors) / tau in the linear case. Depends on the
                        units of the state components; growth_rate does not.
      growth_rate_early, growth_rate_late  the same over the window's first and second halves
                        (the propagator is restarted at the midpoint; growth_rate is that of their
                        product, so it costs no extra jvp). Equal to growth_rate for a linear loop;
                        on a run still travelling toward a bounded state they differ.
      growth_flow_rate  log(max ||y_(k+1) - y_k|| over the window's second half / the same over its first
                        half) / (tau / 2): how fast the run's own motion grows (offset-free for a
                        constant reference; NaN if a half was not reached).
      growth_window     tau [s] actually covered (shorter if the sample failed; NaN-rate if 0).
      growth_step_mismatch  max over the window of ||step(y_k) - y_(k+1)||_inf / (1 + ||y_(k+1)||_inf):
                        the metric's own step against the engine's next state, so a metric built
                        for another model / law / setup shows (rounding level for rk4; the
                        RK4-vs-dopri5 step difference with integrator='dopri5').

    Cost: about (d + 1) closed-loop steps per step (d = 7 for the scalar law, 6 + 3P for the
    matrix law, more for the full model); the jvps run from t = 0 (masked before t0).
    """

    name: ClassVar[str] = "growth_rate"

    def __init__(self, model: str, law: str, setup, start_frac: float = 0.5):
        if not (0.0 <= float(start_frac) < 1.0):
            raise ValueError(f"GrowthRate: start_frac must lie in [0, 1), got {start_frac!r}")
        object.__setattr__(self, "model", str(model))
        object.__setattr__(self, "law", str(law))
        object.__setattr__(self, "setup", setup)
        object.__setattr__(self, "start_frac", float(start_frac))
        leaves, treedef = jax.tree_util.tree_flatten(setup)
        key = tuple((np.asarray(x).shape, np.asarray(x).dtype.str, np.asarray(x).tobytes()) for x in leaves)
        object.__setattr__(self, "_key", (self.model, self.law, self.start_frac, treedef, key))

    def __setattr__(self, *a):
        raise AttributeError("GrowthRate is immutable (static jit configuration)")

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, GrowthRate) and self._key == other._key

    def __repr__(self):
        return f"GrowthRate(model={self.model!r}, law={self.law!r}, start_frac={self.start_frac})"

    @classmethod
    def for_run(cls, *, model="intermediary", law="scalar", reference=None, basis=None, psi_star=0.0,
                disturbance=None, start_frac: float = 0.5):
        """The metric for a simulate_batch call with these arguments (pass the same ones to
        simulate_batch; disturbance: a disturbance.Spec, e.g. disturbance.spec_for(batch, dt),
        not 'auto')."""
        from .. import sim

        if isinstance(disturbance, str):
            raise ValueError("GrowthRate.for_run: pass the run's disturbance spec (disturbance.spec_for(batch, dt)), "
                             "not 'auto'")
        return cls(model, law, sim.make_setup(reference, basis, psi_star, disturbance), start_frac)

    def _k0(self, ctx):
        return int(round(self.start_frac * ctx.n_steps))

    def _step(self, ctx, t, unravel):
        from .. import sim
        from ..integrate import rk4_increment

        def f(tt, yy):
            return sim.signals_and_rate(tt, yy, ctx.params, self.setup, model=self.model, law=self.law)[1]

        def F(x):
            yy = unravel(x)
            return ravel_pytree(jax.tree.map(jnp.add, yy, rk4_increment(f, t, yy, ctx.dt)))[0]

        return F

    def init(self, sig, y, ctx):
        x, _ = ravel_pytree(y)
        eye = jnp.eye(x.shape[0], dtype=x.dtype)
        z = jnp.zeros((), x.dtype)
        zi = jnp.zeros((), jnp.int32)
        # (M, log scale, steps) of the window's second half, the same of its first half, the
        # predicted next state, the step mismatch, the run's max step size per half
        return ((eye, z, zi), (eye, z, zi), jnp.zeros_like(x), z, (z, z))

    def update(self, carry, k, t, sig, y, ctx):
        (M, logs, count), first, pred, mism, (s1, s2) = carry
        x, unravel = ravel_pytree(y)
        k0 = self._k0(ctx)
        k1 = (k0 + ctx.n_steps) // 2
        eye = jnp.eye(x.shape[0], dtype=x.dtype)
        # the engine's state k against this metric's step from state k - 1
        rel = jnp.max(jnp.abs(x - pred)) / (1.0 + jnp.max(jnp.abs(x)))
        mism = jnp.where(k > k0, jnp.maximum(mism, rel), mism)
        # at the midpoint k1 the first half's propagator is put aside and a new one starts
        at_mid = (k == k1) & (k1 > k0)
        first = jax.tree.map(lambda a, b: jnp.where(at_mid, a, b), (M, logs, count), first)
        restart = (k == k0) | at_mid
        M = jnp.where(restart, eye, M)
        logs = jnp.where(restart, 0.0, logs)
        count = jnp.where(restart, 0, count)
        nxt, lin = jax.linearize(self._step(ctx, t, unravel), x)
        JM = jax.vmap(lin, in_axes=1, out_axes=1)(M)
        n = jnp.sqrt(jnp.sum(JM * JM))
        prop = (k >= k0) & (k < ctx.n_steps) & jnp.isfinite(n) & (n > 0)
        M = jnp.where(prop, JM / jnp.where(prop, n, 1.0), M)
        logs = jnp.where(prop, logs + jnp.log(jnp.where(prop, n, 1.0)), logs)
        count = count + prop.astype(jnp.int32)
        # the run's own step size ||y_(k+1) - y_k||^2, max over each half of the window
        dx = jnp.sum((nxt - x) ** 2)
        s1 = jnp.where(prop & (k < k1), jnp.maximum(s1, dx), s1)
        s2 = jnp.where(prop & (k >= k1), jnp.maximum(s2, dx), s2)
        return ((M, logs, count), first, nxt, mism, (s1, s2))

    def finalize(self, carry, ctx):
        (M, logs, count), (M1, logs1, count1), _, mism, (s1, s2) = carry
        dt = ctx.dt

        def rate(log_scale, mat, steps):
            tau = steps.astype(mat.dtype) * dt
            inv = jnp.where(steps > 0, 1.0 / jnp.where(steps > 0, tau, 1.0), jnp.nan)
            return (log_scale + _log_spectral_radius(mat)) * inv, \
                (log_scale + 0.5 * _log_spectral_radius(mat.T @ mat)) * inv, tau

        mid = count1 > 0  # the midpoint was reached: (M, logs, count) is the second half
        MM = M @ M1
        nn = jnp.sqrt(jnp.sum(MM * MM))
        MM = MM / jnp.where(nn > 0, nn, 1.0)
        whole = rate(jnp.where(mid, logs + logs1 + jnp.log(jnp.where(nn > 0, nn, 1.0)), logs),
                     jnp.where(mid, MM, M), jnp.where(mid, count + count1, count))
        early = rate(jnp.where(mid, logs1, logs), jnp.where(mid, M1, M), jnp.where(mid, count1, count))
        late = rate(logs, M, jnp.where(mid, count, 0))
        k0 = self._k0(ctx)
        half = (ctx.n_steps - (k0 + ctx.n_steps) // 2) * dt
        tiny = jnp.finfo(M.dtype).tiny
        flow = jnp.where((s1 > 0) & (s2 > 0) & mid,
                         0.5 * (jnp.log(jnp.maximum(s2, tiny)) - jnp.log(jnp.maximum(s1, tiny))) / half, jnp.nan)
        return {"growth_rate": whole[0], "growth_rate_norm": whole[1], "growth_window": whole[2],
                "growth_rate_early": early[0], "growth_rate_late": late[0],
                "growth_step_mismatch": mism, "growth_flow_rate": flow}


UNITS.update({"growth_rate": "1/s", "growth_rate_norm": "1/s", "growth_window": "s", "growth_step_mismatch": "",
              "growth_flow_rate": "1/s", "growth_rate_early": "1/s", "growth_rate_late": "1/s"})
