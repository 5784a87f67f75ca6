"""The parameter pytree: every numeric quantity of one closed loop, as traced leaves.

Shapes: scalars are (), vectors (3,). A batch is the same pytree with a leading sample
axis on every leaf, so ``jax.vmap(f, in_axes=(0,))(batch)`` sweeps any parameter.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

VECTOR_FIELDS = (
    "K", "p0", "v0", "wind",
    "inertia", "gust_std", "noise_p", "noise_v", "noise_att", "noise_rate",  # full model, disturbance.py
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Closed-loop parameters (docs/equations.md symbols; SI units).

    kappa1, kappa2: backstepping gains (3.6), (3.14). gamma, beta: scalar-law gains (3.15).
    K (3,): damping diag(Kx, Ky, Kz) [kg/s]. m [kg], g [m/s^2]. p0, v0 (3,): initial state.
    psi0: psi_hat(0). yaw: commanded yaw psi [rad] for (4.1).
    Gamma, sigma: the comparison weight-matrix law's gains.
    thrust_max [N], tilt_max [rad]: limits of the ideal_attitude model (inf = none).
    uz_min [m/s^2]: ideal_attitude only: the vertical demand Uz is raised to at least uz_min
      before (4.1) (-inf = (4.1) as printed, whose arctan flips theta's branch when Uz < 0).
    wind (3,): constant external acceleration disturbance [m/s^2] added to (2.3).

    The `full` model (quavjax/full.py; docs/equations.md, Appendix (5.1)-(5.8) and (2.4)); no effect on
    the other models:
    inertia (3,): diag(Ix, Iy, Iz) [kg m^2]. rotor_b [N s^2], rotor_d [N m s^2], arm l [m]:
      rotor mixing (2.4). omega_max [rad/s]: rotor-speed limit (inf = none).
      motor_tau [s]: first-order motor lag on the rotor speeds (0 = none; else >= dt).
    kappa3, kappa4, gamma_a, beta_a, psi_a0: attitude-loop gains (5.5)-(5.8) and psi_hat_a(0)
      [choice: 100, 100 = 5-8x the position loop's kappa1, kappa2; gamma_a, beta_a, psi_a0 =
      the paper's position-loop 3, 2, 0.6].
    cmd_omega [rad/s], cmd_zeta: second-order command filter on (5.3) that gives eta_re and
      its first two derivatives [choice: 200 rad/s, 1.0 (critically damped)].
    Disturbances and sensing (quavjax/disturbance.py; all zero = off, the default):
    gust_std (3,): RMS gust acceleration per axis [m/s^2]; gust_omega [rad/s]: corner of the
      first-order (Dryden-type) spectrum the gust frequencies are drawn from.
    noise_p (3,) [m], noise_v (3,) [m/s]: measurement-noise std on p, v (what the position
      controller reads); noise_att (3,) [rad], noise_rate (3,) [rad/s]: on the attitude and
      body rates the full model's attitude controller reads. noise_period [s]: sensor sample
      period (samples linearly interpolated in time).
    delay [s]: latency of the p, v measurements (second-order Pade; 0 = none, else >= 2 dt).
    dist_seed: the integer-valued seed of the run's gusts and noise (a float leaf so that
      grad / as_arrays work over Params; exact below 2**24 in float32).
    """

    kappa1: Any = 18.0
    kappa2: Any = 12.0
    gamma: Any = 3.0
    beta: Any = 2.0
    K: Any = (0.25, 0.25, 0.25)
    m: Any = 0.5
    g: Any = 9.81
    p0: Any = (0.3, 0.3, 0.3)
    v0: Any = (0.5, 0.5, 0.5)
    psi0: Any = 0.6
    yaw: Any = math.pi / 4
    Gamma: Any = 3.0
    sigma: Any = 2.0
    thrust_max: Any = math.inf
    tilt_max: Any = math.inf
    uz_min: Any = -math.inf
    wind: Any = (0.0, 0.0, 0.0)
    # full model (quavjax/full.py)
    inertia: Any = (4.85e-3, 4.85e-3, 8.81e-3)
    rotor_b: Any = 2.98e-6
    rotor_d: Any = 1.14e-7
    arm: Any = 0.225
    omega_max: Any = math.inf
    motor_tau: Any = 0.0
    kappa3: Any = 100.0
    kappa4: Any = 100.0
    gamma_a: Any = 3.0
    beta_a: Any = 2.0
    psi_a0: Any = 0.6
    cmd_omega: Any = 200.0
    cmd_zeta: Any = 1.0
    # disturbances and sensing (quavjax/disturbance.py); zeros = off
    gust_std: Any = (0.0, 0.0, 0.0)
    gust_omega: Any = 1.0
    noise_p: Any = (0.0, 0.0, 0.0)
    noise_v: Any = (0.0, 0.0, 0.0)
    noise_att: Any = (0.0, 0.0, 0.0)
    noise_rate: Any = (0.0, 0.0, 0.0)
    noise_period: Any = 0.01
    delay: Any = 0.0
    dist_seed: Any = 0.0

    def replace(self, **changes) -> "Params":
        """A copy with the given fields changed (unknown names raise TypeError)."""
        unknown = set(changes) - set(field_names())
        if unknown:
            raise TypeError(
                f"Params has no field(s) {sorted(unknown)}; fields are {list(field_names())}"
            )
        return dataclasses.replace(self, **changes)

    def as_arrays(self, dtype=None) -> "Params":
        """Every leaf as a jnp array of the default float dtype (float32, or float64 with x64)."""
        dtype = dtype or jnp.result_type(float)
        return Params(**{f: jnp.asarray(getattr(self, f), dtype=dtype) for f in field_names()})

    def to_dict(self) -> dict:
        """Plain Python/NumPy values, for tables and JSON."""
        out = {}
        for f in field_names():
            v = np.asarray(getattr(self, f))
            out[f] = v.tolist() if v.ndim else float(v)
        return out


