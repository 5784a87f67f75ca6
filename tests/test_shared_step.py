"""The Dormand-Prince 5(4) step (order, error estimate, dense output) and the shared-step
adaptive engine (simulate_batch(integrator="dopri5")): against RK4, failures, invariance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm

import quavjax.mc as mc
from quavjax.integrate import dense_eval, dopri5_step
from quavjax.params import Params, field_names

from test_mc_engine import KW, NONFINITE, UNSTABLE, make_batch

A = np.array([[-0.5, 2.0], [-2.0, -0.3]])
Y0 = np.array([1.0, 0.0])


def _exact(t):
    return expm(A * t) @ Y0


def _run_fixed(n, theta=0.37, loop=False):
    """n fixed DP5 steps over [0, 2] of y' = A y (float64): end error, max dense error at theta,
    the first step's error estimate. loop: dopri5_step's stage layout."""
    with jax.enable_x64(True):
        f = lambda t, y: jnp.asarray(A) @ y  # noqa: E731
        h, y, t = 2.0 / n, jnp.asarray(Y0), 0.0
        k1, dense_err, est0 = f(t, y), 0.0, None
        for _ in range(n):
            st = dopri5_step(f, t, y, h, k1, loop=loop)
            est0 = float(np.max(np.abs(np.asarray(st.err)))) if est0 is None else est0
            dense_err = max(dense_err, float(np.max(np.abs(np.asarray(dense_eval(st.dense, theta)) - _exact(t + theta * h)))))
            y, k1, t = st.y1, st.k7, t + h
        return float(np.max(np.abs(np.asarray(y) - _exact(2.0)))), dense_err, est0


@pytest.mark.parametrize("loop", [False, True])
def test_dopri5_orders_against_the_matrix_exponential(loop):
    e = [_run_fixed(n, loop=loop) for n in (10, 20, 40)]
    for a, b in zip(e, e[1:]):
        assert 25 < a[0] / b[0] < 45  # 5th-order solution: error / 32 per halving
        assert 22 < a[1] / b[1] < 45  # 4th-order dense output: local error O(h^5)
        assert 22 < a[2] / b[2] < 45  # the local error estimate is O(h^5)
    # and the values at theta = 0 and 1 are the step's ends
    with jax.enable_x64(True):
        f = lambda t, y: jnp.asarray(A) @ y  # noqa: E731
        st = dopri5_step(f, 0.0, jnp.asarray(Y0), 0.1, f(0.0, jnp.asarray(Y0)), loop=loop)
        np.testing.assert_allclose(dense_eval(st.dense, 0.0), Y0, atol=1e-15)
        np.testing.assert_allclose(dense_eval(st.dense, 1.0), st.y1, atol=1e-15)


def test_dopri5_stage_layouts_agree_to_rounding():
    """The written-out stages and the stage loop are one method: every output of a step of a
    nonlinear pytree ODE within float64 rounding of the other's (not bitwise: FMA contraction
    and summation order differ)."""
    def f(t, y):
        return {"a": jnp.sin(y["b"]) * y["a"] + t, "b": -y["a"] ** 2 + jnp.cos(3.0 * t) * y["b"]}

    with jax.enable_x64(True):
        y = {"a": jnp.asarray([0.3, -1.2, 2.0]), "b": jnp.asarray([1.0, 0.5, -0.7])}
        k1 = f(0.2, y)
        out, ref = (dopri5_step(f, 0.2, y, 0.05, k1, loop=loop) for loop in (False, True))
        for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(ref)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-15)
        # and the step is a step: y1 moved by about h f(y)
        assert float(jnp.max(jnp.abs(out.y1["a"] - y["a"]))) > 1e-3


AD = dict(KW, integrator="dopri5", rtol=1e-7, atol=1e-9)


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture(scope="module")
def adaptive(batch):
    return mc.simulate_batch(batch, **AD)


def test_shared_step_agrees_with_rk4_and_flags_failures(batch, adaptive):
    rk4 = mc.simulate_batch(batch, **{**KW, "dt": 0.001})  # fine RK4, sampled every step
    st = adaptive.table["status"]
    assert st[NONFINITE] == 2 and adaptive.table["fail_step"][NONFINITE] == 0
    for i in UNSTABLE:
        assert st[i] == 1 and 0 < adaptive.table["fail_step"][i] <= 50
    ok = np.nonzero(st == 0)[0]
    assert len(ok) == 37
    # final_e1 and max_L2 do not depend on the grid (t_final; L2 peaks at t = 0): tight agreement
    for k in ("final_e1", "max_L2", "max_adapt"):
        np.testing.assert_allclose(adaptive.table[k][ok], rk4.table[k][ok], rtol=1e-4, atol=1e-6, err_msg=k)
    # maxima on the 0.01 s grid are at most the 1 ms grid's, and close to them
    for k in ("max_e1", "max_U", "max_thrust"):
        a, b = adaptive.table[k][ok], rk4.table[k][ok]
        assert np.all(a <= b * (1 + 1e-5) + 1e-7), k
        np.testing.assert_allclose(a, b, rtol=0.05, err_msg=k)
    n_acc = adaptive.table["n_accepted"]
    assert np.all(n_acc > 0) and "n_accepted" not in adaptive.metric_names
    assert adaptive.metadata["config"]["integrator"] == "dopri5"


def test_shared_step_matches_rk4_on_the_same_grid(batch):
    """Same metric grid (dt = 0.01): dopri5 at a tight tolerance vs RK4 at dt = 0.01 agree to RK4's
    own truncation error, metric by metric (all metrics, also the windowed ones)."""
    ad = mc.simulate_batch(batch, **{**AD, "rtol": 1e-9, "atol": 1e-11})
    rk = mc.simulate_batch(batch, **KW)
    ok = np.nonzero((ad.table["status"] == 0) & (rk.table["status"] == 0))[0]
    for k in rk.metric_names:
        if k in ("settling_time", "time_uz_nonpos"):
            continue  # threshold crossings: may move by one grid point
        np.testing.assert_allclose(ad.table[k][ok], rk.table[k][ok], rtol=2e-3, atol=1e-5, err_msg=k)


def test_shared_step_chunk_size_invariance_bitwise(batch, adaptive):
    other = mc.simulate_batch(batch, **{**AD, "chunk_size": 40})
    for k in adaptive.metric_names + ["status", "fail_step", "n_accepted", "n_rejected"]:
        np.testing.assert_array_equal(adaptive.table[k], other.table[k], err_msg=k)


def test_shared_step_unfinished_and_validation(batch):
    short = mc.simulate_batch(batch, **{**AD, "max_steps": 3})
    st = short.table["status"]
    assert np.all(st[st != 2] == 3) and short.counts()["unfinished"] == 39
    assert mc.summary(short, tol=1.0)["metrics"]["rms_e1"]["count"] == 0  # unfinished stay out of the statistics
    with pytest.raises(ValueError, match="integrator"):
        mc.simulate_batch(batch, **{**KW, "integrator": "euler"})
    with pytest.raises(ValueError, match="rtol"):
        mc.simulate_batch(batch, **{**AD, "rtol": 0.0})
    with pytest.raises(ValueError, match="max_steps"):
        mc.simulate_batch(batch, **{**AD, "max_steps": 0})
    with pytest.raises(ValueError, match="compensated"):
        mc.simulate_batch(batch, **{**AD, "compensated": True})


def test_shared_step_traces_and_accuracy_check(batch):
    res = mc.simulate_batch(batch, **{**AD, "save_traces": [0, 3]})
    tr = res.traces
    assert tr["e1_norm"].shape == (2, 51)
    np.testing.assert_allclose(tr["e1_norm"][:, -1], res.table["final_e1"][[0, 3]], rtol=1e-4)
    good = [i for i in range(8) if i not in UNSTABLE and i != NONFINITE]  # stable samples
    sub = jax.tree.map(lambda a: np.asarray(a)[good], batch)
    with jax.enable_x64(True):
        acc = mc.check_accuracy(sub, 0.01, t_final=0.5, subsample=4, integrator="dopri5", rtol=1e-6, atol=1e-8,
                                dtype="float64")
    assert acc["steps"]["accepted"] > 0 and "dopri5" in acc["integrator"]
    assert 0 < acc["max_pos_error"] < 1e-5


def test_shared_step_with_gusts_and_delay_noise_refused():
    """Gusts and the measurement delay are smooth: dopri5 handles them and agrees with fine RK4;
    sensor noise (piecewise constant) is refused with a clear message."""
    base = make_batch()
    keep = [i for i in range(12) if i not in UNSTABLE and i != NONFINITE]
    cols = {f: np.asarray(getattr(base, f))[keep] for f in field_names()}
    n = len(keep)
    cols["gust_std"] = np.tile([0.5, 0.3, 0.2], (n, 1))
    cols["delay"] = np.full(n, 0.02)
    b = Params(**cols)
    kw = dict(KW, t_final=0.5)
    ad = mc.simulate_batch(b, **{**kw, "integrator": "dopri5", "rtol": 1e-7, "atol": 1e-9})
    rk = mc.simulate_batch(b, **{**kw, "dt": 0.001})
    assert np.all(ad.table["status"] == 0)
    np.testing.assert_allclose(ad.table["final_e1"], rk.table["final_e1"], rtol=1e-4, atol=1e-6)
    cols["noise_p"] = np.full((n, 3), 0.01)
    with pytest.raises(ValueError, match="sensor noise"):
        mc.simulate_batch(Params(**cols), **{**kw, "integrator": "dopri5"})


def test_stage_differential_passes_the_written_out_stages_and_catches_a_wrong_one():
    """benchmarks/stage_differential.py on one float32 row: the written-out stages are within
    rounding of the stage loop; with the weight b3 1 % off in the written-out stages only (weights
    that no longer sum to 1) the same row fails. Each run in a subprocess (no compiled program shared)."""
    import pathlib
    import subprocess
    import sys

    bench = str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks")
    code = ("import sys; sys.path.insert(0, %r); import quavjax.integrate as I; I._DP_B = I._DP_B[:2] + (I._DP_B[2] * %r,) + I._DP_B[3:]; "
            "import stage_differential as S; sys.exit(S.main(['--full', '--only', 'intermediary-scalar-dopri5-none-float32', '--n', '16', '--t-final', '1.0']))")
    for scale, rc in ((1.0, 0), (1.01, 1)):
        r = subprocess.run([sys.executable, "-c", code % (bench, scale)], capture_output=True, text=True, timeout=300)
        assert r.returncode == rc, (scale, r.stdout[-1500:], r.stderr[-1500:])
        assert "1 configurations with dopri5" in r.stdout
