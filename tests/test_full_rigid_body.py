"""The full model's rigid body against an independent Newton-Euler reference.

The reference is written here from the textbook equations, in NumPy, without quavjax.full:
the attitude is a rotation matrix R (dR/dt = R [Omega]x, no quaternion, no Euler angles),
rotor speeds give thrust and torques by (2.4) (u_p = b sum omega_i^2, tau_roll = b l (omega_2^2 -
omega_4^2), tau_pitch = b l (omega_3^2 - omega_1^2), tau_yaw = d (omega_1^2 - omega_2^2 + omega_3^2 -
omega_4^2)), I dOmega/dt = tau - Omega x I Omega (5.1), m dv/dt = -K v - m g e3 + R e3 u_p (2.3),
and, with a motor lag, d omega_i/dt = (omega_cmd_i - omega_i) / motor_tau. It is solved by SciPy's
DOP853 at rtol 1e-11, atol 1e-12. quavjax's side is the model's own code (full.rotors,
full.rigid_body, plant.accel) integrated by quavjax's RK4 (integrate.make_step), float64. Both
get the same prescribed rotor-speed history; one of them pitches the vehicle through +90 deg
(where (5.2)'s Euler-angle kinematics are singular)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import quavjax as q
from quavjax import full, integrate, plant

T_END = 2.0
SAVE_DT = 0.02
DTS = (1e-2, 5e-3, 1.25e-3)  # RK4 steps: each a whole divisor of SAVE_DT


def _params(**kw):
    base = dict(K=np.array([0.05, 0.08, 0.1]))
    base.update(kw)
    return q.paper_params().replace(**base)


def _hover(p):
    return float(np.sqrt(float(p.m) * float(p.g) / (4.0 * float(p.rotor_b))))


def _speeds(t, xp, wh, flip):
    """Commanded rotor speeds [rad/s] (4,) at time t: hover plus smooth sinusoids per rotor (roll,
    pitch, yaw and collective); with flip, a pitch torque A sin(2 pi t / T_END) (omega_3 up,
    omega_1 down) that turns the body about its y-axis by about 180 deg over T_END (the body
    x-axis over the vertical: pitch through +90 deg, within 0.5 deg of the Euler singularity),
    with small roll and yaw excitations."""
    s = xp.sin
    a, e = (14.0, 0.03) if flip else (0.0, 1.0)
    pitch = a * s(2.0 * np.pi * t / T_END) + e * 4.0 * s(3.0 * t)
    roll = e * 3.0 * s(4.0 * t + 1.0)
    yaw = e * 2.0 * s(2.1 * t)
    col = 6.0 * s(1.3 * t + 0.2)
    return xp.stack([wh - pitch + col + yaw, wh + roll + col - yaw, wh + pitch + col + yaw, wh - roll + col - yaw])


def _euler_R(phi, th, psi):
    """Rz(psi) Ry(theta) Rx(phi), written out here (the reference's own initial attitude)."""
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)
    rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1.0]])
    ry = np.array([[ct, 0, st], [0, 1.0, 0], [-st, 0, ct]])
    rx = np.array([[1.0, 0, 0], [0, cf, -sf], [0, sf, cf]])
    return rz @ ry @ rx


P0 = np.array([0.5, -1.0, 2.0])
V0 = np.array([0.3, 0.1, -0.2])
# initial attitude and body rates: generic, or (flip) level with a pitch rate
START = {False: ((0.1, -0.2, 0.3), np.array([0.2, -0.1, 0.3])),
         True: ((0.0, 0.0, 0.3), np.array([0.002, 0.3, -0.001]))}


def reference(p, flip, lag):
    """Newton-Euler by DOP853: samples every SAVE_DT of (p (3), R (3, 3), Omega (3))."""
    m, g = float(p.m), float(p.g)
    b, d, l = float(p.rotor_b), float(p.rotor_d), float(p.arm)
    I = np.asarray(p.inertia, float)
    K = np.asarray(p.K, float)
    tau_m = float(p.motor_tau)
    wh = _hover(p)

    def rhs(t, y):
        v, R, Om = y[3:6], y[6:15].reshape(3, 3), y[15:18]
        om = y[18:22] if lag else _speeds(t, np, wh, flip)
        f = om * om
        thrust = b * f.sum()
        tau = np.array([b * l * (f[1] - f[3]), b * l * (f[2] - f[0]), d * (f[0] - f[1] + f[2] - f[3])])
        dv = (-K * v + R[:, 2] * thrust) / m - np.array([0.0, 0.0, g])
        hat = np.array([[0.0, -Om[2], Om[1]], [Om[2], 0.0, -Om[0]], [-Om[1], Om[0], 0.0]])
        dR = R @ hat
        dOm = (tau - np.cross(Om, I * Om)) / I
        out = [v, dv, dR.reshape(-1), dOm]
        if lag:
            out.append((_speeds(t, np, wh, flip) - om) / tau_m)
        return np.concatenate(out)

    euler0, om0 = START[flip]
    y0 = [P0, V0, _euler_R(*euler0).reshape(-1), om0]
    if lag:
        y0.append(_speeds(0.0, np, wh, flip))
    ts = np.arange(0.0, T_END + 1e-12, SAVE_DT)
    sol = solve_ivp(rhs, (0.0, T_END), np.concatenate(y0), method="DOP853", t_eval=ts, rtol=1e-11, atol=1e-12)
    assert sol.success
    Y = sol.y.T
    return Y[:, 0:3], Y[:, 6:15].reshape(-1, 3, 3), Y[:, 15:18]


