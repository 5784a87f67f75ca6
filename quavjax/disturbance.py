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
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
    """Delay states of the p, v measurement channels (sim.State.inner.sensor)."""

    x: jnp.ndarray  # (6,)
    dx: jnp.ndarray  # (6,)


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
    lo = (h & jnp.uint32(0xFFFF)).astype(dtype)
    hi = (h >> 16).astype(dtype)
    total = jnp.sum(lo, axis=0) + jnp.sum(hi, axis=0)  # 12 integers in [0, 65535]
    return (total + 6.0) * (1.0 / 65536.0) - 6.0


def gust_components(params, n: int):
    """(A, w, phi), each (3, n): the run's sinusoids (module docstring)."""
    dtype = jnp.asarray(params.gust_omega).dtype
    u = uniforms(params.dist_seed, STREAM_GUST, 0, 6 * n, dtype).reshape(2, 3, n)
    A = params.gust_std[:, None] * math.sqrt(2.0 / n) + 0.0 * u[0]
    uf = _U_MAX * u[1]
    w = params.gust_omega * uf / (1.0 - uf)
    return A, w, (2.0 * math.pi) * u[0]


def gust(t, params, spec: Spec):
    """Gust acceleration (3,) at time t [m/s^2]; zeros when spec.n_gust == 0."""
    if not spec.n_gust:
        return jnp.zeros(3, jnp.asarray(params.gust_omega).dtype)
    A, w, phi = gust_components(params, spec.n_gust)
    return jnp.sum(A * jnp.sin(w * t + phi), axis=-1)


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
    u = jnp.concatenate([params.p0, params.v0])
    return Sensor(u, jnp.zeros_like(u))


def _pade(u, s: Sensor, delay):
    """(delayed measurement y, d Sensor/dt) of the (2,2) Pade delay; y = u when delay = 0."""
    on = delay > 0
    inv = jnp.where(on, 1.0 / jnp.where(on, delay, 1.0), 0.0)
    ddx = 12.0 * inv * inv * (u - s.x) - 6.0 * inv * s.dx
    y = jnp.where(on, u - delay * s.dx, u)
    return y, Sensor(s.dx, ddx)


def measure(t, p, v, sensor, params, spec: Spec, *, attitude: bool = False):
    """What the controllers read: (p_m, v_m, att_noise (6,) or None, d sensor/dt).

    attitude=True (full model): also att_noise = [noise on eta1 (3), on Omega (3)]."""
    dsensor = sensor
    if spec.delay:
        y, dsensor = _pade(jnp.concatenate([p, v]), sensor, params.delay)
        p, v = y[:3], y[3:]
    att_noise = None
    if spec.noise:
        z = unit_noise(t, params, 12 if attitude else 6)
        p = p + params.noise_p * z[0:3]
        v = v + params.noise_v * z[3:6]
        if attitude:
            att_noise = jnp.concatenate([params.noise_att * z[6:9], params.noise_rate * z[9:12]])
    return p, v, att_noise, dsensor
