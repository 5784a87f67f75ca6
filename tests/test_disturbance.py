"""Gusts, measurement noise and delay: off changes nothing, seeded runs are reproducible,
noise reaches the controller, the generators have the stated statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quavjax as q
from quavjax import controller, disturbance as D, integrate, params as P, sim, trig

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
    U0 = controller.LAWS["scalar"].control(pa, setup.basis, err, pa.psi0)[0]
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

        def u_of(t):  # (p, v) = (sin w t, w cos w t) on every axis
            return jnp.sin(w * t) * jnp.ones(3), w * jnp.cos(w * t) * jnp.ones(3)

        def f(t, s):
            return D._pade(u_of(t), s, pa.delay)[1]

        s = D.Sensor((jnp.zeros(3), w * jnp.ones(3)), (jnp.zeros(3), jnp.zeros(3)))
        s = integrate.integrate(f, s, dt=1e-3, n_steps=5000)
        t = 5.0
        y_p, y_v = (np.asarray(y) for y in D._pade(u_of(t), s, pa.delay)[0])
        np.testing.assert_allclose(y_p, np.sin(w * (t - tau)), atol=1e-5)  # (w tau)^5 / 7200-ish phase error
        np.testing.assert_allclose(y_v, w * np.cos(w * (t - tau)), atol=1e-5)
        assert abs(y_p[0] - np.sin(w * t)) > 0.05  # and it is a real delay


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



# --- the Monte Carlo loop's fast path (issue 14): per-step frames agree with the definitions ----
#
# A reference of the definitions, written from the module docstring's equations in NumPy
# (float64, integer hashing in Python ints): lowbias32, 24-bit uniforms, the gust sinusoids,
# Irwin-Hall normals and the linear interpolation of the sensor samples.

_M32 = 0xFFFFFFFF
_GOLD = 0x9E3779B9


def _ref_mix(x):
    x = np.asarray(x, dtype=np.uint64) & _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    return x ^ (x >> 16)


def _ref_hash(seed, stream, index, counter):
    h = _ref_mix(np.uint64(seed) ^ _ref_mix(stream * _GOLD % 2**32))
    h = _ref_mix(h ^ _ref_mix((np.asarray(index, np.uint64) + _GOLD) & _M32))
    return _ref_mix((h + np.asarray(counter, np.uint64) * _GOLD) & _M32)


def _ref_gust(t, seed, std, omega, n=8):
    """(len(t), 3): g_a(t) = sum_k A_a sin(w_ak t + phi_ak) and sum_k A_a per axis."""
    u = ((_ref_hash(seed, 1, 0, np.arange(6 * n)) >> 8).astype(float) + 0.5) / 2**24
    u1, u2 = u.reshape(2, 3, n)
    A = np.asarray(std)[:, None] * np.sqrt(2.0 / n) * np.ones(n)
    uf = 0.95 * u2
    w, phi = omega * uf / (1.0 - uf), 2.0 * np.pi * u1
    g = np.sum(A[None] * np.sin(w[None] * np.asarray(t)[:, None, None] + phi[None]), axis=-1)
    return g, A.sum(-1), np.max(np.abs(w)) * np.max(np.abs(t)) + 2 * np.pi


def _ref_normals(seed, j, channels):
    """(len(j), channels) Irwin-Hall normals z_j: 12 16-bit halves of 6 hashes per channel."""
    j = np.asarray(j)[:, None, None]
    h = _ref_hash(seed, 2, j, np.arange(6)[None, :, None] * 12 + np.arange(channels)[None, None, :])
    return (np.sum((h & 0xFFFF) + (h >> 16), axis=1).astype(float) + 6.0) / 65536.0 - 6.0


def _ref_unit_noise(t, seed, period, channels):
    s = np.asarray(t) / period
    j = np.floor(s)
    f = (s - j)[:, None]
    return (1.0 - f) * _ref_normals(seed, j, channels) + f * _ref_normals(seed, j + 1, channels)


def _fast_frames(pb, dt, n_steps, model="intermediary"):
    """The frames of steps 0..n_steps-1 as the Monte Carlo loop makes them: per-run constants,
    the carry, one advance per step (vmap over the batch, the step index unbatched); the noise
    rows stacked from their channel scalars as the stages read them."""
    spec = D.Spec()

    def one(p):
        prep = D.prepare(p, spec, dt)
        c0 = D.init_carry(prep, p, jnp.zeros((), jnp.int32), dt, model=model)

        def body(c, k):
            fr, c = D.advance(prep, c, k, p, dt)
            return c, fr._replace(noise=tuple(D._stacked(row) for row in fr.noise))  # rows as vectors

        return jax.lax.scan(body, c0, jnp.arange(n_steps, dtype=jnp.int32))[1]

    return jax.jit(jax.vmap(one))(pb)


def _mixed_batch(n_rep=1):
    """Seeds, gust sizes and corner frequencies, noise periods above, at and below dt = 1e-3."""
    periods = [0.02, 0.001, 0.0137, 0.0007, 0.005, 0.003, 0.0004, 0.05]
    n = len(periods) * n_rep
    return P.broadcast_batch(q.paper_params(), n).replace(
        gust_std=jnp.asarray(np.tile([[0.5, 0.3, 0.2], [2.0, 1.0, 0.1]], (n // 2, 1))),
        gust_omega=jnp.asarray(np.resize([1.0, 5.0, 20.0, 0.3], n)),
        noise_p=jnp.ones((n, 3)), noise_v=jnp.ones((n, 3)), noise_att=jnp.ones((n, 3)), noise_rate=jnp.ones((n, 3)),
        noise_period=jnp.asarray(np.resize(periods, n)), delay=jnp.full(n, 0.02),
        dist_seed=jnp.asarray(D.run_seeds(n, offset=100)))


@pytest.mark.parametrize("x64", [True, False])
def test_fast_path_frames_agree_with_the_definitions(x64):
    """Gust and noise at the three RK4 times of every step, sample by sample, against the
    NumPy reference. Gusts within a few u per sinusoid (the sine's polynomials, the
    half-angle identity at t_k + dt/2) plus the argument rounding |w t| u of the definition
    itself, relative to sum(A): in float64 < 1e-12. Noise to the rounding of the interpolation: its
    weight f = s - floor(s), s = t / noise_period, is known to ulp(s), times a slope |z_j+1 - z_j|
    <= 12 (XLA may divide by a reciprocal: the definition as compiled moves by as much), plus a
    few ulps of |z| <= 6: in float64 < 1e-14 (6 + s) for every period, below, at and above dt."""
    dt, n_steps, model = 1e-3, 3000, "full"
    with jax.enable_x64(x64):
        pb = _mixed_batch()
        fr = jax.tree.map(np.asarray, _fast_frames(pb, dt, n_steps, model))
        dtype = np.asarray(fr.gust[0]).dtype
    u = np.finfo(dtype).eps / 2
    k = np.arange(n_steps) * dt
    times = (k, k + 0.5 * dt, k + dt)
    host = {f: np.asarray(getattr(pb, f), float) for f in ("gust_std", "gust_omega", "noise_period", "dist_seed")}
    worst_g = worst_z = 0.0
    for i in range(len(host["dist_seed"])):
        seed = int(host["dist_seed"][i])
        for r, tt in enumerate(times):
            g_ref, sum_a, theta = _ref_gust(tt, seed, host["gust_std"][i], host["gust_omega"][i])
            err = np.max(np.abs(fr.gust[r][i] - g_ref) / sum_a)
            assert err <= (2 * theta + 12) * u, (i, r, err)
            worst_g = max(worst_g, err)
            z_ref = _ref_unit_noise(tt, seed, host["noise_period"][i], 12)
            n_p, n_v, n_att = (a[i] for a in fr.noise[r])
            z = np.concatenate([n_p, n_v, n_att], axis=-1)  # noise_* = 1: the unit noise itself
            err_z = np.max(np.abs(z - z_ref))
            scale = 6 + np.max(tt) / host["noise_period"][i]
            assert err_z <= 24 * u * scale + 48 * u, (i, r, err_z)
            worst_z = max(worst_z, err_z / scale)
    if x64:
        assert worst_g <= 1e-12 and worst_z <= 1e-14, (worst_g, worst_z)


def test_fast_path_frames_do_not_depend_on_dt():
    """The same seed gives the same gust and noise at the same physical times for dt and dt/2
    (steps k of dt and 2k of dt/2, all three RK4 times of dt's step)."""
    with jax.enable_x64(True):
        pb = _mixed_batch()
        a = jax.tree.map(np.asarray, _fast_frames(pb, 1e-3, 1500))
        b = jax.tree.map(np.asarray, _fast_frames(pb, 5e-4, 3000))
    # t_k, t_k + dt/2, t_k + dt of dt are t_2k, t_2k+1 and t_2k+2 of dt/2
    pairs = [(a.gust[0], b.gust[0][:, 0::2]), (a.gust[1], b.gust[0][:, 1::2]), (a.gust[2], b.gust[2][:, 1::2])]
    for r, (x, y) in enumerate(pairs):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * np.max(np.abs(x)), err_msg=f"gust row {r}")
    for part in range(2):  # noise on p, on v
        pairs = [(a.noise[0][part], b.noise[0][part][:, 0::2]), (a.noise[1][part], b.noise[0][part][:, 1::2]),
                 (a.noise[2][part], b.noise[2][part][:, 1::2])]
        for r, (x, y) in enumerate(pairs):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=f"noise {part} row {r}")