def _rk4_samples(f, y0, dt):
    """quavjax's RK4 (integrate.make_step) from y0: the states every SAVE_DT (n_save, ...) and the
    quaternion norm after every step (when y[2] is the quaternion)."""
    every = int(round(SAVE_DT / dt))
    n_save = int(round(T_END / SAVE_DT))
    step = integrate.make_step(f, dt)

    @jax.jit
    def run(y0):
        def inner(c, _):
            c = step(*c)
            return c, jnp.sqrt(jnp.sum(c[1][2] ** 2))

        def outer(c, _):
            c, qn = jax.lax.scan(inner, c, None, length=every)
            return c, (c[1], qn)

        c0 = (jnp.asarray(0, jnp.int32), y0, jax.tree.map(jnp.zeros_like, y0))
        _, (ys, qn) = jax.lax.scan(outer, c0, None, length=n_save)
        return ys, qn

    return run(y0)


def quavjax_rk4(p, flip, lag, dt):
    """The model's rigid body (full.rotors, full.rigid_body, plant.accel) by quavjax's RK4:
    samples every SAVE_DT of (p (3), R(q) (3, 3), Omega (3), ||q|| (all steps))."""
    pa = p.as_arrays()
    wh = _hover(p)

    def f(t, y):
        pos, v, qq, om, rot = y
        w_cmd = _speeds(t, jnp, wh, flip) ** 2
        w, drot = full.rotors(w_cmd, rot, pa)
        a_in, _, _, dq, dom = full.rigid_body(qq, om, w, pa)
        return (v, plant.accel(v, a_in, pa), dq, dom, drot)

    euler0, om0 = START[flip]
    q0 = full.quat_from_euler(jnp.asarray(euler0))
    rot0 = _speeds(0.0, np, wh, flip) if lag else np.zeros(4)
    ys, qn = _rk4_samples(f, tuple(jnp.asarray(a) for a in (P0, V0, q0, om0, rot0)), dt)
    pos = np.concatenate([P0[None], np.asarray(ys[0])])
    R = np.concatenate([np.asarray(full.rotation_of(q0))[None], np.asarray(full.rotation_of(ys[2]))])
    om = np.concatenate([om0[None], np.asarray(ys[3])])
    return pos, R, om, np.asarray(qn).reshape(-1)


def euler_state_rk4(p, flip, dt):
    """The same rigid body with the previous attitude state, Euler angles integrated by (5.2)
    d eta/dt = Phi(eta) Omega (Phi has 1/cos(theta)): samples of R(eta) every SAVE_DT."""
    pa = p.as_arrays()
    wh = _hover(p)

    def f(t, y):
        pos, v, eta, om = y
        u, tau = full.mix(_speeds(t, jnp, wh, flip) ** 2, pa)
        dom = (tau - jnp.cross(om, pa.inertia * om)) / pa.inertia
        return (v, plant.accel(v, plant.body_z(eta) * u / pa.m, pa), full.euler_rates(eta, om), dom)

    euler0, om0 = START[flip]
    ys, _ = _rk4_samples(f, tuple(jnp.asarray(a, jnp.float64) for a in (P0, V0, euler0, om0)), dt)
    return np.concatenate([np.asarray(plant.rotation(jnp.asarray(euler0)))[None],
                           np.asarray(jax.vmap(plant.rotation)(ys[2]))])


def _errors(ref, got):
    return (float(np.max(np.linalg.norm(ref[0] - got[0], axis=1))),
            float(np.max(np.linalg.norm(ref[1] - got[1], axis=(1, 2)))),
            float(np.max(np.linalg.norm(ref[2] - got[2], axis=1))))


