"""The `full` cascaded model: rotor mixing (2.4) and its allocation at the rotor limits, the
attitude law (5.5)-(5.8), the command shaping shared with ideal_attitude, convergence to
ideal_attitude as the inner loop speeds up, the derivatives jax.linearize sees, and the paper's
own case (why it cannot fly, in numbers; the paper's helix from a feasible start). The rigid body
against an independent Newton-Euler solve: tests/test_full_rigid_body.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quavjax as q
from quavjax import full, plant, sim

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
        b = 2.98e-6
        # a torque beyond what the thrust can give: the exact inverse asks for a negative w
        raw = np.asarray(full.unmix(4.0, jnp.array([2.0, 0.0, 0.0]), p))
        assert raw.min() < 0.0
        w = np.asarray(full.rotor_command(4.0, jnp.array([2.0, 0.0, 0.0]), p))
        assert w.min() >= 0.0 and np.all(w <= wmax**2 * (1 + 1e-12))
        u, tau = full.mix(jnp.asarray(w), p)
        np.testing.assert_allclose(float(u), 4.0, rtol=1e-12)  # the thrust is kept (no clip-raised thrust)
        assert 0 < float(tau[0]) < 2.0 and abs(float(tau[1])) < 1e-12 and abs(float(tau[2])) < 1e-12  # roll scaled
        assert np.isclose(w.min(), 0.0, atol=1e-6) or np.isclose(w.max(), wmax**2, rtol=1e-12)  # a rotor at a limit
        # roll-pitch before yaw: a yaw demand that does not fit is scaled away first, direction kept
        tau_in = jnp.array([0.3, -0.2, 0.5])
        w = np.asarray(full.rotor_command(4.0, tau_in, p))
        u, tau = full.mix(jnp.asarray(w), p)
        np.testing.assert_allclose(float(u), 4.0, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(tau[:2]), [0.3, -0.2], rtol=1e-12)
        assert 0 <= float(tau[2]) < 0.5 and w.min() >= 0.0
        # a thrust beyond 4 b omega_max^2: every rotor at omega_max, realised thrust capped
        w = np.asarray(full.rotor_command(100.0, jnp.zeros(3), p))
        np.testing.assert_allclose(w, wmax**2)
        np.testing.assert_allclose(float(full.mix(jnp.asarray(w), p)[0]), 4 * b * wmax**2, rtol=1e-12)
        # inside the limits the allocation is (2.4)'s exact inverse
        w_in = np.asarray(full.unmix(5.0, jnp.array([0.01, -0.02, 0.001]), p))
        assert 0 < w_in.min() and w_in.max() < wmax**2
        np.testing.assert_allclose(np.asarray(full.rotor_command(5.0, jnp.array([0.01, -0.02, 0.001]), p)), w_in,
                                   rtol=1e-13)


def test_command_shaping():
    """plant.shape_command (the ideal_attitude model's realisation and the full model's commands):
    unshaped, the attitude and thrust realise U exactly when U_z > 0; shaped, every limit holds
    and a demand inside the limits is left alone."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        p0 = q.paper_params()
        p1 = p0.replace(uz_min=np.asarray(1.0), tilt_max=np.asarray(0.5), thrust_max=np.asarray(8.0))
        for _ in range(20):
            U = jnp.asarray(rng.normal(0, 10, 3))
            att, up = plant.shape_command(U, p0)
            if U[2] > 0:
                np.testing.assert_allclose(np.asarray(plant.body_z(att) * up / p0.m), np.asarray(U),
                                           rtol=1e-12, atol=1e-12)
            a_in, up_r, att_r, _ = plant.IdealAttitude().realise(U, (), p0)
            np.testing.assert_array_equal(np.asarray(att_r), np.asarray(att))
            # the realised force: R e3 read off U in closed form (commanded_body_z), to rounding
            np.testing.assert_allclose(np.asarray(a_in), np.asarray(plant.body_z(att) * up / p0.m), rtol=1e-13,
                                       atol=1e-13)
            att, up = plant.shape_command(U, p1)
            assert float(up) <= 8.0 and np.all(np.abs(np.asarray(att[:2])) <= 0.5)
            Uf = U.at[2].set(jnp.maximum(U[2], 1.0))
            np.testing.assert_allclose(float(up), min(float(p1.m * jnp.linalg.norm(Uf)), 8.0), rtol=1e-12)
        U = jnp.array([0.1, -0.2, 5.0])  # inside every limit: as unshaped
        for a, b in zip(plant.shape_command(U, p1), plant.shape_command(U, p0)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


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
    with pytest.raises(ValueError, match="model must be one of .*did you mean 'full'"):
        sim.plant_of("fulll")


# --- the paper's own case (issue 13, item 3): quavjax/report/full_case.py, benchmarks/full_paper_case.py ---


@pytest.fixture(scope="module")
def paper_facts():
    from quavjax.report import full_case

    # the paper's case as simulate runs it (t_final = 20, dt = 1e-3), float32 and float64; the
    # rotor requirement on a 0.1 ms grid (the benchmark uses 0.01 ms: the same numbers to 0.3 %)
    return full_case.measure(dt_fine=1e-4, t_window=0.2)


def test_paper_case_cannot_fly_and_why(paper_facts):
    """The paper's case diverges on the full model, as on the ideal-attitude model (no attitude
    dynamics at all): (4.1) as printed turns U_z < 0 into an upward thrust. Floored at U_z >= 0 it
    stays finite through pitch 90 deg but asks the rotors for ~41x the angular acceleration they
    can give; the full model, bound by that, does not recover the helix by t = 15 s."""
    f = paper_facts
    for d in ("float32", "float64"):
        pr = f[d]["paper"]["printed"]
        for model in ("full", "ideal_attitude"):
            assert pr[model]["blowup_t"] is not None and pr[model]["blowup_t"] < 0.5, (d, model, pr[model])
            assert not (pr[model]["max_e1_tail"] < 0.5)
        # the same mechanism: the growth rates of ||e1|| agree to 2 % (about 20.5 1/s)
        g_full, g_ideal = pr["full"]["e1_growth_rate"], pr["ideal_attitude"]["e1_growth_rate"]
        assert 15.0 < g_ideal < 30.0 and abs(g_full / g_ideal - 1.0) < 0.02, (g_full, g_ideal)
        fl = f[d]["paper"]["floored"]
        assert fl["full"]["finite"], d  # through pitch 90 deg (the Euler-state model: NaN at t = 0.08 s)
        assert fl["full"]["max_abs_pitch_deg"] > 89.99 and fl["full"]["max_quat_norm_dev"] < 1e-6
        assert fl["ideal_attitude"]["max_e1_tail"] < 0.06  # instant attitude: tracks
    req = f["requirement"]
    assert req["Uz0"] < -50.0 and req["thrust_to_weight0"] > 100.0
    assert req["rotor_speed_for_u_p0"] > 10.0 * req["hover_rotor_speed"]
    assert req["max_dir_rate"] > 200.0 and 0.07 < req["max_ratio_t"] < 0.1
    assert req["max_ratio"] > 30.0 and req["time_over_bound"] > 0.02 and req["turn_deg_while_over"] > 120.0


def test_full_tracks_the_paper_helix_from_a_feasible_start(paper_facts):
    """The paper's gains, helix and (4.1), started 10 cm below the reference: the full model
    tracks (max ||e1|| over t >= 15 s below 0.5 m, as the ideal-attitude model), float32 and float64
    agree to float32 precision, ||q|| = 1 to rounding."""
    f = paper_facts
    for d in ("float32", "float64"):
        demo = f[d]["demo"]
        assert demo["full"]["finite"] and demo["full"]["max_e1_tail"] < 0.5, (d, demo["full"])
        assert abs(demo["full"]["max_e1_tail"] - demo["ideal_attitude"]["max_e1_tail"]) < 1e-3
        assert demo["full"]["max_quat_norm_dev"] < (1e-6 if d == "float32" else 1e-9)
    assert f["demo_float32_vs_float64_max_position_diff"] < 1e-3


def test_full_case_report_section(paper_facts, tmp_path):
    import json

    from quavjax.report import document, full_case

    sec = full_case.section(paper_facts, str(tmp_path))
    assert sec.key == "full_paper_case" and len(sec.tables) == 2
    assert "does NOT fly" in sec.verdicts[0] and "tracks" in sec.verdicts[1]
    req = paper_facts["requirement"]
    for x in (req["max_ratio"], req["u_p0"], req["Uz0"]):
        assert full_case._num(x) in sec.text + sec.verdicts[0]
    json.dumps(document.strict_json(sec.data)[0])
    md = document.to_markdown([sec], "full")
    assert "The full model on the paper's case" in md


def test_simulate_batch_validates_the_full_model_fields():
    """simulate_batch checks every Params field against RANGES (full model's included, and the
    motor_tau >= dt rule with model='full') before it runs: no separate full.check needed."""
    from quavjax import params as P

    p = _hover_params()
    with pytest.raises(ValueError, match=r"params_batch\.inertia"):
        q.simulate_batch(P.broadcast_batch(p.replace(inertia=np.array([1e-3, 0.0, 1e-3])), 2), t_final=0.01,
                         dt=1e-3, model="full")
    with pytest.raises(ValueError, match=r"params_batch\.rotor_b"):
        q.simulate_batch(P.broadcast_batch(p.replace(rotor_b=np.asarray(-1.0)), 2), t_final=0.01, dt=1e-3,
                         model="full")
    with pytest.raises(ValueError, match=r"params_batch\.motor_tau"):
        q.simulate_batch(P.broadcast_batch(p.replace(motor_tau=np.asarray(1e-4)), 2), t_final=0.01, dt=1e-3,
                         model="full")


def test_full_vector_field_derivatives_are_finite_and_the_norm_mode_decays():
    """What jax.linearize (metrics.GrowthRate) sees: the Jacobian of the closed loop's vector field
    is finite at a regular state, with the allocation saturated (an inf inside it once made every
    tangent NaN) and at pitch 90 deg (the floored paper case's start). Along q itself (the norm,
    which no output reads) the rate is -2 QUAT_GAIN = -20 1/s and nothing else moves."""
    from jax.flatten_util import ravel_pytree

    from quavjax import sim

    with jax.enable_x64(True):
        cases = {"regular": (_hover_params(), HOVER, 0.0),
                 "saturated": (_hover_params(), HOVER, 30.0),
                 "pitch 90 deg": (q.paper_params().replace(uz_min=np.asarray(0.0)), None, 0.0)}
        for name, (p, ref, spin) in cases.items():
            pa = p.as_arrays()
            setup = sim.make_setup(ref)
            y0 = sim.initial_state(pa, setup.basis, "scalar", model="full", setup=setup)
            xs = y0.inner.plant
            y0 = y0._replace(inner=y0.inner._replace(plant=xs._replace(omega=xs.omega + spin)))
            f = sim.vector_field(pa, setup, model="full", law="scalar")
            flat, unravel = ravel_pytree(y0)
            J = np.asarray(jax.jacfwd(lambda x: ravel_pytree(f(jnp.asarray(0.0), unravel(x)))[0])(flat))
            assert np.all(np.isfinite(J)), name
            if name == "saturated":
                act = full.realise(sim.signals_and_rate(0.0, y0, pa, setup, model="full", law="scalar")[0].U,
                                   y0.inner.plant, pa)[0]
                assert np.min(np.asarray(act.w)) == 0.0  # the allocation is at a rotor limit here
            # the tangent along q (the radial direction of the quaternion)
            dq = jax.tree.map(jnp.zeros_like, y0)
            dq = dq._replace(inner=dq.inner._replace(plant=dq.inner.plant._replace(q=y0.inner.plant.q)))
            d = unravel(J @ ravel_pytree(dq)[0])
            qq = np.asarray(y0.inner.plant.q)
            np.testing.assert_allclose(float(qq @ np.asarray(d.inner.plant.q)), -2.0 * full.QUAT_GAIN, rtol=1e-9)
            rest = [np.asarray(a) for a in (d.p, d.v, d.adapt, d.inner.plant.omega, d.inner.plant.psi_a,
                                            d.inner.plant.cmd, d.inner.plant.cmd_rate, d.inner.plant.rotor)]
            assert max(float(np.max(np.abs(a))) for a in rest) < 1e-9, name


def test_full_model_tables_do_not_depend_on_the_blocks_per_device_and_traces_reproduce_them():
    """A device's share of one block gives the bits of a share of three (before the engine padded
    the block loop's arrays to >= 3 blocks, XLA compiled a loop over one or two blocks differently
    and the full model rounded differently there: 13 of 128 samples changed), and so the trace
    re-run (one block) reproduces the table of a run of several blocks."""
    import quavjax.mc as mc

    spec = {"fields": {"kappa1": {"kind": "uniform", "low": 2, "high": 20},
                       "kappa2": {"kind": "uniform", "low": 4, "high": 16},
                       "K": {"kind": "uniform", "low": 0, "high": 1}}}
    batch = mc.sample(spec, 48, seed=3, base=q.paper_params())
    kw = dict(t_final=0.2, dt=1e-3, model="full", metrics=["final_e1", "max_U"], block_size=16, devices=1,
              progress=False)
    one = mc.simulate_batch(batch, chunk_size=16, **kw)  # a device's share: one block
    three = mc.simulate_batch(batch, chunk_size=48, save_traces=[0, 17, 40], **kw)  # three blocks
    for k in ("final_e1", "max_U", "status"):
        np.testing.assert_array_equal(one.table[k], three.table[k], err_msg=k)
    assert three.traces["reproduces_table"].all()
