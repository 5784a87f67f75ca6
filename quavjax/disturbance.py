"""Disturbances and sensing: gusts, measurement noise and measurement delay.

Every number lives in Params (gust_std, gust_omega, noise_p, noise_v, noise_att, noise_rate,
noise_period, delay, dist_seed; all zero = off, the default). Which parts are compiled in is
the static ``Spec`` carried in ``sim.Setup.disturbance`` (None = off: the closed loop is then
exactly the undisturbed one, same operations, same bits). ``spec_for(params)`` builds it from
concrete params (what ``simulate(disturbance="auto")`` does).

Randomness [choice: a counter-based generator, not jax.random]: every random number is a pure
function of (dist_seed, stream, index, channel), hashed with the bijective 32-bit mixer
"lowbias32" (C. Wellons' hash-prospector; every output bit flips with probability ~1/2 per
input bit), 24 bits per uniform; normals are Irwin-Hall sums of 12 uniforms (bounded at 6
sigma, no transcendental functions). So a run is a deterministic function
of its seed, the same under jit and vmap, in float32 and float64 (same integer draws), and
for any dt. Why not jax.random (threefry) keyed by fold_in: drawn inside every RK4 stage it
made the loop 10-60x slower under vmap on CPU (measured: 0.13 M against 8.6 M sample-steps/s
for the paper's loop) and compiles for seconds. ``run_key`` still gives a jax.random key
from the same seed for code that wants one.

Gusts [choice: sum of sinusoids, a deterministic function of time, so RK4 integrates it like
any smooth input; random-frequency spectral method]: per axis a,
    g_a(t) = sum_{k<n} A_a sin(w_ak t + phi_ak),  A_a = gust_std_a sqrt(2/n),
    phi_ak = 2 pi u1,  w_ak = gust_omega u / (1 - u), u = 0.95 u2,  u1, u2 ~ U(0, 1) (stream 1),
n = N_GUST = 8. Frequencies drawn with density gust_omega / (gust_omega + w)^2 (cut at
19 gust_omega) give in expectation a spectrum with corner gust_omega and the w^-2 roll-off of
a first-order (Dryden-type) gust filter; random phases make the sum close to Gaussian. The
time mean-square of g_a is exactly gust_std_a^2 (distinct frequencies), per sample. Added to
dv/dt (2.3) as an acceleration [m/s^2], on top of the constant `wind` (a gust velocity w_g
through the drag of (2.3) is the acceleration K w_g / m).

Measurement noise [choice: Gaussian samples z_j ~ N(0, 1) (stream 2, index j) at the
sensor instants j * noise_period, linearly interpolated in time]: n(t) = std * ((1 - f) z_j + f z_{j+1}). It is a
continuous function of t, so every RK4 stage sees a consistent value and the realisation does
not depend on dt (a per-step zero-order hold cannot be written as f(t, y) under RK4: the last
stage of step k and the first of step k+1 are evaluated at the same t). Between instants the
variance dips (to half at mid-interval). Channels: p, v (read by the position controller) and,
in the full model, eta1, Omega (read by the attitude controller).

Measurement delay [choice: second-order Pade approximant of exp(-s delay) on p and v, two
states per channel]: a x'' + (delay/2) x' + x = u with a = delay^2/12, measurement
y = u - delay x'; x(0) = u(0), x'(0) = 0. Poles (-3 +- i sqrt 3)/delay: RK4 needs
delay >= 2 dt (checked). Noise is added after the delay. The attitude sensors have no delay.

Cost [issue 14]: ``gust`` and ``unit_noise`` compute these definitions from t, and that is what
``simulate``, the adaptive (dopri5) loop and the analyses use. The Monte Carlo RK4 loop
(quavjax.mc.engine) instead computes the disturbance once per step for its three RK4 times
(a Frame, carried in its scan) from per-run constants: each sinusoid evaluated once per step
(at t_k + dt; the value at t_k + dt/2 from the half-angle identity); noise samples hashed once
per sensor instant and kept in a window; the Pade gains once. The same values to rounding,
still a function of the seed and of t only (not of dt, chunk or block layout); see "the time
loop's fast path" below.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import trig
from .integrate import stored

N_GUST = 8  # sinusoids per axis
_U_MAX = 0.95  # frequency quantile cap: w <= 19 gust_omega
SEED_MAX = 2**24  # integers are exact below this in float32
MAX_CHANNELS = 12  # noise channels: p, v (position loop), eta1, Omega (full model)

GUST_FIELDS = ("gust_std",)
NOISE_FIELDS = ("noise_p", "noise_v", "noise_att", "noise_rate")
DELAY_FIELDS = ("delay",)


@dataclasses.dataclass(frozen=True)
class Spec:
    """Static structure of the disturbance model: which parts are compiled in.

    n_gust: sinusoids per axis (0 = no gusts). noise: measurement noise on. delay: Pade delay
    states on p, v. A pytree with no leaves: it changes the jit cache key, never a value.
    """

    n_gust: int = N_GUST
    noise: bool = True
    delay: bool = True

    def __post_init__(self):
        if not (isinstance(self.n_gust, int) and self.n_gust >= 0):
            raise ValueError(f"disturbance n_gust must be an int >= 0, got {self.n_gust!r}")


jax.tree_util.register_dataclass(Spec, data_fields=[], meta_fields=["n_gust", "noise", "delay"])


class Sensor(NamedTuple):
    """Delay states of the p, v measurement channels (sim.State.inner.sensor), each a pair
    (p channels (3,), v channels (3,))."""

    x: tuple  # ((3,), (3,))
    dx: tuple  # ((3,), (3,))


def _arr(params, name):
    return np.asarray(getattr(params, name), dtype=float)


def is_traced(params) -> bool:
    """True when some leaf is a JAX tracer (simulate called under jit / vmap / grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(params))


