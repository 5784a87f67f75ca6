"""Step choice from a tolerance (quavjax.mc.accuracy) and the fast kernel's formulation."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quavjax import basis as rbf
from quavjax import controller, kernel, plant, sim
from quavjax.mc import accuracy
from quavjax.params import broadcast_batch, paper_params


def _batch(n, seed=0):
    rng = np.random.default_rng(seed)
    base = broadcast_batch(paper_params(), n)
    return base.replace(
        kappa1=jnp.asarray(rng.uniform(1, 30, n)), kappa2=jnp.asarray(rng.uniform(2, 20, n)),
        K=jnp.asarray(rng.uniform(0, 1, (n, 3))), p0=jnp.asarray(rng.uniform(-1, 1, (n, 3))),
        v0=jnp.asarray(rng.uniform(-1, 1, (n, 3))), psi0=jnp.asarray(rng.uniform(0, 1, n)),
    ).as_arrays()


def test_choose_dt_meets_tolerance_checked_against_scipy():
    pytest.importorskip("scipy")
    pb = _batch(40, seed=1)
    tol, tf = 1e-5, 0.5
    dt, info = accuracy.choose_dt(pb, tol, t_final=tf, subsample=4, seed=0, return_info=True)
    assert abs(dt * info.n_steps - tf) < 1e-12
    assert info.est_error <= tol
    # the stiffest sample of the batch is always in the subsample
    k1k2 = np.asarray(pb.kappa1) * np.asarray(pb.kappa2)
    assert int(np.argmax(k1k2)) in set(info.indices.tolist())
    chk = accuracy.check_accuracy(pb, dt, t_final=tf, subsample=4, seed=0, dtype="float64")
    assert chk["max_pos_error"] <= tol
    # not needlessly small: RK4 at the chosen step is within a factor 20 of the tolerance
    assert chk["max_pos_error"] >= tol / 20
    # and the step-doubling estimate predicts the measured error
    assert 0.5 < info.est_error / chk["max_pos_error"] < 2.0
    # twice the step misses the tolerance (error ~ dt^4), so the answer is near the largest
    n_coarse = info.n_steps // 2
    chk2 = accuracy.check_accuracy(pb, tf / n_coarse, t_final=tf, subsample=4, seed=0, dtype="float64")
    assert chk2["max_pos_error"] > tol


def test_check_accuracy_takes_the_runs_objects():
    """The run's ClosedLoop and solver, or their flat names, check the same run; the tight solve
    is its own object (a string solver= or a reference rtol= of the old signature is refused)."""
    import quavjax as q
    from quavjax.mc import TightSolve

    pytest.importorskip("scipy")
    pb = _batch(6, seed=4)
    kw = dict(t_final=0.5, subsample=3, seed=0)
    flat = accuracy.check_accuracy(pb, 0.05, model="ideal_attitude", compensated=True, **kw)
    obj = accuracy.check_accuracy(pb, loop=q.ClosedLoop(model="ideal_attitude"),
                                  solver=q.RK4(dt=0.05, compensated=True), tight=TightSolve(rtol=1e-12), **kw)
    assert flat["per_sample_max"] == obj["per_sample_max"] and flat["compensated"] and obj["dt"] == 0.05
    coarse = accuracy.check_accuracy(pb, 0.05, tight=TightSolve(rtol=1e-6, atol=1e-6), **kw)
    assert "rtol=1e-06" in coarse["reference_solver"]
    with pytest.raises(ValueError, match="tight=TightSolve"):
        accuracy.check_accuracy(pb, 0.05, solver="scipy", **kw)
    for extra in ({}, {"integrator": "rk4"}):
        with pytest.raises(ValueError, match="tolerances of a dopri5 run"):
            accuracy.check_accuracy(pb, 0.05, rtol=1e-10, **extra, **kw)
    with pytest.raises(ValueError, match="dt set both"):
        accuracy.check_accuracy(pb, 0.05, solver=q.RK4(dt=0.01), **kw)
    with pytest.raises(ValueError, match="method"):
        TightSolve(method="radau")
    with pytest.raises(TypeError, match="unexpected keyword argument 'integrator_rtol'"):
        accuracy.check_accuracy(pb, 0.05, integrator_rtol=1e-6, **kw)
    # choose_dt takes the loop the same way
    a = accuracy.choose_dt(pb, 1e-3, t_final=0.5, subsample=3, model="ideal_attitude")
    b = accuracy.choose_dt(pb, 1e-3, t_final=0.5, subsample=3, loop=q.ClosedLoop(model="ideal_attitude"))
    assert a == b
    with pytest.raises(ValueError, match="model set both"):
        accuracy.choose_dt(pb, 1e-3, t_final=0.5, loop=q.ClosedLoop(), model="full")


def test_pick_subsample_and_validation():
    pb = _batch(50, seed=2)
    idx = accuracy.pick_subsample(pb, 8, seed=3)
    assert len(idx) == 8 and len(set(idx.tolist())) == 8
    k1, k2 = np.asarray(pb.kappa1), np.asarray(pb.kappa2)
    assert set(np.argsort(-k1 * k2)[:2]) <= set(idx.tolist())
    assert set(np.argsort(k2)[:2]) <= set(idx.tolist())
    assert np.array_equal(idx, accuracy.pick_subsample(pb, 8, seed=3))  # reproducible from the seed
    assert len(accuracy.pick_subsample(_batch(3), 16)) == 3
    with pytest.raises(ValueError, match="tol"):
        accuracy.choose_dt(pb, -1.0, t_final=1.0)
    with pytest.raises(ValueError, match="t_final"):
        accuracy.choose_dt(pb, 1e-4, t_final=0.0)
    with pytest.raises(ValueError, match="law"):
        accuracy.choose_dt(pb, 1e-4, t_final=1.0, law="nope")
    with pytest.raises(ValueError, match="subsample"):
        accuracy.pick_subsample(pb, 0)
    with pytest.raises(ValueError, match="not a whole number"):
        accuracy.check_accuracy(pb, 0.3, t_final=1.0)


# --- the kernel's formulation against straightforward implementations -------------------------


def _direct_sq_norm(centres, width, chi):
    d = np.asarray(chi, np.float64)[None, :] - np.asarray(centres, np.float64)
    return float(np.sum(np.exp(-np.sum(d * d, axis=1) / float(width) ** 2)))


def test_basis_fast_paths_match_direct_formula():
    rng = np.random.default_rng(0)
    diag = rbf.paper_basis()
    assert isinstance(diag, rbf.DiagonalBasis) and isinstance(diag, rbf.Basis)
    plain = rbf.Basis(diag.centres, diag.width)  # same centres, generic path
    grid = rbf.grid_basis(2, width=1.5)
    for _ in range(5):
        chi = jnp.asarray(rng.uniform(-8, 8, 6))
        for b in (diag, plain, grid):
            assert float(rbf.sq_norm(b, chi)) == pytest.approx(_direct_sq_norm(b.centres, b.width, chi), rel=1e-5, abs=1e-12)
        np.testing.assert_allclose(rbf.features(diag, chi), rbf.features(plain, chi), rtol=1e-5, atol=1e-30)
    # the marker survives jit (pytree node type) and a _replace drops it (new centres may not be diagonal)
    out = jax.jit(lambda b: b)(diag)
    assert type(out) is rbf.WindowedBasis
    assert type(diag._replace(width=jnp.asarray(2.0))) is rbf.Basis
    # a non-diagonal centre set given as DiagonalBasis would be wrong: the generic Basis stays right
    c = jnp.asarray(rng.uniform(-3, 3, (4, 6)))
    chi = jnp.asarray(rng.uniform(-3, 3, 6))
    assert float(rbf.sq_norm(rbf.Basis(c, jnp.asarray(1.0)), chi)) == pytest.approx(_direct_sq_norm(c, 1.0, chi), rel=1e-5)


def test_written_out_sums_match_numpy():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=3), rng.normal(size=3)
    assert float(controller._dot3(jnp.asarray(a), jnp.asarray(b))) == pytest.approx(float(a @ b), rel=1e-6)
    assert float(plant.thrust(jnp.asarray(a), 0.5)) == pytest.approx(0.5 * float(np.linalg.norm(a)), rel=1e-6)


def test_diagonal_fast_path_does_not_change_the_closed_loop():
    """The closed-loop rate with the DiagonalBasis (fast path) == with the same centres as a
    plain Basis (generic path), at random states and times, for both laws."""
    rng = np.random.default_rng(4)
    d = rbf.paper_basis()
    plain = rbf.Basis(d.centres, d.width)
    p = paper_params()
    for law in ("scalar", "matrix"):
        s_fast, s_plain = sim.make_setup(None, d), sim.make_setup(None, plain)
        for _ in range(3):
            y = sim.initial_state(p, d, law)
            y = y._replace(p=jnp.asarray(rng.uniform(-3, 3, 3)), v=jnp.asarray(rng.uniform(-3, 3, 3)))
            if law == "matrix":
                y = y._replace(adapt=jnp.asarray(rng.normal(size=(16, 3))))
            t = float(rng.uniform(0, 5))
            fa = sim.signals_and_rate(t, y, p, s_fast, model="intermediary", law=law)
            fb = sim.signals_and_rate(t, y, p, s_plain, model="intermediary", law=law)
            for a, b in zip(jax.tree.leaves(fa), jax.tree.leaves(fb)):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-5)


def test_solve_adaptive_matches_fine_rk4():
    pytest.importorskip("diffrax")
    from quavjax.mc import adaptive

    pb = _batch(3, seed=5)
    sol = adaptive.solve_adaptive(pb, t_final=0.5, rtol=1e-9, n_save=6)
    assert sol.p.shape == (3, 6, 3) and sol.ok.all() and (sol.n_steps > 10).all()
    for i in range(3):
        tr = kernel.simulate(jax.tree.map(lambda a: a[i], pb), t_final=0.5, dt=1e-3, save_every=100)
        np.testing.assert_allclose(sol.p[i], np.asarray(tr.p), rtol=0, atol=2e-5)  # float32 run
    with pytest.raises(ValueError, match="solver"):
        adaptive.solve_adaptive(pb, t_final=0.5, solver="euler")
    with pytest.raises(ValueError, match="rtol"):
        adaptive.solve_adaptive(pb, t_final=0.5, rtol=0.0)


def test_importing_quavjax_starts_no_backend():
    """XLA flags can only be set before a backend starts: no quavjax import may start one
    (a module-level jax.default_backend() or jnp array did once, and silently cost 2x)."""
    code = ("import quavjax, quavjax.mc, quavjax.analysis, quavjax.report, quavjax.app.cli; "
            "from quavjax import _xla; print(_xla.backend_started())")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "False"


def test_choose_dt_and_check_see_the_gusts():
    """With gusts in the batch, choose_dt's step doubling and check_accuracy's reference both
    include them ("auto"), and the chosen dt meets the tolerance on the disturbed loop."""
    pb = broadcast_batch(paper_params(), 4).replace(
        kappa1=jnp.asarray([2.0, 5.0, 10.0, 20.0]), kappa2=jnp.asarray([4.0, 8.0, 12.0, 16.0]),
        gust_std=jnp.asarray(np.tile([3.0, 2.0, 1.0], (4, 1))))
    tol = 1e-4
    with jax.enable_x64(True):
        dt_on, info_on = accuracy.choose_dt(pb, tol, t_final=2.0, subsample=4, return_info=True)
        _, info_off = accuracy.choose_dt(pb, tol, t_final=2.0, subsample=4, return_info=True, disturbance=None)
        assert info_on.history != info_off.history  # the gusts changed the estimate
        chk = accuracy.check_accuracy(pb, dt_on, t_final=2.0, subsample=4, dtype="float64")
    assert "n_gust" in chk["disturbance"] and 0 < chk["max_pos_error"] <= tol


def test_a_diverging_sample_is_not_compared_and_does_not_spoil_the_others():
    """One diverging sample stopped the stacked DOP853 solve, and every error became inf with a
    SciPy RuntimeWarning (issue 12): now it is listed as not comparable, the others are measured."""
    import warnings

    import jax.numpy as jnp

    import quavjax as q
    from quavjax import mc

    p = q.params.broadcast_batch(q.paper_params(), 4)
    K = np.tile(np.asarray(q.paper_params().K, float), (4, 1))
    K[1] = -30.0  # a strongly destabilising damping: sample 1 diverges
    p = p.replace(K=jnp.asarray(K))
    r = q.simulate_batch(p, t_final=3.0, dt=0.01, progress=False)
    assert r.table["status"].tolist() == [0, 1, 0, 0]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        a = mc.check_accuracy(p, 0.01, t_final=3.0, subsample=4, table=r.table)
    assert not [x for x in w if issubclass(x.category, RuntimeWarning)], [str(x.message) for x in w]
    assert a["not_comparable"] == [1] and a["n_compared"] == 3
    assert np.isnan(a["per_sample_max"][a["indices"].index(1)])
    assert 0 < a["max_pos_error"] < 1e-3 and a["worst_index"] != 1
    assert a["table_check"]["status_disagrees"] == []