def field_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(Params))


# ----------------------------------------------------------------------------- allowed ranges
#
# The one place that says which values of every Params field have a physical meaning. Every
# entry uses it: ``simulate`` / ``simulate_batch`` / ``mc.sample`` (``check_params``), the
# sampling spec (``check_support``: the support of each distribution must lie in the range),
# the full model and the disturbances (``full.check``, ``disturbance.check``) and the command
# line (``quavjax.app.schema``).


@dataclasses.dataclass(frozen=True)
class Range:
    """The allowed values of one field (each axis of a vector field).

    low / high: bounds (``low_open`` / ``high_open``: the bound itself excluded). +-inf as a
    value is allowed only where ``inf`` names its sign (+1: "inf = no limit", -1: "-inf =
    none"); NaN never. integer: whole numbers only. zero_or_dt: when > 0 the value is 0 (off)
    or >= zero_or_dt * dt (an RK4 stability limit; checked when dt is known, and only for
    ``dt_models`` when given). why: a few words on what the field is.
    """

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    inf: tuple = ()
    integer: bool = False
    zero_or_dt: float = 0.0
    dt_models: Optional[tuple] = None
    why: str = ""

    def applies_dt(self, model, dt) -> bool:
        return bool(self.zero_or_dt and dt is not None and (self.dt_models is None or model in self.dt_models))

    def allowed(self, x, *, model=None, dt=None) -> np.ndarray:
        """Boolean mask of the allowed values of x (any shape; float64)."""
        x = np.asarray(x, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            fin = np.isfinite(x)
            ok = fin & ((x > self.low) if self.low_open else (x >= self.low))
            ok &= (x < self.high) if self.high_open else (x <= self.high)
            if self.integer:
                ok &= np.where(fin, x == np.round(x), False)
            if self.applies_dt(model, dt):
                ok &= (x == 0) | (x >= self.zero_or_dt * dt)
            for sign in self.inf:
                ok |= x == sign * math.inf
        return ok

    def describe(self, *, model=None, dt=None) -> str:
        """The range in words: '> 0', '>= 0 and an integer below 2**24', '> 0 (inf = no limit)', ..."""
        lo, hi = self.low, self.high
        if self.applies_dt(model, dt):
            k = self.zero_or_dt
            s = f"0 (off) or >= {'' if k == 1 else f'{k:g}*'}dt = {k * dt:g}"
        elif lo == -math.inf and hi == math.inf:
            s = "a finite number"
        elif hi == math.inf:
            s = f"{'>' if self.low_open else '>='} {lo:g}"
        elif lo == -math.inf:
            s = f"{'<' if self.high_open else '<='} {hi:g}"
        else:
            s = f"in {'(' if self.low_open else '['}{lo:g}, {_num_text(hi)}{')' if self.high_open else ']'}"
        if self.integer:
            s += " and a whole number"
        notes = (["inf = no limit"] if 1 in self.inf else []) + (["-inf = none"] if -1 in self.inf else [])
        notes += [self.why] if self.why else []
        return s + (f" ({'; '.join(notes)})" if notes else "")


def _num_text(x) -> str:
    return "2**24" if x == 2**24 else f"{x:g}"


_POS = Range(0.0, low_open=True)
_NONNEG = Range(0.0)
_ANY = Range()

RANGES: dict = {
    "kappa1": dataclasses.replace(_POS, why="backstepping gain (3.6)"),
    "kappa2": dataclasses.replace(_POS, why="backstepping gain (3.14)"),
    "gamma": dataclasses.replace(_NONNEG, why="adaptation gain (3.15); 0 = NN off, a linear loop"),
    "beta": dataclasses.replace(_NONNEG, why="adaptation decay (3.15)"),
    "K": dataclasses.replace(_ANY, why="damping (negative = destabilising, allowed)"),
    "m": dataclasses.replace(_POS, why="a mass [kg]"),
    "g": dataclasses.replace(_POS, why="gravity [m/s^2]"),
    "p0": _ANY, "v0": _ANY, "psi0": _ANY, "yaw": _ANY,
    "Gamma": dataclasses.replace(_NONNEG, why="matrix-law gain; 0 = NN off"),
    "sigma": dataclasses.replace(_NONNEG, why="matrix-law sigma-modification"),
    "thrust_max": dataclasses.replace(_POS, inf=(1,), why="thrust limit [N]"),
    "tilt_max": dataclasses.replace(_POS, inf=(1,), why="tilt limit [rad]"),
    "uz_min": Range(inf=(-1,), why="floor on Uz [m/s^2]"),
    "wind": _ANY,
    # full model (quavjax/full.py)
    "inertia": dataclasses.replace(_POS, why="principal inertia [kg m^2]"),
    "rotor_b": dataclasses.replace(_POS, why="rotor thrust coefficient [N s^2]"),
    "rotor_d": dataclasses.replace(_POS, why="rotor drag coefficient [N m s^2]"),
    "arm": dataclasses.replace(_POS, why="arm length [m]"),
    "omega_max": dataclasses.replace(_POS, inf=(1,), why="rotor-speed limit [rad/s]"),
    "motor_tau": Range(0.0, zero_or_dt=1.0, dt_models=("full",), why="motor lag [s]; RK4 stability"),
    "kappa3": dataclasses.replace(_NONNEG, why="attitude gain (5.5)"),
    "kappa4": dataclasses.replace(_NONNEG, why="attitude gain (5.7)"),
    "gamma_a": dataclasses.replace(_NONNEG, why="attitude adaptation gain (5.8)"),
    "beta_a": dataclasses.replace(_NONNEG, why="attitude adaptation decay (5.8)"),
    "psi_a0": _ANY,
    "cmd_omega": dataclasses.replace(_POS, why="command-filter bandwidth [rad/s]"),
    "cmd_zeta": dataclasses.replace(_POS, why="command-filter damping"),
    # disturbances and sensing (quavjax/disturbance.py)
    "gust_std": dataclasses.replace(_NONNEG, why="a standard deviation"),
    "gust_omega": dataclasses.replace(_POS, why="gust corner frequency [rad/s]"),
    "noise_p": dataclasses.replace(_NONNEG, why="a standard deviation"),
    "noise_v": dataclasses.replace(_NONNEG, why="a standard deviation"),
    "noise_att": dataclasses.replace(_NONNEG, why="a standard deviation"),
    "noise_rate": dataclasses.replace(_NONNEG, why="a standard deviation"),
    "noise_period": dataclasses.replace(_POS, why="sensor sample period [s]"),
    "delay": Range(0.0, zero_or_dt=2.0, why="measurement delay [s]; RK4 stability of the Pade states"),
    "dist_seed": Range(0.0, 2.0**24, high_open=True, integer=True, why="the disturbance seed"),
}

# In a batch (simulate_batch), a NaN in one of these fields is not refused: every closed loop
# computes with it, so its sample comes out flagged non-finite (status 2) and the others are
# unchanged. A NaN elsewhere (a field read only through a comparison, or not read by this
# model) could give a plausible "ok" sample, so it is refused like any out-of-range value.
NAN_FLAGGED = ("kappa1", "kappa2", "K", "m", "g", "p0", "v0", "wind")


def range_of(name: str) -> Range:
    """The allowed range of a field (a field without an entry: any finite number)."""
    return RANGES.get(name, _ANY)


def describe_range(name: str, *, model=None, dt=None) -> str:
    return range_of(name).describe(model=model, dt=dt)


def _fmt(x) -> str:
    """A value as its own dtype prints it (float32 0.001 as 0.001, not 0.0010000000474974513)."""
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    return str(x[()])


def check_value(name: str, value, *, where: str = "params", model=None, dt=None) -> None:
    """ValueError naming ``where.name``, the value and the range when a concrete value (a
    number, or the 3 numbers of a vector field) is not allowed."""
    x = np.asarray(value, dtype=np.float64)
    r = range_of(name)
    bad = ~r.allowed(x, model=model, dt=dt)
    if np.any(bad):
        idx = np.argwhere(bad)[0]
        key = f"{where}.{name}" + (f"[{idx[-1]}]" if x.ndim else "")
        raise ValueError(f"{key} must be {r.describe(model=model, dt=dt)}, got {_fmt(x[tuple(idx)])}")


def check_support(name: str, dist, where: str, *, model=None, dt=None) -> None:
    """ValueError when the support of a (validated) ``mc.spec.Dist`` leaves the field's range:
    fixed and choice values are checked one by one, an interval distribution by the ends of
    what it can draw (``Dist.reach``: a normal's draws lie within 8.3 std of its mean; an
    infinite end, as a truncnormal's without bound, is never drawn but means draws without bound)."""
    r = range_of(name)
    desc = r.describe(model=model, dt=dt)
    if dist.kind in ("fixed", "choice"):
        vals = (dist.value,) if dist.kind == "fixed" else tuple(dist.values)
        for v in vals:
            if not r.allowed(v, model=model, dt=dt):
                raise ValueError(f"{where}: {name} must be {desc}, but this {dist.kind} distribution "
                                 f"takes the value {_fmt(v)}")
        return
    lo, hi = dist.reach() if hasattr(dist, "reach") else dist.support()
    lo = -math.inf if lo is None else lo
    hi = math.inf if hi is None else hi
    if r.integer:
        raise ValueError(f"{where}: {name} must be {desc}; draw it from a 'choice' of whole numbers, "
                         f"not a {dist.kind} distribution")

    def end_ok(x, is_low):
        if math.isinf(x):  # never drawn, but the draws are unbounded on that side
            bound = r.low if is_low else r.high
            return bound == x
        return bool(r.allowed(x))

    ok = end_ok(lo, True) and end_ok(hi, False)
    if ok and r.applies_dt(model, dt):  # 0 or >= k dt: an interval must lie above k dt
        ok = lo >= r.zero_or_dt * dt or (lo == hi == 0)
    if not ok:
        raise ValueError(f"{where}: {name} must be {desc}, but this {dist.kind} distribution draws from "
                         f"[{_fmt(lo)}, {_fmt(hi)}]"
                         + ("; bound it (e.g. truncnormal or uniform with low > 0)" if r.low == 0 else ""))


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def check_params(params, *, where: str = "params", batched: bool = False, model=None, dt=None,
                 fields=None) -> Optional[int]:
    """Check a Params (one parameter set, or with ``batched`` a batch with a leading sample axis)
    against ``RANGES``: shapes, then every concrete value (traced leaves, under jit / vmap /
    grad, are checked by shape only). ValueError naming the field, the value, the allowed range
    (and in a batch the sample). Returns the batch size (None for one parameter set).

    fields: check only these fields (default: all). model, dt: the rules that depend on them
    (motor_tau for the full model, delay), applied when given.
    """
    if not isinstance(params, Params):
        what = "a quavjax Params batch" if batched else "a quavjax Params (quavjax.paper_params())"
        raise ValueError(f"{where} must be {what}, got {type(params).__name__}")
    names = field_names() if fields is None else tuple(fields)
    leaves = {}
    for f in names:
        v = getattr(params, f)
        if not _is_traced(v):
            try:
                np.asarray(v, dtype=np.float64)
                v = np.asarray(v)
            except (TypeError, ValueError):
                raise ValueError(f"{where}.{f} must be {'numbers' if f in VECTOR_FIELDS else 'a number'}, "
                                 f"got {getattr(params, f)!r}") from None
        leaves[f] = v
    n = None
    for f, v in leaves.items():
        unit = (3,) if f in VECTOR_FIELDS else ()
        shape = tuple(np.shape(v))
        if not batched:
            if shape != unit:
                hint = ""
                if len(shape) == len(unit) + 1 and shape[1:] == unit:
                    hint = ("; it looks like a batch: simulate runs one parameter set (use "
                            "quavjax.simulate_batch, or jax.vmap over simulate)")
                raise ValueError(f"{where}.{f} must have shape {unit} ({'3 numbers' if unit else 'a scalar'}), "
                                 f"got shape {shape}{hint}")
            continue
        if shape == unit:
            continue
        if len(shape) != len(unit) + 1 or shape[1:] != unit:
            raise ValueError(f"{where}.{f} must have shape (N,{' 3' if unit else ''}) (or {unit} for a value shared "
                             f"by every sample), got shape {shape}")
        if n is None:
            n = shape[0]
        elif shape[0] != n:
            raise ValueError(f"{where}.{f} has {shape[0]} samples, other fields have {n}")
    if batched and fields is None:
        if n is None:
            raise ValueError(f"{where} has no sample axis (use params.broadcast_batch(p, n) or mc.sample)")
        if n == 0:
            raise ValueError(f"{where} is empty (0 samples): give at least one sample")
    for f, v in leaves.items():
        if _is_traced(v):
            continue
        r = range_of(f)
        x = v
        if batched and x.ndim and x.shape[0] > 1 and x.strides[0] == 0:
            x = x[:1]  # one value broadcast to every sample
        bad = ~r.allowed(x, model=model, dt=dt)
        if batched and f in NAN_FLAGGED:
            bad &= ~np.isnan(x)
        if not np.any(bad):
            continue
        idx = tuple(np.argwhere(bad)[0])
        key = f"{where}.{f}"
        if f in VECTOR_FIELDS:
            key += f"[{idx[-1]}]"
        extra = ""
        if batched:
            per_sample = x.ndim > (1 if f in VECTOR_FIELDS else 0) and x.shape[0] > 1
            n = x.shape[0] if n is None else n
            if per_sample:
                nbad = int(np.count_nonzero(bad.reshape(n, -1).any(axis=1)))
                extra = f" (sample {idx[0]}; {nbad} of {n} samples out of range)"
            else:
                extra = " (in every sample)"
        raise ValueError(f"{key} must be {r.describe(model=model, dt=dt)}, got {_fmt(x[idx])}{extra}")
    return n


def paper_params() -> Params:
    """The paper's Section 4 values (docs/equations.md), with its [choice]s: K = 0.25 per axis,
    p0 = 0.3·1, v0 = 0.5·1, yaw = pi/4, comparison law Gamma = 3, sigma = 2."""
    return Params().as_arrays()


def batch_size(params: Params) -> int:
    """Leading sample-axis length of a batched Params (scalars have shape (N,))."""
    return int(jnp.shape(params.kappa1)[0])


def broadcast_batch(params: Params, n: int) -> Params:
    """Give every leaf a leading axis of length n (scalars (n,), vectors (n, 3))."""
    p = params.as_arrays()

    def bc(name, x):
        target = (n, 3) if name in VECTOR_FIELDS else (n,)
        return jnp.broadcast_to(x, target)

    return Params(**{f: bc(f, getattr(p, f)) for f in field_names()})