def spec_for(params, dt: float | None = None):
    """The Spec that covers concrete (possibly batched) params: each part on iff some sample
    sets it; None when everything is off. Also checks the disturbance fields (ValueError).
    Traced params (under jit / vmap / grad) cannot be inspected: None (pass a Spec or True)."""
    if is_traced(params):
        return None
    gust = any(np.any(_arr(params, f) != 0) for f in GUST_FIELDS)
    noise = any(np.any(_arr(params, f) != 0) for f in NOISE_FIELDS)
    delay = any(np.any(_arr(params, f) != 0) for f in DELAY_FIELDS)
    if not (gust or noise or delay):
        return None
    spec = Spec(n_gust=N_GUST if gust else 0, noise=noise, delay=delay)
    check(params, spec, dt)
    return spec


def make_spec(disturbance, params, dt: float | None = None):
    """Resolve simulate's `disturbance` argument: "auto" (spec_for; off for traced params),
    True (all parts), False / None (off: disturbance fields ignored), a dict of Spec fields,
    or a Spec."""
    if isinstance(disturbance, str):
        if disturbance != "auto":
            raise ValueError(f"disturbance must be 'auto', True, False, None, a dict or a Spec, got {disturbance!r}")
        if params is None:
            raise ValueError("disturbance='auto' needs concrete params; pass a Spec, True or None")
        return spec_for(params, dt)
    if disturbance is None or disturbance is False:
        return None
    if disturbance is True:
        spec = Spec()
    elif isinstance(disturbance, dict):
        unknown = set(disturbance) - {"n_gust", "noise", "delay"}
        if unknown:
            raise ValueError(f"disturbance has no key(s) {sorted(unknown)}; keys are n_gust, noise, delay")
        spec = Spec(**disturbance)
    elif isinstance(disturbance, Spec):
        spec = disturbance
    else:
        raise ValueError(f"disturbance must be 'auto', True, False, None, a dict or a Spec, got {disturbance!r}")
    if params is not None:
        check(params, spec, dt)
    return spec


def check(params, spec: Spec, dt: float | None = None) -> None:
    """Boundary checks on concrete params (ValueError naming the field and its range, from
    quavjax.params.RANGES); skipped for traced params. The fields are checked whether or not
    ``spec`` compiles their part in (a negative standard deviation means nothing either way)."""
    if is_traced(params):
        return
    from .params import check_params

    check_params(params, batched=_batched(params), dt=dt, fields=DIST_FIELDS)


DIST_FIELDS = GUST_FIELDS + ("gust_omega",) + NOISE_FIELDS + ("noise_period",) + DELAY_FIELDS + ("dist_seed",)


def _batched(params) -> bool:
    return np.ndim(getattr(params, "kappa1")) > 0


def run_key(params):
    """A jax.random key from the run's integer-valued seed leaf (traced; vmappable)."""
    return jax.random.key(jnp.asarray(params.dist_seed).astype(jnp.uint32))