def test_later_stages_gives_rk4_its_rows_and_refuses_a_fourth_call():
    fr = D.Frame((jnp.zeros(3), jnp.ones(3), 2 * jnp.ones(3)), (), ())
    seen = []
    g = D.later_stages(lambda t, y, st: seen.append(float(st.gust[0])) or y, fr)
    integrate.rk4_increment(g, 0.0, jnp.zeros(()), 0.1, k1=jnp.zeros(()))
    assert seen == [1.0, 1.0, 2.0]  # k2, k3 at t + dt/2, k4 at t + dt
    with pytest.raises(RuntimeError, match="three"):
        g(0.0, 0.0)
    assert D.stage(fr, 0).gust is fr.gust[0] and D.stage(None, 0) is None


def _disturbed_batch(n):
    """Gusts, noise (periods above and below dt) and delay in one batch, gains scattered."""
    rng = np.random.default_rng(3)
    b = P.broadcast_batch(q.paper_params(), n)
    return b.replace(kappa1=jnp.asarray(rng.uniform(1.0, 8.0, n)), kappa2=jnp.asarray(rng.uniform(2.0, 10.0, n)),
                     gust_std=jnp.asarray(rng.uniform(0.0, 2.0, (n, 3))), gust_omega=jnp.asarray(rng.uniform(0.5, 5.0, n)),
                     noise_p=jnp.full((n, 3), 0.01), noise_v=jnp.full((n, 3), 0.02),
                     noise_period=jnp.asarray(rng.choice([0.02, 0.0137, 0.001, 0.0006], n)),
                     delay=jnp.asarray(rng.uniform(0.02, 0.05, n)), dist_seed=jnp.asarray(D.run_seeds(n, offset=7)))


