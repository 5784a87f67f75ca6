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
from typing import Any, ClassVar, NamedTuple, Optional, Protocol, runtime_checkable

import jax.numpy as jnp

from ..sim import Signals, State


class Ctx(NamedTuple):
    params: Any  # this sample's Params
    extras: Any  # this sample's extras pytree, or None
    dt: float  # static
    n_steps: int  # static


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


@dataclasses.dataclass(frozen=True)
class UltimateE1:
    """ultimate_e1 [m] (max) and ultimate_rms_e1 [m] of ||e1|| over the last ``fraction`` of the
    horizon (default 25 %: t >= 0.75 t_final)."""

    fraction: float = 0.25
    name: ClassVar[str] = "ultimate_e1"

    def _k0(self, ctx):
        return ctx.n_steps - int(round(self.fraction * ctx.n_steps))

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