def run_seeds(n: int, offset: int = 0) -> np.ndarray:
    """Distinct seeds offset, ..., offset + n - 1 for a batch (as floats for the Params leaf)."""
    if not (0 <= offset and offset + n <= SEED_MAX):
        raise ValueError(f"seeds must lie in [0, 2**24): offset={offset}, n={n}")
    return np.arange(offset, offset + n, dtype=float)


_GOLD = 0x9E3779B9
STREAM_GUST, STREAM_NOISE = 1, 2


def _mix32(x):
    """lowbias32: a bijective avalanche hash of uint32."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def uniforms(seed, stream: int, index, n: int, dtype):
    """(n,) uniforms in (0, 1), a pure function of (seed, stream, index, channel 0..n-1).
    seed: the integer-valued float leaf dist_seed; index: an integer array ()."""
    return ((_hashes(seed, stream, index, np.arange(n)) >> 8).astype(dtype) + 0.5) * (1.0 / 2**24)


def _hashes(seed, stream: int, index, counters):
    """lowbias32 hashes of (seed, stream, index, c) for every integer c in `counters`."""
    s = jnp.asarray(seed).astype(jnp.uint32)
    h = _mix32(s ^ _mix32(jnp.uint32(stream * _GOLD % 2**32)))
    h = _mix32(h ^ _mix32(jnp.asarray(index).astype(jnp.uint32) + jnp.uint32(_GOLD)))
    return _mix32(h + jnp.asarray(counters, jnp.uint32) * jnp.uint32(_GOLD))


def normals(seed, stream: int, index, n: int, dtype):
    """(n,) approximately standard normals: Irwin-Hall sums of 12 16-bit uniforms minus 6
    (mean 0, variance 1, bounded at +-6; no transcendental functions, so cheap per stage)."""
    # normal c uses counters c, c + MAX_CHANNELS, ..., so channel c is the same for any n
    h = _hashes(seed, stream, index, np.arange(6)[:, None] * MAX_CHANNELS + np.arange(n)[None, :])
    # the 12 integers in [0, 65535] summed as integers (exact, < 2**20) and converted once: the
    # same value as summing them as floats (every partial sum is an integer below 2**24)
    halves = (h & jnp.uint32(0xFFFF)) + (h >> 16)
    total = (halves[0] + halves[1] + halves[2] + halves[3] + halves[4] + halves[5]).astype(dtype)
    return (total + 6.0) * (1.0 / 65536.0) - 6.0


def gust_components(params, n: int):
    """(A, w, phi), each (3, n): the run's sinusoids (module docstring)."""
    dtype = jnp.asarray(params.gust_omega).dtype
    u = uniforms(params.dist_seed, STREAM_GUST, 0, 6 * n, dtype).reshape(2, 3, n)
    A = params.gust_std[:, None] * math.sqrt(2.0 / n) + 0.0 * u[0]
    uf = _U_MAX * u[1]
    w = params.gust_omega * uf / (1.0 - uf)
    return A, w, (2.0 * math.pi) * u[0]


# sin for the gust sinusoids: trig.sine (float32: a reduction and polynomials). In the fusion that
# sums A sin(w t + phi) over the sinusoids, XLA's CPU backend compiled jnp.sin to scalar code (no
# vector instructions in its LLVM IR): 4.2-4.7 ns against 0.6-0.7 ns per element for trig.sine (ad
# hoc, 2026-12-21, a (1024, 3, 8) float32 batch; in a plain elementwise loop jnp.sin ran at 1.3 ns).
sine = trig.sine


def _sum_last(x):
    """Sum over the last axis, written out (stays in one fusion on XLA CPU)."""
    total = x[..., 0]
    for i in range(1, x.shape[-1]):
        total = total + x[..., i]
    return total


def _sinusoids(A, w, phi, t):
    """(3, n): A sin(w t + phi), each sinusoid of each axis."""
    return A * sine(w * t + phi)


def gust(t, params, spec: Spec, stage=None):
    """Gust acceleration (3,) at time t [m/s^2]; zeros when spec.n_gust == 0. stage: the
    disturbance at t (a Stage of the time loop's fast path, below), or None: computed from t."""
    if not spec.n_gust:
        return jnp.zeros(3, jnp.asarray(params.gust_omega).dtype)
    if stage is not None:
        return stage.gust
    return _sum_last(_sinusoids(*gust_components(params, spec.n_gust), t))