def test_disturbed_table_independent_of_chunks_and_block_mates():
    """simulate_batch on a disturbed batch: the same table bits for another chunk_size (same
    block_size, as the engine guarantees), for the samples in another order (other block
    mates: the window moves and the short-period fallback run only where some sample of the
    block needs them, which must not change any other sample) and, RK4 being per sample, for
    another block_size (each sample's arithmetic does not depend on how many share its block;
    benchmarks/block_size.py checks the same at blocks of 1,024 to 4,096 on every model)."""
    n, bs = 40, 8
    pb = _disturbed_batch(n)
    kw = dict(t_final=0.3, dt=1e-3, reference=HOVER, progress=False, block_size=bs)
    a = q.simulate_batch(pb, **kw)
    assert a.metadata["config"]["disturbance"] == repr(D.Spec())
    b = q.simulate_batch(pb, chunk_size=16, **kw)
    perm = np.random.default_rng(0).permutation(n)
    c = q.simulate_batch(jax.tree.map(lambda x: x[perm], pb), **kw)
    d = q.simulate_batch(pb, **{**kw, "block_size": 16})
    metrics = a.metric_names
    assert "final_e1" in metrics
    for k in metrics + ["status", "fail_step"]:
        np.testing.assert_array_equal(a.table[k], b.table[k], err_msg=k)
        np.testing.assert_array_equal(a.table[k][perm], c.table[k], err_msg=k)
        np.testing.assert_array_equal(a.table[k], d.table[k], err_msg=k)


