"""quavjax.trig: the float32 sin and arctan2 written in jnp against float64 NumPy, their special
values, and float64 being jnp's own functions."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quavjax import trig


def test_float32_sine_against_float64_sin():
    """trig.sine (the gusts' float32 sin: a reduction and two polynomials) within 1.1e-7
    of sin of the same float32 argument for |x| <= 1e6 and never outside [-1, 1] beyond; float64
    is jnp.sin itself. A wrong coefficient or a quadrant off fails the first bound."""
    rng = np.random.default_rng(0)
    for hi, tol in ((1.0, 1.1e-7), (100.0, 1.1e-7), (1e6, 1.1e-7), (1e9, 1.001), (3e38, 1.001)):
        x = np.concatenate([np.linspace(-hi, hi, 200_001), rng.uniform(-hi, hi, 200_000)]).astype(np.float32)
        y = np.asarray(jax.jit(trig.sine)(jnp.asarray(x)), np.float64)
        ref = np.sin(x.astype(np.float64))
        err = np.abs(y - ref) if tol < 1 else np.abs(y)
        assert np.max(err) <= tol, (hi, np.max(err))
    with jax.enable_x64(True):
        x = jnp.linspace(-50.0, 50.0, 1001)
        np.testing.assert_array_equal(np.asarray(trig.sine(x)), np.asarray(jnp.sin(x)))


def _wide(rng, n):
    """float32 values over 60 decades, both signs, plus pairs near |y| = |x| (the octant edge)."""
    return (rng.normal(size=n) * 10.0 ** rng.uniform(-30, 30, n)).astype(np.float32)


def test_float32_arctan2_against_float64():
    """Within 2.7e-7 of atan2 of the same float32 arguments (about 1 ulp of pi) over 60 decades,
    near the diagonal, and where the reduction switches (t = tan(pi/8))."""
    rng = np.random.default_rng(1)
    y, x = _wide(rng, 1_000_000), _wide(rng, 1_000_000)
    y[:20_000] = (x[:20_000] * (1 + 1e-6 * rng.normal(size=20_000))).astype(np.float32)
    y[20_000:40_000] = (x[20_000:40_000] * math.tan(math.pi / 8) * (1 + 1e-6 * rng.normal(size=20_000))).astype(np.float32)
    got = np.asarray(jax.jit(trig.arctan2)(jnp.asarray(y), jnp.asarray(x)), np.float64)
    err = np.abs(got - np.arctan2(y.astype(np.float64), x.astype(np.float64)))
    assert err.max() <= 2.7e-7, err.max()


def test_float32_arcsin_and_arctan_against_float64():
    rng = np.random.default_rng(2)
    s = np.concatenate([rng.uniform(-1, 1, 500_000), 1 - np.logspace(-8, -1, 1000), [-1, 1, 0, -0.0]]).astype(np.float32)
    got = np.asarray(jax.jit(trig.arcsin)(jnp.asarray(s)), np.float64)
    assert np.abs(got - np.arcsin(s.astype(np.float64))).max() <= 2.4e-7
    v = _wide(rng, 500_000)
    got = np.asarray(jax.jit(trig.arctan)(jnp.asarray(v)), np.float64)
    want = np.arctan(v.astype(np.float64))
    assert np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-38)) <= 2.4e-7  # relative: atan(x) ~ x near 0


def test_float32_arctan2_special_values_as_ieee():
    """Signed zeros, infinities and NaN as NumPy's (IEEE) atan2, sign of zero included."""
    sp = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -1.0, 3e38, 1e-37], np.float32)  # (XLA CPU flushes subnormals)
    Y, X = (a.ravel() for a in np.meshgrid(sp, sp))
    got = np.asarray(trig.arctan2(jnp.asarray(Y), jnp.asarray(X)), np.float64)
    want = np.arctan2(Y.astype(np.float64), X.astype(np.float64))
    nan = np.isnan(want)
    np.testing.assert_array_equal(np.isnan(got), nan)
    np.testing.assert_allclose(got[~nan], want[~nan], rtol=0, atol=2.7e-7)
    zero = want == 0
    np.testing.assert_array_equal(np.signbit(got[zero]), np.signbit(want[zero]))


@pytest.mark.parametrize("name", ["arctan2", "arctan", "arcsin", "sine"])
def test_float64_is_jnp_itself(name):
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        a = jnp.asarray(rng.uniform(-1, 1, 1001))
        b = jnp.asarray(rng.uniform(-1, 1, 1001))
        ours = {"arctan2": lambda: trig.arctan2(a, b), "arctan": lambda: trig.arctan(a), "arcsin": lambda: trig.arcsin(a),
                "sine": lambda: trig.sine(a)}[name]()
        ref = {"arctan2": lambda: jnp.arctan2(a, b), "arctan": lambda: jnp.arctan(a), "arcsin": lambda: jnp.arcsin(a),
               "sine": lambda: jnp.sin(a)}[name]()
        assert ours.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))


def test_float32_arctan2_gradient():
    """d atan2(y, x) = (x dy - y dx) / (x^2 + y^2), to float32 rounding, through the polynomial."""
    rng = np.random.default_rng(4)
    y, x = (jnp.asarray(rng.normal(size=2000), jnp.float32) for _ in range(2))
    gy, gx = jax.vmap(jax.grad(trig.arctan2, argnums=(0, 1)))(y, x)
    y, x = np.asarray(y, np.float64), np.asarray(x, np.float64)
    r2 = x * x + y * y
    np.testing.assert_allclose(np.asarray(gy), x / r2, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(gx), -y / r2, rtol=2e-5, atol=1e-6)