def unit_noise(t, params, channels: int = 12):
    """(channels,) linearly interpolated N(0, 1) samples at the sensor instants (see above)."""
    dtype = jnp.asarray(params.noise_period).dtype
    s = t / params.noise_period
    j = jnp.floor(s)
    f = s - j
    ji = j.astype(jnp.int32)
    z0 = normals(params.dist_seed, STREAM_NOISE, ji, channels, dtype)
    z1 = normals(params.dist_seed, STREAM_NOISE, ji + 1, channels, dtype)
    return (1.0 - f) * z0 + f * z1


def init_sensor(params) -> Sensor:
    return Sensor((params.p0, params.v0), (jnp.zeros_like(params.p0), jnp.zeros_like(params.v0)))


def _pade_gains(delay):
    """(12 / delay^2, 6 / delay), both 0 when delay = 0: the (2,2) Pade equation's gains."""
    on = delay > 0
    inv = jnp.where(on, 1.0 / jnp.where(on, delay, 1.0), 0.0)
    return 12.0 * inv * inv, 6.0 * inv


def _pade(u, s: Sensor, delay, gains=None):
    """(delayed measurement y, d Sensor/dt) of the (2,2) Pade delay; y = u when delay = 0.
    u, y: pairs (p (3,), v (3,)), kept apart (as Sensor's states): concatenated to (6,) and
    sliced back, the delayed loop ran 1.1-1.2x slower on XLA CPU (ad-hoc A/B, 2026-12-21).
    gains: _pade_gains(delay) when the caller has them (computed once per run)."""
    a, b = _pade_gains(delay) if gains is None else gains
    ddx = tuple(a * (ui - xi) - b * dxi for ui, xi, dxi in zip(u, s.x, s.dx))
    # y = u exactly when delay = 0 without a select: the gains are 0 there, so dx stays 0 and
    # u - 0 * 0 = u (tests/test_disturbance.py: delay compiled in and zero is bit-identical). The
    # select jnp.where(delay > 0, ..., u) cost XLA CPU 1.2x the delayed loop's wall time (ad-hoc
    # in-process A/B, simulate_batch N = 16,384, 2,000 steps, 2026-12-25; benchmarks/sensor_differential.py)
    y = tuple(ui - delay * dxi for ui, dxi in zip(u, s.dx))
    return y, Sensor(s.dx, ddx)


def measure(t, p, v, sensor, params, spec: Spec, *, attitude: bool = False, stage=None):
    """What the controllers read: (p_m, v_m, att_noise (6,) or None, d sensor/dt).

    attitude=True (full model): also att_noise = [noise on eta1 (3), on Omega (3)].
    stage: the disturbance at t (a Stage of the time loop's fast path, below), or None: every
    value computed from t."""
    dsensor = sensor
    if spec.delay:
        gains = None if stage is None else stage.pade
        (p, v), dsensor = _pade((p, v), sensor, params.delay, gains)
    att_noise = None
    if spec.noise:
        n_p, n_v, n_att = _scaled_noise(unit_noise(t, params, 12 if attitude else 6), params) if stage is None \
            else stage.noise
        p = p + n_p
        v = v + n_v
        if attitude:
            att_noise = n_att
    return p, v, att_noise, dsensor


def _scaled_noise(z, params):
    """The measurement noise from unit noise z: (on p (3), on v (3), on [eta1, Omega] (6) or ())."""
    return _stacked(_scaled_channels(_split(z), params))


def _split(z):
    """The channels of a (channels,) noise vector as a tuple of scalars (under vmap, (B,) arrays)."""
    return tuple(z[c] for c in range(z.shape[-1]))


def _stacked(parts):
    """The parts of _scaled_channels as vectors: (3,), (3,), (6,) or ()."""
    return tuple(jnp.stack(x) if x else () for x in parts)


def _scaled_channels(z, params):
    """_scaled_noise of unit noise given as channel scalars z (a tuple): (on p, on v, on [eta1, Omega]
    or ()), each a tuple of scalars."""

    def part(scale, lo):
        return tuple(scale[c] * z[lo + c] for c in range(3))

    att = part(params.noise_att, 6) + part(params.noise_rate, 9) if len(z) == 12 else ()
    return part(params.noise_p, 0), part(params.noise_v, 3), att