def test_monte_carlo_loop_is_the_direct_definition_in_float64():
    """The loop with per-step frames (simulate_batch) against simulate, which evaluates gusts,
    noise and delay from t at every RK4 stage: the same closed loop to rounding."""
    with jax.enable_x64(True):
        pb = _disturbed_batch(4)
        kw = dict(t_final=0.5, dt=1e-3, reference=HOVER)
        res = q.simulate_batch(pb, progress=False, **kw)
        for i in range(4):
            one = jax.tree.map(lambda x: x[i], pb)
            tr = q.simulate(one, save_every=1, disturbance=True, **kw)
            e1 = np.linalg.norm(np.asarray(tr.e1), axis=-1)
            np.testing.assert_allclose(res.table["final_e1"][i], e1[-1], rtol=1e-10)
            np.testing.assert_allclose(res.table["max_e1"][i], e1.max(), rtol=1e-10)


def test_gust_differential_passes_the_fast_path_and_catches_a_wrong_sine():
    """benchmarks/gust_differential.py on one float32 row: the fast path (disturbance.sine, the
    half-angle identity) is within rounding of the definition at every stage with jnp.sin; with
    the sine's leading coefficient off by 4 % (-0.16 for -1/6: sin wrong by up to 3e-3) the same
    row fails. Each run in a subprocess of its own, so no compiled program is shared."""
    import pathlib
    import subprocess
    import sys

    bench = str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks")
    code = ("import sys; sys.path.insert(0, %r); import quavjax.trig as T; T._SIN32 = (%r,) + T._SIN32[1:]; "
            "import gust_differential as G; sys.exit(G.main(['--full', '--only', 'intermediary-scalar-rk4-gusts-float32']))")
    for c0, rc in ((trig._SIN32[0], 0), (-0.16, 1)):
        r = subprocess.run([sys.executable, "-c", code % (bench, c0)], capture_output=True, text=True, timeout=300)
        assert r.returncode == rc, (c0, r.stdout[-1500:], r.stderr[-1500:])
        assert "1 configurations with gusts" in r.stdout


def test_noise_differential_passes_the_fast_path_and_catches_a_wrong_noise():
    """benchmarks/noise_differential.py on one float32 row: the fast path (the window carried and
    interpolated channel by channel) is within rounding of the definition at every stage; with the
    fast path's noise on p 1.5x too large (a stage reading a wrong row of the frame would be off by
    as much) the same row fails. Each run in a subprocess of its own (no compiled program shared)."""
    import pathlib
    import subprocess
    import sys

    bench = str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks")
    wrong = ("import quavjax.disturbance as D; s0 = D.stage; "
             "D.stage = lambda fr, i: (lambda st: st if st is None or not st.noise else "
             "st._replace(noise=(1.5 * st.noise[0],) + st.noise[1:]))(s0(fr, i)); ")
    for patch, rc in (("", 0), (wrong, 1)):
        code = (f"import sys; sys.path.insert(0, {bench!r}); {patch}import noise_differential as N; "
                "sys.exit(N.main(['--full', '--only', 'intermediary-scalar-rk4-noise-float32']))")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert r.returncode == rc, (patch, r.stdout[-1500:], r.stderr[-1500:])
        assert "1 configurations with sensor noise" in r.stdout


def test_sensor_differential_against_the_select():
    """benchmarks/sensor_differential.py on one row: the delayed measurement as computed now
    (u - delay dx, no select) gives the table of the formula before (a select on delay > 0: its
    default --reference; within rounding, and this row was bitwise equal when it changed; the
    concatenated layout before it is --reference concatenated). In a subprocess (no compiled
    program shared)."""
    import pathlib
    import subprocess
    import sys

    bench = str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks")
    row = "intermediary-scalar-rk4_compensated-delay-float32"
    code = f"import sys; sys.path.insert(0, {bench!r}); import sensor_differential as S; sys.exit(S.main(['--only', {row!r}]))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout[-1500:], r.stderr[-1500:])
    assert "1 configurations with a measurement delay" in r.stdout and "0 with unexplained" in r.stdout
