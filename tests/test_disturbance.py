"""Gusts, measurement noise and delay: off changes nothing, seeded runs are reproducible,
noise reaches the controller, the generators have the stated statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quavjax as q
from quavjax import controller, disturbance as D, full, integrate, params as P, sim

HOVER = {"kind": "hover", "point": [0.0, 0.0, 1.0]}
KW = dict(t_final=0.5, dt=5e-3, save_every=10, reference=HOVER)
ALL = dict(gust_std=np.array([0.5, 0.3, 0.2]), noise_p=np.full(3, 0.01), noise_v=np.full(3, 0.02), delay=np.asarray(0.02))


def test_off_by_default_and_bit_identical_when_zero():
    p = q.paper_params()
    assert D.spec_for(p) is None
    a = q.simulate(p, **KW)  # "auto" -> no disturbance compiled in (the golden tests cover this path)
    b = q.simulate(p, disturbance=True, **KW)  # gusts, noise, delay compiled in, every field zero
    for k in ("p", "v", "U", "accel_in", "L2", "psi_hat"):
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)), err_msg=k)
    assert a.inner is None and b.inner is not None  # b really carried the delay states


def test_same_seed_same_run_other_seed_other_run():
    p = q.paper_params().replace(**ALL)
    a = q.simulate(p.replace(dist_seed=np.asarray(7.0)), **KW)
    b = q.simulate(p.replace(dist_seed=np.asarray(7.0)), **KW)
    c = q.simulate(p.replace(dist_seed=np.asarray(8.0)), **KW)
    clean = q.simulate(q.paper_params(), **KW)
    np.testing.assert_array_equal(np.asarray(a.p), np.asarray(b.p))
    np.testing.assert_array_equal(np.asarray(a.U), np.asarray(b.U))
    assert np.max(np.abs(np.asarray(a.U) - np.asarray(c.U))) > 1e-2
    assert np.max(np.abs(np.asarray(a.p) - np.asarray(clean.p))) > 1e-4


def test_batch_of_seeds_equals_single_runs():
    p = q.paper_params().replace(**ALL)
    seeds = D.run_seeds(3, offset=11)
    batch = P.broadcast_batch(p, 3).replace(dist_seed=jnp.asarray(seeds, dtype=jnp.result_type(float)))
    # under vmap the params are traced: the disturbance must be named (True or a Spec)
    U = np.asarray(jax.jit(jax.vmap(lambda pp: q.simulate(pp, disturbance=True, **KW).U))(batch))
    for i, s in enumerate(seeds):
        one = q.simulate(p.replace(dist_seed=np.asarray(s)), **KW)
        np.testing.assert_allclose(U[i], np.asarray(one.U), rtol=1e-4, atol=1e-3)  # float32, |U| ~ 100
    assert np.max(np.abs(U[0] - U[1])) > 1e-2
    auto = np.asarray(jax.vmap(lambda pp: q.simulate(pp, **KW).U)(batch))  # "auto" cannot look: off
    np.testing.assert_array_equal(auto[0], np.asarray(q.simulate(q.paper_params(), **KW).U))


def test_noise_reaches_the_controller():
    """U(0) is the control law applied to the measured p(0) = p0 + noise_p * z_0."""
    p = q.paper_params().replace(noise_p=np.array([0.05, 0.02, 0.03]), dist_seed=np.asarray(5.0))
    noisy = q.simulate(p, disturbance=True, **KW)  # same compiled loop as the tests above
    clean = q.simulate(q.paper_params(), **KW)
    pa = p.as_arrays()
    z0 = np.asarray(D.unit_noise(jnp.asarray(0.0), pa, 6))[:3]
    assert np.all(np.abs(z0) > 0)
    setup = sim.make_setup(HOVER)
    err = controller.errors(pa.p0 + pa.noise_p * z0, pa.v0, setup.reference(jnp.asarray(0.0)), pa)
    U0 = controller.control("scalar", pa, setup.basis, err, pa.psi0)[0]
    np.testing.assert_allclose(np.asarray(noisy.U[0]), np.asarray(U0), rtol=1e-5)
    assert np.max(np.abs(np.asarray(noisy.U[0] - clean.U[0]))) > 0.5  # kappa1 kappa2 = 216 times the noise
    np.testing.assert_array_equal(np.asarray(noisy.e1[0]), np.asarray(clean.e1[0]))  # e1 is the true error
    assert np.max(np.abs(np.asarray(noisy.p - clean.p))) > 1e-4  # and the noise moves the vehicle


def test_attitude_noise_reaches_the_attitude_controller():
    p = q.paper_params().replace(noise_att=np.full(3, 0.01), noise_rate=np.full(3, 0.05), dist_seed=np.asarray(3.0))
    setup_n = sim.make_setup(HOVER, None, 0.0, D.spec_for(p))  # noise only: no extra states
    setup_0 = sim.make_setup(HOVER)
    pa, p0 = p.as_arrays(), q.paper_params()

    @jax.jit
    def rate(pp, st):  # the rate at the (noise-free) initial state, t = 0.013
        y = sim.initial_state(p0, st.basis, "scalar", model="full", setup=st)
        return sim.signals_and_rate(jnp.asarray(0.013), y, pp, st, model="full", law="scalar")[1]

    r0, rn = rate(p0, setup_0), rate(pa, setup_n)
    d_omega = np.abs(np.asarray(rn.inner.plant.omega) - np.asarray(r0.inner.plant.omega))
    assert np.all(d_omega > 1.0)  # torque changed: angular acceleration differs by > 1 rad/s^2
    np.testing.assert_array_equal(np.asarray(rn.v), np.asarray(r0.v))  # p, v noise is zero here


def test_noise_is_continuous_interpolated_and_standard():
    with jax.enable_x64(True):
        pa = q.paper_params().replace(dist_seed=np.asarray(2.0), noise_period=np.asarray(0.01)).as_arrays()
        f = jax.jit(jax.vmap(lambda t: D.unit_noise(t, pa, 12)))
        tj = np.arange(20000) * 0.01
        eps = 1e-9
        t_all = np.concatenate([tj, tj[:100] + 0.005, tj[1:50] - eps, tj[1:50] + eps])
        z_all = np.asarray(f(jnp.asarray(t_all)))  # one compiled shape
        z, mid, left, right = np.split(z_all, np.cumsum([20000, 100, 49]))
        # z: at the sensor instants, the samples themselves
        assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
        assert abs(np.corrcoef(z[:-1, 0], z[1:, 0])[0, 1]) < 0.03  # independent sample to sample
        assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 0.03  # independent across channels
        np.testing.assert_allclose(mid, 0.5 * (z[:100] + z[1:101]), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(left, right, atol=1e-6)  # continuous across sensor instants
        assert np.max(np.abs(z[1:50] - z[2:51])) > 0.5  # while the samples themselves jump
        # the first 6 channels do not depend on how many channels are drawn
        np.testing.assert_array_equal(np.asarray(D.unit_noise(jnp.asarray(0.123), pa, 6)), z6 := np.asarray(D.unit_noise(jnp.asarray(0.123), pa, 12))[:6])
        assert np.all(np.isfinite(z6))


def test_gust_rms_and_seed():
    with jax.enable_x64(True):
        std = np.array([0.5, 0.3, 0.2])
        pa = q.paper_params().replace(gust_std=std, gust_omega=np.asarray(2.0), dist_seed=np.asarray(4.0)).as_arrays()
        spec = D.Spec()
        t = jnp.linspace(0.0, 20000.0, 400001)
        g = np.asarray(jax.jit(jax.vmap(lambda tt: D.gust(tt, pa, spec)))(t))
        np.testing.assert_allclose(np.sqrt(np.mean(g**2, axis=0)), std, rtol=0.05)
        A, w, _ = D.gust_components(pa, spec.n_gust)
        w = np.asarray(w)
        assert np.all((w >= 0) & (w <= 19 * 2.0 + 1e-9)) and len(np.unique(w)) == w.size
        other = np.asarray(D.gust(jnp.asarray(1.7), pa.replace(dist_seed=jnp.asarray(5.0)), spec))
        assert np.all(np.abs(other - g[np.searchsorted(np.asarray(t), 1.7)]) > 0)  # near, not equal, t; different draws


def test_pade_delay_tracks_a_delayed_sine():
    with jax.enable_x64(True):
        tau, w = 0.05, 2.0
        pa = q.paper_params().replace(p0=np.zeros(3), v0=np.array([w, 0.0, 0.0]), delay=np.asarray(tau)).as_arrays()

        def f(t, s):
            u = jnp.concatenate([jnp.sin(w * t) * jnp.ones(3), w * jnp.cos(w * t) * jnp.ones(3)])
            return D._pade(u, s, pa.delay)[1]

        s = D.Sensor(jnp.concatenate([jnp.zeros(3), w * jnp.ones(3)]), jnp.zeros(6))
        s = integrate.integrate(f, s, dt=1e-3, n_steps=5000)
        t = 5.0
        u = jnp.concatenate([jnp.sin(w * t) * jnp.ones(3), w * jnp.cos(w * t) * jnp.ones(3)])
        y = np.asarray(D._pade(u, s, pa.delay)[0])
        np.testing.assert_allclose(y[0], np.sin(w * (t - tau)), atol=1e-5)  # (w tau)^5 / 7200-ish phase error
        assert abs(y[0] - np.sin(w * t)) > 0.05  # and it is a real delay


def test_validation():
    p = q.paper_params()
    with pytest.raises(ValueError, match="noise_p"):
        q.simulate(p.replace(noise_p=np.array([-0.1, 0, 0])), **KW)
    with pytest.raises(ValueError, match="delay"):
        q.simulate(p.replace(delay=np.asarray(0.004)), **KW)  # < 2 dt
    with pytest.raises(ValueError, match="dist_seed"):
        q.simulate(p.replace(gust_std=np.ones(3), dist_seed=np.asarray(1.5)), **KW)
    with pytest.raises(ValueError, match="disturbance"):
        q.simulate(p, disturbance="yes", **KW)
    with pytest.raises(ValueError, match="n_gust"):
        D.Spec(n_gust=-1)
    # explicit off: fields ignored, the run equals the clean one
    a = q.simulate(p.replace(gust_std=np.ones(3)), disturbance=False, **KW)
    np.testing.assert_array_equal(np.asarray(a.p), np.asarray(q.simulate(p, **KW).p))
    assert full.MODELS == ("full",)