# --- the time loop's fast path: per-run constants, a carry between steps, one frame per step ----
#
# A fixed-step RK4 loop (quavjax.mc.engine) evaluates the vector field at t_k, t_k + dt/2 (twice)
# and t_k + dt. ``prepare`` computes once per run what does not depend on t (the gust sinusoids'
# amplitudes, frequencies and phases, the half-angle factors, the Pade gains). The
# carry holds the Frame of the current step (the disturbance at its three RK4 times) and what the
# next frame is made from; ``advance`` returns the current frame and computes the next one. (The
# frame is carried, not recomputed where it is used: XLA CPU would fuse its arithmetic into each
# RK4 stage that reads it.) Each stage gets its row as a Stage (``stage``, ``later_stages``),
# chosen when the loop is traced: a select by stage time at run time made the noisy loop 2x
# slower on XLA CPU. The values are the definitions above (``gust``, ``unit_noise`` from t) to
# rounding: a function of the seed and of t only, not of dt, of the step count, of the chunk or
# block layout.
#
# Gusts: each step evaluates every sinusoid once, S_i(t_k + dt) = A_i sin(w_i (t_k + dt) + phi_i)
# (``_sinusoids``, as ``gust`` does). The value at t_k + dt/2 comes from the half-angle identity
#     sin(theta) + sin(theta + 2 delta) = 2 cos(delta) sin(theta + delta),  delta = w dt / 2,
# as H(t_k) + H(t_k + dt), H(t) = sum_i S_i(t) / (2 cos(delta_i)) per axis, the factor computed
# once per run; each step sums its S_i twice (the gust, and H: _gust_sums) and carries the two
# (3,) sums to the next step, whose t_k values they are. (Carrying the (3, n) sinusoids instead
# cost XLA CPU two copies of them per step: with XLA's reduce for the sums either way the gust
# loop ran 1.05x slower; with the sums written out as strided adds, 1.09x; ad-hoc A/B,
# simulate_batch, N = 8,192, 1,000 steps, 2026-12-22.) Exact in real arithmetic, and off the
# definition by a few u A_i in floating point (u the unit roundoff), below the |w t| u A_i that
# the rounding of the argument moves the definition itself by. Nothing accumulates from step to
# step (each step's values come from t), so there is no anchor, no drift and no conditional
# (tests/test_disturbance.py checks the bound, float32 and float64, against a NumPy reference of
# the definition). It replaced phasors advanced by a rotation per step and
# re-anchored every 64 steps: the gust loop ran 1.19-1.37x faster on 2 devices, 1.67x on one
# (ad-hoc A/B in one process, simulate_batch, N = 16,384, 2,000 steps, 2026-12-21).
#
# Noise: the window (z_J, z_J+1, z_J+2) of sensor samples, J = floor(t_k / noise_period), is
# carried; it moves only when t_k passes a sensor instant, and then hashes one new sample
# (under vmap: for the whole block, at the steps where some sample of the block passes one;
# when they share a noise period, once per sensor period; with periods spread over the block,
# at nearly every step, still one sample instead of the two that ``unit_noise`` hashes at each
# of the four stages). The noise values are also scaled (noise_p z, ...) once per
# step, not per stage. A stage at t in [t_k, t_k + dt]
# reads z_j, z_j+1 (j = floor(t / noise_period)) from the window with the interpolation of
# ``unit_noise``, the same arithmetic. That needs noise_period >= dt (then j <= J + 1, or J + 2
# by rounding right at an instant, where the weight of the sample beyond the window is a
# rounding error); a sample with a shorter period gets its stage values from ``unit_noise``
# itself (computed only at the steps where its block holds such a sample). The window, the rows and
# their scaling are kept channel by channel, a tuple of scalars (under vmap, (B,) arrays), and
# stacked into (3,) vectors only where a stage reads them: as (channels,) vectors (under vmap
# (B, 6) arrays, a sample per row) the noisy loop ran 1.03-1.14x slower on XLA CPU (three ad-hoc
# in-process A/Bs, simulate_batch, N = 16,384, 2,000 steps, 4-10 rounds, 2026-12-25; the 10-round one
# 1.04x min, 1.06x median). The arithmetic per
# channel is the same; XLA compiles it a little differently (the frames moved by up to 1 ulp), and
# benchmarks/noise_differential.py finds every configuration with noise within rounding of the
# definition at every stage.

class Prep(NamedTuple):
    """Per-run constants of the fast path (() where the part is off)."""

    gust: tuple  # (A, w, phi, 1 / (2 cos(w dt / 2))), each (3, n)
    noise: tuple  # (noise_period, noise_period >= dt)
    pade: tuple  # _pade_gains(delay)


