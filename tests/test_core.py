"""Rotation, (4.1), purity (jit/vmap/grad), compile-once and float32 against float64."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import quavjax as q
from quavjax import kernel, plant

angles = st.floats(-math.pi, math.pi, allow_nan=False)
comp = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(angles, st.floats(-1.5, 1.5), angles)
def test_rotation_orthonormal(phi, theta, psi):
    with jax.enable_x64(True):
        R = np.asarray(plant.rotation(jnp.array([phi, theta, psi])))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1.0) < 1e-12
        np.testing.assert_allclose(R[:, 2], np.asarray(plant.body_z(jnp.array([phi, theta, psi]))), atol=1e-14)


@settings(max_examples=80, deadline=None)
@given(comp, comp, st.floats(0.05, 50.0), angles)
def test_attitude_realises_U_when_Uz_positive(ux, uy, uz, yaw):
    with jax.enable_x64(True):
        U = jnp.array([ux, uy, uz])
        att = plant.attitude_from_U(U, yaw)
        realised = plant.body_z(att) * jnp.linalg.norm(U)
        np.testing.assert_allclose(np.asarray(realised), np.asarray(U), atol=1e-9 * (1 + float(jnp.linalg.norm(U))))
        assert abs(float(att[2]) - yaw) < 1e-12


@settings(max_examples=80, deadline=None)
@given(comp, comp, st.floats(-50.0, -0.05), angles)
def test_attitude_cannot_push_down(ux, uy, uz, yaw):
    """For Uz < 0 the body z-axis still points up: the realised force differs from U."""
    with jax.enable_x64(True):
        U = jnp.array([ux, uy, uz])
        att = plant.attitude_from_U(U, yaw)
        realised = plant.body_z(att) * jnp.linalg.norm(U)
        assert float(realised[2]) >= 0.0 > uz
        assert float(jnp.linalg.norm(realised - U)) > 1e-3


def _limits(yaw, tilt_max, uz_min=-math.inf):
    return q.paper_params().replace(yaw=jnp.asarray(yaw), tilt_max=jnp.asarray(tilt_max), uz_min=jnp.asarray(uz_min))


tilts = st.one_of(st.just(math.inf), st.floats(0.01, 3.5))


@settings(max_examples=200, deadline=None)
@given(comp, comp, st.one_of(st.floats(-50.0, 50.0), st.just(0.0), st.floats(-1e-6, 1e-6)), angles, tilts)
def test_commanded_body_z_is_the_trigonometric_composition(ux, uy, uz, yaw, tilt):
    """commanded_body_z (no angles) = body_z of shape_command's angles ((4.1) with the tilt limit),
    float64, Uz of both signs, zero and tiny, limits that bind and that cannot (>= pi/2)."""
    assume(math.hypot(ux, uy, uz) > 1e-12)  # below ||U|| = 1e-15 (the norm's floor) each is a convention
    with jax.enable_x64(True):
        U, p = jnp.array([ux, uy, uz]), _limits(yaw, tilt)
        want = np.asarray(plant.body_z(plant.shape_command(U, p)[0]))
        got = np.asarray(plant.commanded_body_z(U, p))
        # the angles' route loses half the digits near |phi| = pi/2 (arcsin(1 - d) ~ pi/2 - sqrt(2 d)):
        # up to sqrt(eps) ~ 1.5e-8 there (U = (6e-8, 3, 0): 1.49e-8 for the exact 1.99e-8)
        np.testing.assert_allclose(got, want, atol=1e-7)
        assert abs(np.linalg.norm(got) - 1.0) < 1e-14


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_commanded_body_z_within_rounding_of_the_exact_direction(dtype):
    """Unlimited, R e3 is U / ||U|| for Uz > 0 and U with its heading-frame horizontal component
    reversed for Uz < 0 (exact in closed form); the closed form is within 4 eps of it everywhere,
    near-horizontal demands included, where arcsin's slope costs the angles' route digits."""
    rng = np.random.default_rng(3)
    n = 20_000
    U = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-3, 3, (n, 1))
    U[: n // 10, 2] = 0.0
    U[n // 10: n // 5, 2] *= 1e-4  # near-horizontal demands
    yaw = rng.uniform(-4, 4, n)
    with jax.enable_x64(dtype == "float64"):
        Uj, yj = jnp.asarray(U, dtype), jnp.asarray(yaw, dtype)
        p = q.params.broadcast_batch(q.paper_params(), n).replace(yaw=yj)
        got = np.asarray(jax.jit(jax.vmap(plant.commanded_body_z))(Uj, p), np.float64)
        trig = np.asarray(jax.jit(jax.vmap(lambda u, pp: plant.body_z(plant.shape_command(u, pp)[0])))(Uj, p),
                          np.float64)
    U, yaw = np.asarray(Uj, np.float64), np.asarray(yj, np.float64)  # the inputs as rounded
    sp, cp = np.sin(yaw), np.cos(yaw)
    a, b = U[:, 0] * cp + U[:, 1] * sp, U[:, 0] * sp - U[:, 1] * cp
    s = np.where(U[:, 2] >= 0, 1.0, -1.0)  # Uz = 0 is taken as +1e-30, as (4.1) in attitude_from_U
    exact = np.stack([s * a * cp + b * sp, s * a * sp - b * cp, np.abs(U[:, 2])], 1) / np.linalg.norm(U, axis=1)[:, None]
    eps = np.finfo(dtype).eps
    err = np.abs(got - exact).max()
    assert err < 4 * eps, err  # the float64 reference rounds too
    if dtype == "float32":  # what the closed form buys: the angles' route is off by far more there
        assert np.abs(trig - exact).max() > 100 * eps


def test_commanded_body_z_degenerate_demands():
    """U = 0 and Uz = 0 give finite unit vectors: vertical for U = 0 (arctan(0), arcsin(0))."""
    p = q.paper_params()
    for dtype in ("float32", "float64"):
        with jax.enable_x64(dtype == "float64"):
            z = np.asarray(plant.commanded_body_z(jnp.zeros(3, dtype), p))
            np.testing.assert_allclose(z, [0.0, 0.0, 1.0], atol=1e-6)
            h = np.asarray(plant.commanded_body_z(jnp.array([3.0, -4.0, 0.0], dtype), p))
            np.testing.assert_allclose(h, [0.6, -0.8, 0.0], atol=1e-6)


def test_ideal_attitude_equals_intermediary_when_Uz_positive_throughout():
    """Hover from rest near the point: Uz > 0 all along, so the two models coincide."""
    p = q.paper_params().replace(p0=jnp.array([0.1, 0.0, 0.9]), v0=jnp.zeros(3))
    ref = {"kind": "hover", "point": [0.0, 0.0, 1.0]}
    with jax.enable_x64(True):
        a = q.simulate(p, t_final=2.0, reference=ref, model="intermediary")
        b = q.simulate(p, t_final=2.0, reference=ref, model="ideal_attitude")
        assert float(jnp.min(a.U[:, 2])) > 0
        np.testing.assert_allclose(np.asarray(a.p), np.asarray(b.p), atol=1e-10)
        # the paper's case asks for Uz < 0 at t = 0, so there the models differ
        c = q.simulate(q.paper_params(), t_final=2.0, model="intermediary")
        d = q.simulate(q.paper_params(), t_final=2.0, model="ideal_attitude")
        assert float(c.U[0, 2]) < 0
        assert float(jnp.max(jnp.abs(c.p - d.p))) > 1e-3


def test_thrust_and_tilt_limits_bind():
    p = q.paper_params().replace(thrust_max=jnp.asarray(8.0), tilt_max=jnp.asarray(0.3))
    tr = q.simulate(p, t_final=2.0, dt=2e-3, model="ideal_attitude")
    assert float(jnp.max(tr.thrust)) <= 8.0 + 1e-5
    assert float(jnp.max(jnp.abs(tr.attitude[:, :2]))) <= 0.3 + 1e-6


def test_paper_initial_control():
    tr = q.simulate(q.paper_params(), t_final=0.1, save_every=100)
    np.testing.assert_allclose(np.asarray(tr.U[0]), [-10.8, 1009.2, -58.8], rtol=1e-5)
    assert float(tr.thrust[0]) == pytest.approx(0.5 * float(jnp.linalg.norm(tr.U[0])), rel=1e-6)


def test_vmap_batch_rows_equal_single_runs():
    base = q.paper_params()
    k1 = jnp.array([18.0, 5.0, 2.0])
    batch = q.params.broadcast_batch(base, 3).replace(kappa1=k1)
    run = lambda p: q.simulate(p, t_final=1.0, dt=2e-3, save_every=50)
    out = jax.jit(jax.vmap(run))(batch)
    for i in range(3):
        single = run(base.replace(kappa1=k1[i]))
        np.testing.assert_allclose(np.asarray(out.p[i]), np.asarray(single.p), rtol=1e-6, atol=1e-6)
    one = jax.vmap(run)(q.params.broadcast_batch(base, 1))
    np.testing.assert_allclose(np.asarray(one.p[0]), np.asarray(run(base).p), rtol=1e-6, atol=1e-6)


def test_compiles_once_for_different_gains():
    before = kernel._simulate._cache_size()
    for k in (3.0, 7.0, 11.0):
        q.simulate(q.paper_params().replace(kappa1=jnp.asarray(k), K=jnp.full(3, k / 10)), t_final=0.5, dt=5e-3, save_every=10)
    assert kernel._simulate._cache_size() - before == 1


def test_grad_matches_finite_difference():
    with jax.enable_x64(True):
        def cost(k2):
            tr = q.simulate(q.paper_params().replace(kappa2=k2), t_final=1.0, dt=5e-3, save_every=200)
            return jnp.sum(tr.e1[-1] ** 2)

        g = float(jax.grad(cost)(jnp.asarray(12.0)))
        h = 1e-5
        fd = (float(cost(jnp.asarray(12.0 + h))) - float(cost(jnp.asarray(12.0 - h)))) / (2 * h)
        assert np.isfinite(g) and g == pytest.approx(fd, rel=1e-5)


def test_float32_agrees_with_float64():
    """Paper case, 20 s at dt = 1e-3: float32 roundoff stays below 2e-4 m (5e-5 measured),
    and below 2e-5 m with the Kahan-compensated update (5e-6 measured)."""
    with jax.enable_x64(True):
        ref = np.asarray(q.simulate(q.paper_params()).p)
    plain = q.simulate(q.paper_params())
    kahan = q.simulate(q.paper_params(), compensated=True)
    assert plain.p.dtype == np.float32
    e_plain = np.max(np.abs(np.asarray(plain.p) - ref))
    e_kahan = np.max(np.abs(np.asarray(kahan.p) - ref))
    assert e_plain < 2e-4
    assert e_kahan < 2e-5
    assert e_kahan < e_plain


def test_references_are_consistent():
    """dp_r and ddp_r are the derivatives of p_r (checked with jax.jacfwd)."""
    with jax.enable_x64(True):
        for spec in ({"kind": "helix"}, {"kind": "hover", "point": [1, -1, 2]}, {"kind": "step"}, {"kind": "figure8"}):
            ref = q.make_reference(spec)
            for t in (0.3, 1.0, 2.7):
                t = jnp.asarray(t)
                p, dp, ddp = ref(t)
                np.testing.assert_allclose(np.asarray(jax.jacfwd(lambda s: ref(s)[0])(t)), np.asarray(dp), atol=1e-9)
                np.testing.assert_allclose(np.asarray(jax.jacfwd(lambda s: ref(s)[1])(t)), np.asarray(ddp), atol=1e-9)


def test_basis_matches_direct_formula():
    with jax.enable_x64(True):
        b = q.paper_basis(width=1.5)
        chi = jnp.array([0.3, -1.2, 2.0, 4.0, -3.0, 0.5])
        direct = np.exp(-np.sum((np.asarray(chi) - np.asarray(b.centres)) ** 2, axis=1) / (2 * 1.5**2))
        np.testing.assert_allclose(np.asarray(q.basis.features(b, chi)), direct, rtol=1e-12)
        np.testing.assert_allclose(float(q.basis.sq_norm(b, chi)), np.sum(direct**2), rtol=1e-12)
        g = q.grid_basis(per_axis=2)
        assert g.centres.shape == (64, 6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": -1e-3}, "dt"),
        ({"t_final": 0.0}, "t_final"),
        ({"t_final": 1.0, "dt": 0.3}, "whole number"),
        ({"save_every": 7, "t_final": 1.0}, "save_every"),
        ({"model": "nope"}, "model"),
        ({"law": "nope"}, "law"),
        ({"reference": {"kind": "circle"}}, "reference.kind"),
        ({"reference": {"kind": "hover", "radius": 2}}, "no field"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        q.simulate(q.paper_params(), **{"t_final": 1.0, **kwargs})


def test_replace_rejects_unknown_field():
    with pytest.raises(TypeError, match="no field"):
        q.paper_params().replace(kapa1=2.0)


def test_stored_stage_rates_change_no_value():
    """integrate.stored (the RK4 stages' rates written once on the CPU) is the identity: bit for
    bit, -0.0, NaN and inf included, with t unbatched (a conditional), batched (a select) and
    under jvp; and on the CPU it is a conditional in the compiled loop."""
    from quavjax.integrate import stored

    x = {"a": jnp.array([-0.0, 1e-38, jnp.nan, jnp.inf, -3.5], jnp.float32), "b": jnp.float32(-0.0)}

    def same(u, v):
        for p, r in zip(jax.tree.leaves(u), jax.tree.leaves(v)):
            np.testing.assert_array_equal(np.asarray(p).view(np.uint32), np.asarray(r).view(np.uint32))

    same(jax.jit(stored)(jnp.float32(0.25), x), x)
    tb = jnp.array([0.0, 1.0, 2.0], jnp.float32)
    xb = jax.tree.map(lambda a: jnp.stack([a, a, a]), x)
    same(jax.jit(jax.vmap(stored))(tb, xb), xb)
    tang = jax.jvp(lambda a: stored(jnp.float32(1.0), a * 2.0), (jnp.arange(3.0),), (jnp.ones(3),))
    np.testing.assert_array_equal(tang[1], 2.0 * np.ones(3))
    if jax.default_backend() == "cpu":
        hlo = jax.jit(stored).lower(jnp.float32(0.25), x).compile().as_text()
        assert "conditional(" in hlo


def test_attitude_differential_passes_the_closed_form_and_catches_a_forgotten_limit(monkeypatch):
    """benchmarks/attitude_differential.py on one float32 row with limits: the closed form is within
    rounding of the angles' route; a closed form that forgets the tilt limit fails the same row."""
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import attitude_differential as A

    c = dict(model="ideal_attitude", law="scalar", integrator="rk4", disturbance="none", dtype="float32", limits=True)
    row = A.compare(c, 64, 2.0, 0.01)
    assert row["ok"] and row["config"].endswith("+limits"), row
    right = plant.commanded_body_z
    monkeypatch.setattr(plant, "commanded_body_z", lambda U, params: right(U, params.replace(tilt_max=jnp.inf)))
    bad = A.compare(c, 64, 2.0, 0.01)
    assert not bad["ok"] and bad["unexplained"] > 0, bad