CASES = {"sinusoids": (False, False), "pitch through 90 deg": (True, False),
         "pitch through 90 deg, motor lag 20 ms": (True, True)}


@pytest.mark.parametrize("name", list(CASES))
def test_rigid_body_matches_newton_euler_reference(name):
    flip, lag = CASES[name]
    with jax.enable_x64(True):
        p = _params(motor_tau=np.asarray(0.02 if lag else 0.0))
        ref = reference(p, flip, lag)
        if flip:  # the history takes the body x-axis over the vertical: pitch through +90 deg, upside down
            elevation = np.degrees(np.arcsin(np.clip(-ref[1][:, 2, 0], -1, 1)))
            top = int(np.argmax(elevation))
            assert elevation[top] > 80.0 and np.min(ref[1][:, 2, 2]) < -0.9, (elevation.max(), ref[1][:, 2, 2].min())
            assert 0 < top < len(elevation) - 1 and elevation[-1] < 45.0  # up to the vertical and down past it
            lock = np.min(np.hypot(ref[1][:, 2, 1], ref[1][:, 2, 2]))  # |cos(pitch)| on the samples
            assert lock < 0.05, lock
        errs = {}
        for dt in DTS:
            got = quavjax_rk4(p, flip, lag, dt)
            assert all(np.all(np.isfinite(a)) for a in got)
            errs[dt] = _errors(ref, got)
            # normalised on read and held at 1 by the stabilising term: ||q|| - 1 is RK4's O(dt^4)
            assert np.max(np.abs(got[3] - 1.0)) < 1e-6, np.max(np.abs(got[3] - 1.0))
        # fourth order: halving dt (10 ms -> 5 ms) divides the error by about 16; measured 16.2-16.4
        # (p, R; Omega without lag), 19.8 (R, Omega with the 20 ms lag, not yet asymptotic at 10 ms)
        for k in range(3):
            ratio = errs[1e-2][k] / errs[5e-3][k]
            assert 13.0 < ratio < 21.0, (name, k, ratio, errs)
        # and at 1.25 ms the two agree to about 1e-10 (the reference's own tolerance is 1e-11 relative)
        e_p, e_R, e_om = errs[1.25e-3]
        assert e_p < 1e-9 and e_R < 1e-9 and e_om < 1e-9, errs
        if flip and not lag:  # the previous Euler-angle state on the same history, the same RK4 step
            e_euler = float(np.max(np.linalg.norm(euler_state_rk4(p, flip, 5e-3) - ref[1], axis=(1, 2))))
            assert e_euler > 1e5 * errs[5e-3][1], (e_euler, errs[5e-3][1])  # measured 2.4e-3 against 1.3e-9


def test_quaternion_helpers_agree_with_the_euler_rotation():
    """rotation_of(quat_from_euler(eta)) = (2.2) R(eta); euler_of inverts it on the principal
    branch; euler_near returns an equivalent triple; at pitch +-90 deg the read-out is finite,
    also its derivative, and keeps phi -/+ psi."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        for _ in range(50):
            eta = jnp.asarray(rng.uniform([-np.pi, -np.pi / 2, -np.pi], [np.pi, np.pi / 2, np.pi]))
            qq = full.quat_from_euler(eta)
            np.testing.assert_allclose(np.asarray(full.rotation_of(qq)), np.asarray(plant.rotation(eta)), atol=1e-14)
            np.testing.assert_allclose(np.asarray(full.body_z_of(qq)), np.asarray(plant.body_z(eta)), atol=1e-14)
            np.testing.assert_allclose(np.asarray(full.euler_of(qq)), np.asarray(eta), atol=1e-10)
            np.testing.assert_allclose(np.asarray(full.euler_of(-3.0 * qq)), np.asarray(eta), atol=1e-10)
            ref = jnp.asarray(rng.uniform(-4, 4, 3))
            near = full.euler_near(eta, ref)
            np.testing.assert_allclose(np.asarray(plant.rotation(near)), np.asarray(plant.rotation(eta)), atol=1e-12)
            assert np.all(np.abs(np.asarray(near - ref)) <= np.pi + 1e-12)
        for th in (np.pi / 2, -np.pi / 2):
            eta = jnp.asarray([0.4, th, -0.7])
            qq = full.quat_from_euler(eta)
            e = np.asarray(full.euler_of(qq))
            np.testing.assert_allclose(np.asarray(plant.rotation(jnp.asarray(e))), np.asarray(plant.rotation(eta)),
                                       atol=1e-12)
            jac = np.asarray(jax.jacfwd(full.euler_of)(qq))
            assert np.all(np.isfinite(e)) and np.all(np.isfinite(jac))