class Frame(NamedTuple):
    """One step's disturbance: values at t_k, t_k + dt/2, t_k + dt (rows 0, 1, 2)."""

    gust: tuple  # three (3,): the gust at each time, or ()
    noise: tuple  # three (noise on p, on v, on the attitude sensors or ()), each a tuple of channel scalars
    #               (_scaled_channels; stage() stacks them into _scaled_noise's vectors), or ()
    pade: tuple  # the Pade gains, or ()


class Stage(NamedTuple):
    """The disturbance at one RK4 stage time (what ``gust`` and ``measure`` read)."""

    gust: Any  # (3,) or ()
    noise: Any  # (noise on p (3), on v (3), on [eta1, Omega] (6) or ()), or ()
    pade: Any  # the Pade gains, or ()


class Carry(NamedTuple):
    """Carried from step k to step k + 1 (sim-independent: not part of the ODE state)."""

    frame: Frame  # step k's frame
    gust: tuple  # (H(t_k + dt),): sum_i S_i / (2 cos(delta_i)) at t_k + dt, (3,), or ()
    noise: tuple  # (J int32, (z_J, z_J+1, z_J+2) each a tuple of channel scalars): the window of step k, or ()


STAGE_ROWS = (0, 1, 1, 2)  # RK4's stages k1..k4 are at t_k, t_k + dt/2, t_k + dt/2, t_k + dt


def stage(frame, i: int):
    """The Stage of RK4 stage i (0..3) of the step of ``frame``; None when frame is None."""
    if frame is None:
        return None
    r = STAGE_ROWS[i]
    noise = _stacked(frame.noise[r]) if frame.noise else ()
    return Stage(frame.gust[r] if frame.gust else (), noise, frame.pade)


def later_stages(f, frame):
    """f(t, y, stage) as the f(t, y) of integrate.rk4_increment(..., k1=k1): its calls are the
    stages k2, k3, k4 in this order (each needs the previous one's result), so the i-th call
    gets stage(frame, i + 1). More calls than three raise (the stage would be unknown)."""
    if frame is None:
        return lambda t, y: f(t, y, None)
    calls = iter((1, 2, 3))

    def g(t, y):
        i = next(calls, None)
        if i is None:
            raise RuntimeError("later_stages: called more than three times (RK4 has stages k2, k3, k4)")
        return f(t, y, stage(frame, i))

    return g


def _channels(model: str) -> int:
    return 12 if model == "full" else 6


def prepare(params, spec, dt: float):
    """The per-run constants of the fast path (Prep), or None when no disturbance is compiled in."""
    if spec is None:
        return None
    gust_p, noise_p, pade_p = (), (), ()
    if spec.n_gust:
        A, w, phi = gust_components(params, spec.n_gust)
        gust_p = (A, w, phi, 0.5 / jnp.cos(w * (0.5 * dt)))
    if spec.noise:
        noise_p = (params.noise_period, params.noise_period >= dt)
    if spec.delay:
        pade_p = _pade_gains(params.delay)
    return Prep(gust_p, noise_p, pade_p)


def _gust_sums(S, half_angle):
    """(gust, H) from the sinusoids S (3, n) at one time: their sum per axis, and the sum of
    S / (2 cos(delta)) (the half-angle terms, above). On the CPU each as a product with a vector of
    ones (under vmap one matrix-vector product over the block): XLA CPU's reduce over the n = 8
    sinusoids of a (B, 3, 8) block cost about as much as their 24 sines (fusion_time.py), and the
    product ran the gust loop in 0.95x the wall time (ad-hoc in-process A/B, simulate_batch, N =
    16,384, 2,000 steps, 8 rounds, 2026-12-25; benchmarks/gust_differential.py: within rounding);
    elsewhere XLA's reduce."""

    def cpu(S, half_angle):
        ones = jnp.ones(S.shape[-1], S.dtype)
        return S @ ones, (S * half_angle) @ ones

    def other(S, half_angle):
        return jnp.sum(S, axis=-1), jnp.sum(S * half_angle, axis=-1)

    return jax.lax.platform_dependent(S, half_angle, cpu=cpu, default=other)


