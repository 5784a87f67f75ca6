"""The `full` cascaded model: rotor mixing (2.4), the attitude law (5.5)-(5.8), the command
shaping shared with ideal_attitude, and convergence to ideal_attitude as the inner loop speeds up."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quavjax as q
from quavjax import full, plant

HOVER = {"kind": "hover", "point": [0.0, 0.0, 1.0]}


def _hover_params(**kw):
    # gentle gains and offset: Uz stays > 0, so ideal_attitude realises U and stays bounded
    base = dict(p0=np.array([0.3, -0.2, 0.5]), v0=np.zeros(3), kappa1=np.asarray(3.0), kappa2=np.asarray(4.0))
    base.update(kw)
    return q.paper_params().replace(**base)


def test_mixing_round_trip():
    with jax.enable_x64(True):
        p = q.paper_params()
        rng = np.random.default_rng(0)
        for _ in range(20):
            w = jnp.asarray(rng.uniform(0.0, 1e6, 4))
            u, tau = full.mix(w, p)
            np.testing.assert_allclose(np.asarray(full.unmix(u, tau, p)), np.asarray(w), rtol=1e-10, atol=1e-6)
            u2 = rng.uniform(0.0, 20.0)
            tau2 = jnp.asarray(rng.normal(0.0, 0.05, 3))
            uu, tt = full.mix(full.unmix(u2, tau2, p), p)
            np.testing.assert_allclose(float(uu), u2, rtol=1e-12)
            np.testing.assert_allclose(np.asarray(tt), np.asarray(tau2), rtol=1e-9, atol=1e-15)
        # (2.4) written out: u = b sum w, tau = (b l (w2 - w4), b l (w3 - w1), d (w1 - w2 + w3 - w4))
        w = jnp.array([1.0, 2.0, 3.0, 4.0]) * 1e5
        u, tau = full.mix(w, p)
        b, d, l = 2.98e-6, 1.14e-7, 0.225
        np.testing.assert_allclose(float(u), b * 1e6, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(tau), [b * l * (-2e5), b * l * 2e5, d * (-2e5)], rtol=1e-12)


def test_rotor_saturation():
    with jax.enable_x64(True):
        wmax = 800.0
        p = q.paper_params().replace(omega_max=np.asarray(wmax))
        # a torque beyond what the thrust can give: the mixing asks for negative w, clipped to 0
        w = np.asarray(full.rotor_command(4.0, jnp.array([2.0, 0.0, 0.0]), p))
        assert w.min() == 0.0 and np.all(w <= wmax**2)
        raw = np.asarray(full.unmix(4.0, jnp.array([2.0, 0.0, 0.0]), p))
        assert raw.min() < 0.0  # the clip was active
        # a thrust beyond 4 b omega_max^2: every rotor at omega_max, realised thrust capped
        w = np.asarray(full.rotor_command(100.0, jnp.zeros(3), p))
        np.testing.assert_allclose(w, wmax**2)
        np.testing.assert_allclose(float(full.mix(jnp.asarray(w), p)[0]), 4 * 2.98e-6 * wmax**2, rtol=1e-12)
        # inside the limits the clip changes nothing
        w_in = np.asarray(full.unmix(5.0, jnp.array([0.01, -0.02, 0.001]), p))
        assert 0 < w_in.min() and w_in.max() < wmax**2
        np.testing.assert_array_equal(np.asarray(full.rotor_command(5.0, jnp.array([0.01, -0.02, 0.001]), p)), w_in)


def test_commands_equal_ideal_attitude_shaping():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        for lims in [{}, dict(uz_min=np.asarray(1.0), tilt_max=np.asarray(0.5), thrust_max=np.asarray(8.0))]:
            p = q.paper_params().replace(**lims)
            for _ in range(20):
                U = jnp.asarray(rng.normal(0, 10, 3))
                _, up, att = plant.realised_input("ideal_attitude", U, p)
                eta, uc = full.commands(U, p)
                np.testing.assert_array_equal(np.asarray(eta), np.asarray(att))
                np.testing.assert_array_equal(float(uc), float(up))


def test_euler_rate_maps_are_inverse():
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        for _ in range(20):
            eta = jnp.asarray(rng.uniform([-1.2, -1.2, -3], [1.2, 1.2, 3]))
            om = jnp.asarray(rng.normal(0, 2, 3))
            d = full.euler_rates(eta, om)
            np.testing.assert_allclose(np.asarray(d), np.asarray(full.euler_rate_matrix(eta) @ om), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(np.asarray(full.body_rates(eta, d)), np.asarray(om), rtol=1e-10, atol=1e-12)


def test_attitude_law_closes_the_loop_as_57():
    """Phi I^-1 tau = -(kappa4 + gamma_a psi_a ||varpi_a||^2) e_eta2   (5.7), (5.8) by hand."""
    with jax.enable_x64(True):
        p = q.paper_params().replace(gamma_a=np.asarray(2.0), psi_a0=np.asarray(0.7))
        p = p.as_arrays()
        eta = jnp.array([0.2, -0.1, 0.7])
        om = jnp.array([0.3, -0.5, 0.1])
        ref = (jnp.array([0.1, 0.05, 0.78]), jnp.array([0.2, 0.0, 0.0]), jnp.array([1.0, -2.0, 0.0]))
        psi_a = jnp.asarray(0.7)
        basis = full.attitude_basis()
        tau, dpsi, S = full.attitude_control(eta, om, psi_a, ref, p, basis)
        eta2 = full.euler_rate_matrix(eta) @ om
        e2 = eta2 - (-p.kappa3 * (eta - ref[0]) + ref[1])
        dalpha = -p.kappa3 * (eta2 - ref[1]) + ref[2]
        x = np.concatenate([eta, eta2, dalpha])
        c = np.linspace(-9, 9, 16)
        S_hand = np.sum(np.exp(-np.sum((x[None, :] - c[:, None]) ** 2, axis=1)))
        np.testing.assert_allclose(float(S), S_hand, rtol=1e-10, atol=1e-300)
        lhs = full.euler_rate_matrix(eta) @ (tau / p.inertia)
        np.testing.assert_allclose(np.asarray(lhs), np.asarray(-(p.kappa4 + 2.0 * 0.7 * S_hand) * e2), rtol=1e-10)
        np.testing.assert_allclose(float(dpsi), 2.0 * S_hand * float(e2 @ e2) - float(p.beta_a) * 0.7, rtol=1e-10)


def _speed(p, s):
    return p.replace(kappa3=np.asarray(100.0 * s), kappa4=np.asarray(100.0 * s), cmd_omega=np.asarray(200.0 * s))


KW = dict(t_final=1.5, dt=2e-3, save_every=25, reference=HOVER)


def test_full_approaches_ideal_attitude_as_inner_loop_speeds_up():
    p = _hover_params()
    ideal = q.simulate(p, model="ideal_attitude", **KW)
    errs = []
    for s in (0.5, 1.0, 2.0, 4.0):  # all traced: one compilation
        tr = q.simulate(_speed(p, s), model="full", **KW)
        errs.append(float(np.max(np.linalg.norm(np.asarray(tr.p) - np.asarray(ideal.p), axis=1))))
        assert np.all(np.isfinite(np.asarray(tr.p)))
    # first order in the inner loop's time scale: each doubling roughly halves the error
    for a, b in zip(errs, errs[1:]):
        assert b < 0.6 * a, errs
    assert errs[-1] < 3e-3, errs
    assert errs[0] > 5e-3, errs  # the slow loop is visibly different: the check can fail


def test_full_rotor_limits_and_motor_lag_in_closed_loop():
    p = _hover_params()
    free = q.simulate(p, model="full", **KW)
    assert free.inner is not None and free.inner.plant.rotor.shape[-1] == 4
    wmax = 660.0  # thrust cap 5.19 N: above hover (4.9 N, 641 rad/s), below the transient peak (~5.5 N)
    sat = q.simulate(p.replace(omega_max=np.asarray(wmax)), model="full", **KW)
    cap = 4 * 2.98e-6 * wmax**2
    assert float(np.max(sat.thrust)) <= cap * (1 + 1e-5)
    assert float(np.max(free.thrust)) > cap  # the limit was active
    # 5 ms motors; at the default attitude gains (100, 100) lags of 20 ms and more destabilise
    lag = q.simulate(p.replace(motor_tau=np.asarray(0.005)), model="full", **KW)
    rotor = np.asarray(lag.inner.plant.rotor)
    assert np.all(np.isfinite(rotor)) and np.max(np.abs(np.diff(rotor, axis=0))) > 0
    d_lag = float(np.max(np.abs(np.asarray(lag.p) - np.asarray(free.p))))
    assert 1e-4 < d_lag < 0.5  # the lag changes the run, and the loop still holds


def test_full_validation():
    p = _hover_params()
    with pytest.raises(ValueError, match="motor_tau"):
        q.simulate(p.replace(motor_tau=np.asarray(1e-4)), model="full", t_final=0.01, dt=1e-3)
    with pytest.raises(ValueError, match="inertia"):
        q.simulate(p.replace(inertia=np.array([1e-3, 0.0, 1e-3])), model="full", t_final=0.01, dt=1e-3)
    with pytest.raises(ValueError, match="full"):
        plant.realised_input("full", jnp.ones(3), p)
