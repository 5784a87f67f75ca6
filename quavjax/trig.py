"""Float32 sin and arctan2 written in jnp, for the loops where XLA's CPU backend compiles its own
to scalar code.

Inside the closed loop's large fusions XLA CPU (jaxlib 0.10.2) compiled float32 sin to scalar
code (the gusts' summing fusion: 4.2-4.7 ns per element, against 0.6-0.7 ns for ``sine`` here) and
called libm's scalar ``atanf`` per element for (4.1)'s arctan / arcsin (24 calls per 8-wide loop
iteration in the LLVM IR of one ideal_attitude fusion); measured ad hoc, 2026-12-21. In the full
model the arctan2 below was then inlined, as scalar code, into (B, 3)-shaped fusions (about six per
evaluation, each the stack of the three angles); the loop now writes the angles to memory first
(integrate.stored, see full.realise), and the fusions computing them are (B,)-shaped and
vectorised (LLVM IR, ad hoc). Float64 keeps jnp's functions: each function here returns
``jnp.<name>(x)`` unless its input is float32.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

# sin: Cody-Waite reduction by pi/2 (its leading part has 8 significant bits, so n * _PIO2[0] is
# exact for |n| < 2**16), then the minimax polynomials of Cephes' sinf / cosf on [-pi/4, pi/4].
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
# arctan: Cephes' atanf minimax polynomial on [0, tan(pi/8)], the argument reduced to it by
# atan(t) = pi/4 + atan((t - 1) / (t + 1)) for t in (tan(pi/8), 1]
_ATAN32 = (-3.33329491539e-1, 1.99777106478e-1, -1.38776856032e-1, 8.05374449538e-2)
_TAN_PI_8 = 0.4142135623730950


def sine(x):
    """sin(x): jnp.sin, but in float32 the reduction and polynomials above: within 1.1e-7 of
    sin(x) for |x| <= 1e6 (2 ulps of 1, where the rounding of x itself moves sin(x) by up to
    |x| u = 0.03; tests/test_trig.py). Near 2**23, where neighbouring float32 arguments
    lie a radian apart and there is no phase left, the quadrant can be one off; the reduced
    argument is clipped to [-2.5, 2.5], where both polynomials stay within [-1, 1], so the value
    does for every x (not sin(x) there)."""
    if x.dtype != jnp.float32:
        return jnp.sin(x)
    n = jnp.round(x * (2.0 / math.pi))
    r = jnp.clip(((x - n * _PIO2[0]) - n * _PIO2[1]) - n * _PIO2[2], -2.5, 2.5)
    r2 = r * r
    s = r + r * r2 * (_SIN32[0] + r2 * (_SIN32[1] + r2 * _SIN32[2]))
    c = 1.0 - 0.5 * r2 + r2 * r2 * (_COS32[0] + r2 * (_COS32[1] + r2 * _COS32[2]))
    q = n.astype(jnp.int32) & 3  # the quadrant: sin, cos, -sin, -cos of r
    v = jnp.where((q & 1) == 1, c, s)
    return jnp.where(q >= 2, -v, v)


def arctan2(y, x):
    """atan2(y, x) in (-pi, pi]: jnp.arctan2, but in float32 the ratio of the smaller to the larger
    of |y|, |x| (in [0, 1], no overflow) through the polynomial above and the octant's reflections;
    within 2.7e-7 of atan2 (about 1 ulp of pi; tests/test_trig.py). Zeros, infinities and signed
    zeros as IEEE atan2 (atan2(+-0, -0) = +-pi, atan2(+-inf, -inf) = +-3 pi/4, ...); NaN in, NaN out."""
    y, x = jnp.asarray(y), jnp.asarray(x)
    if jnp.result_type(y, x) != jnp.float32:
        return jnp.arctan2(y, x)
    ay, ax = jnp.abs(y), jnp.abs(x)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = jnp.where(hi == 0, 0.0, jnp.where(lo == hi, 1.0, lo / jnp.where(hi == 0, 1.0, hi)))  # inf / inf: 1
    big = t > _TAN_PI_8
    u = jnp.where(big, (t - 1.0) / (t + 1.0), t)
    z = u * u
    p = u + u * z * (_ATAN32[0] + z * (_ATAN32[1] + z * (_ATAN32[2] + z * _ATAN32[3])))
    a = jnp.where(big, math.pi / 4 + p, p)  # atan(lo / hi) in [0, pi/4]
    a = jnp.where(ay > ax, math.pi / 2 - a, a)
    a = jnp.where(jnp.signbit(x), math.pi - a, a)
    return jnp.where(jnp.signbit(y), -a, a)


def arctan(x):
    """atan(x): jnp.arctan, but in float32 arctan2(x, 1)."""
    x = jnp.asarray(x)
    return arctan2(x, jnp.ones_like(x)) if x.dtype == jnp.float32 else jnp.arctan(x)


def arcsin(x):
    """asin(x) for x in [-1, 1]: jnp.arcsin, but in float32 arctan2(x, sqrt((1 - x)(1 + x)))."""
    x = jnp.asarray(x)
    return arctan2(x, jnp.sqrt((1.0 - x) * (1.0 + x))) if x.dtype == jnp.float32 else jnp.arcsin(x)