def _frame(prep, params, k, dt, gust_in, noise_in, *, anchor: bool):
    """(Frame of step k, the gust sums at t_k + dt, the noise window of step k). gust_in: the
    gust and H (below) at t_k, from the previous step (computed from t_k when
    anchor=True: the first step); noise_in: the window of step k - 1 (moved here to
    J = floor(t_k / noise_period))."""
    dtype = jnp.asarray(params.gust_omega).dtype
    t = jnp.asarray(k).astype(dtype) * dt  # the times RK4 evaluates at (integrate.rk4_increment)
    times = (t, t + 0.5 * dt, t + dt)
    gust_rows, noise_rows, gust_out, noise_out = (), (), (), ()
    if prep.gust:
        A, w, phi, half_angle = prep.gust
        if anchor:
            S0 = _sinusoids(A, w, phi, t)
            g0, H0 = _gust_sums(S0, half_angle)
        else:  # the previous step's sums at t_{k-1} + dt
            g0, H0 = gust_in
        # written to memory once (integrate.stored): the sinusoids are no loop output (only their sums
        # are carried), and sinusoids that are none were inlined by XLA CPU into every (B, 3) fusion
        # reading them, sines in scalar code (seen in a scan unrolled twice: 7x slower with gusts)
        S1 = stored(t, _sinusoids(A, w, phi, t + dt))
        g1, H1 = _gust_sums(S1, half_angle)
        gust_rows = (g0, H0 + H1, g1)
        gust_out = (H1,)
    if prep.noise:
        period, fast = prep.noise
        J, W = noise_in
        channels = len(W[0])
        j0 = jnp.floor(t / period).astype(jnp.int32)

        def move(st):  # the window one sensor instant on (or a jump): one new sample
            _, base, win = st
            base = jnp.maximum(base + 1, j0 - 2)
            new = _split(normals(params.dist_seed, STREAM_NOISE, base + 2, channels, dtype))
            return (fast & (base < j0), base, (win[1], win[2], new))

        _, J, W = jax.lax.while_loop(lambda st: st[0], move, (fast & (J < j0), J, W))

        def from_window(tt):  # unit_noise(tt) read from the window (the same interpolation)
            s = tt / period
            j = jnp.floor(s)
            f = s - j
            i = j.astype(jnp.int32) - J  # 0 or 1; 2 only by rounding at a sensor instant
            up = i >= 1
            f = jnp.where(i >= 2, f + 1.0, f)
            return tuple((1.0 - f) * jnp.where(up, b, a) + f * jnp.where(up, c, b) for a, b, c in zip(*W))

        def direct(st):  # noise_period < dt: unit_noise itself
            # the times pass through the loop's flag: loop-invariant, XLA would hoist this out of
            # the loop and compute it at every step
            ts = [jnp.where(st[0], tt, t) for tt in times]
            return (jnp.zeros_like(st[0]), tuple(_split(unit_noise(tt, params, channels)) for tt in ts))

        rows = tuple(from_window(tt) for tt in times)
        _, rows = jax.lax.while_loop(lambda st: st[0], direct, (~fast, rows))
        noise_rows = tuple(_scaled_channels(z, params) for z in rows)
        noise_out = (J, W)
    return Frame(gust_rows, noise_rows, prep.pade), gust_out, noise_out


def init_carry(prep, params, k, dt: float, *, model: str = "intermediary"):
    """The carry of step k (an integer; t_k = k dt), or () when prep is None. model: which
    sensors are noisy (the full model's attitude sensors too)."""
    if prep is None:
        return ()
    dtype = jnp.asarray(params.gust_omega).dtype
    noise_in = ()
    if prep.noise:
        J = jnp.floor(jnp.asarray(k).astype(dtype) * dt / prep.noise[0]).astype(jnp.int32)
        noise_in = (J, tuple(_split(normals(params.dist_seed, STREAM_NOISE, J + i, _channels(model), dtype))
                             for i in range(3)))
    return Carry(*_frame(prep, params, k, dt, (), noise_in, anchor=True))


def advance(prep, carry, k, params, dt: float):
    """(Frame of step k, carry of step k + 1); (None, carry) when prep is None. k: the step
    index (int32)."""
    if prep is None:
        return None, carry
    # the gust and H at t_{k+1} are this frame's at t_k + dt (the same sinusoids)
    gust_in = (carry.frame.gust[2],) + carry.gust if carry.gust else ()
    return carry.frame, Carry(*_frame(prep, params, k + 1, dt, gust_in, carry.noise, anchor=False))
