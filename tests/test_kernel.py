"""One kernel (issue 11): simulate, simulate_batch's table and traces, and the analyses' objective
all run quavjax.kernel._one_sample, so they agree: a simulate trace is the table sample's trace
(to the rounding of vmapped code), a failed run is flagged the same way in both, and the
objective's quantities are the table's columns of the same names."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quavjax.mc as mc
from quavjax import kernel
from quavjax.analysis import objective as ob
from quavjax.params import Params, broadcast_batch, field_names, paper_params
from quavjax.sim import make_setup

T, DT = 0.5, 0.01


def _batch(n=6, seed=4):
    spec = {"fields": {"kappa1": {"kind": "uniform", "low": 2, "high": 20},
                       "K": {"kind": "uniform", "low": 0, "high": 1},
                       "p0": {"kind": "uniform", "low": -1, "high": 1}}}
    return mc.sample(spec, n, seed=seed)


def _row(batch, i):
    return Params(**{f: np.asarray(getattr(batch, f))[i] for f in field_names()})


# rtol: float32 rounding, amplified along the run; the full model's fast attitude loop (and this
# batch's violent climbs, p_z ~ 90 m) amplifies it most
@pytest.mark.parametrize("model,rtol", [("intermediary", 2e-5), ("ideal_attitude", 2e-5), ("full", 1e-4)])
def test_simulate_trace_is_the_batch_samples_trace(model, rtol):
    b = _batch()
    res = mc.simulate_batch(b, t_final=T, dt=DT, model=model, save_traces=[1, 4], trace_every=5, block_size=8,
                            progress=False, devices=1)
    tr_b = res.traces
    for j, i in enumerate(tr_b["sample_index"]):
        tr = kernel.simulate(_row(b, int(i)), t_final=T, dt=DT, save_every=5, model=model)
        assert int(tr.status) == 0 and int(tr.fail_step) == -1 == int(tr_b["fail_step"][j])
        np.testing.assert_allclose(np.asarray(tr.t), tr_b["t"], rtol=1e-6)
        for key, mine in (("p", tr.p), ("e1", tr.e1), ("L2", tr.L2), ("thrust", tr.thrust),
                          ("adapt", tr.adapt_norm), ("nn_term", tr.nn_term), ("Uz", tr.U[:, 2])):
            np.testing.assert_allclose(np.asarray(mine), tr_b[key][j], rtol=rtol, atol=1e-6, err_msg=key)
        # and the table row of that sample is a reduction of the same states
        e = np.linalg.norm(np.asarray(tr.e1, np.float64), axis=1)
        assert res.row(int(i))["final_e1"] == pytest.approx(e[-1], rel=rtol, abs=1e-7)


def test_simulate_flags_a_failed_run_as_the_table_does():
    """A run that overflows: simulate's status / fail_step are the table's (blowup = inf there
    too), its records before fail_step are finite and from fail_step on NaN (not the frozen
    state, which would read as a bounded run)."""
    p = paper_params().replace(K=(-900.0, -900.0, -900.0))  # outside RANGES: the kernel directly
    setup = make_setup()
    n_steps, every = 200, 10
    tr = kernel._simulate(p.as_arrays(), setup, dt=DT, n_steps=n_steps, save_every=every, model="intermediary",
                          law="scalar", compensated=False)
    res = mc.simulate_batch(broadcast_batch(p, 2), t_final=n_steps * DT, dt=DT, blowup=float("inf"),
                            metrics=["final_e1"], progress=False, devices=1, block_size=8)
    assert int(tr.status) == 2 == int(res.table["status"][0])
    fs = int(tr.fail_step)
    assert 0 < fs < n_steps and fs == int(res.table["fail_step"][0])
    steps = np.arange(n_steps // every + 1) * every
    assert np.all(np.isfinite(np.asarray(tr.p)[steps < fs]))
    assert np.all(np.isnan(np.asarray(tr.p)[steps >= fs])) and np.all(np.isnan(np.asarray(tr.L2)[steps >= fs]))


def test_a_failed_sample_state_runs_on_but_its_metrics_stop_at_the_failure():
    """The table pass does not hold a failed sample's state (kernel.block_fn): after the failure
    it runs on to inf / NaN, so its metrics must stop there. The overflowing sample's maxima are
    the maxima of simulate's states before its fail step, and its block mate (the paper's loop)
    is the row it is alone."""
    bad = paper_params().replace(K=(-900.0, -900.0, -900.0))  # outside RANGES: the kernel directly
    both = jax.tree.map(lambda a, b: np.stack([a, b]), bad.as_arrays(), paper_params().as_arrays())
    n_steps = 200
    kw = dict(t_final=n_steps * DT, dt=DT, blowup=float("inf"), progress=False, devices=1, block_size=8,
              metrics=["max_e1", "max_L2", "rms_e1"])
    res = mc.simulate_batch(both, **kw)
    alone = mc.simulate_batch(broadcast_batch(paper_params(), 1), **kw)
    assert int(res.table["status"][0]) == 2 and int(res.table["status"][1]) == 0
    fs = int(res.table["fail_step"][0])
    tr = kernel._simulate(bad.as_arrays(), make_setup(), dt=DT, n_steps=n_steps, save_every=1,
                          model="intermediary", law="scalar", compensated=False)
    e = np.linalg.norm(np.asarray(tr.e1, np.float64)[:fs], axis=1)
    row = res.row(0)
    assert np.isfinite(row["max_e1"]) and row["max_e1"] == pytest.approx(e.max(), rel=1e-5)
    assert row["max_L2"] == pytest.approx(float(np.max(np.asarray(tr.L2)[:fs])), rel=1e-5)
    assert np.isfinite(row["rms_e1"])
    for k in ("max_e1", "max_L2", "rms_e1"):
        assert res.table[k][1] == alone.table[k][0], k


@pytest.mark.parametrize("model,unrolls", [("intermediary", (2, 4)), ("full", (3,))])
def test_the_scan_unroll_changes_no_bit(model, unrolls):
    """RK4(unroll=k) is a speed setting: simulate and simulate_batch give the same bits at any k."""
    import quavjax as q

    b = _batch()
    base = kernel.simulate(_row(b, 2), q.ClosedLoop(model=model), q.RK4(dt=DT), t_final=T, save_every=5)
    res1 = mc.simulate_batch(b, q.ClosedLoop(model=model), q.RK4(dt=DT), t_final=T, progress=False, devices=1,
                             block_size=8)
    for k in unrolls:  # 3 does not divide the 50 steps: a remainder step too
        tr = kernel.simulate(_row(b, 2), q.ClosedLoop(model=model), q.RK4(dt=DT, unroll=k), t_final=T, save_every=5)
        for x, y in zip(jax.tree.leaves(base), jax.tree.leaves(tr)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        res = mc.simulate_batch(b, q.ClosedLoop(model=model), q.RK4(dt=DT, unroll=k), t_final=T, progress=False,
                                devices=1, block_size=8)
        for c in res1.metric_names + ["status", "fail_step"]:
            np.testing.assert_array_equal(res1.table[c], res.table[c], err_msg=c)


@pytest.mark.parametrize("dist", ["gusts", "noise"])
def test_the_scan_unroll_keeps_disturbed_loops_to_rounding(dist):
    """RK4(unroll=2) with gusts gives the same bits (each step's sinusoids are stored, as at
    unroll=1); with sensor noise XLA reassociates the fused sums (S's window, the squared norms)
    differently, so its bits may differ, nothing else: every step must still get its own
    disturbance frame (a frame off by a step moves e1 by far more than rounding)."""
    import quavjax as q

    n = 16
    b = _batch(n, seed=5)
    if dist == "gusts":
        b = b.replace(gust_std=jnp.full((n, 3), 1.5), gust_omega=jnp.full(n, 3.0),
                      dist_seed=jnp.arange(n, dtype=jnp.result_type(float)))
    else:
        b = b.replace(noise_p=jnp.full((n, 3), 0.02), noise_v=jnp.full((n, 3), 0.05), noise_period=jnp.full(n, 0.03),
                      dist_seed=jnp.arange(n, dtype=jnp.result_type(float)))
    kw = dict(t_final=T, progress=False, devices=1, block_size=8, metrics=["final_e1", "max_e1", "rms_e1"])
    one = mc.simulate_batch(b, solver=q.RK4(dt=DT), **kw).table
    two = mc.simulate_batch(b, solver=q.RK4(dt=DT, unroll=2), **kw).table
    undisturbed = mc.simulate_batch(b.replace(gust_std=jnp.zeros((n, 3)), noise_p=jnp.zeros((n, 3)),
                                              noise_v=jnp.zeros((n, 3))), solver=q.RK4(dt=DT), **kw).table
    np.testing.assert_array_equal(one["status"], two["status"])
    for c in ("final_e1", "max_e1", "rms_e1"):
        if dist == "gusts":
            np.testing.assert_array_equal(two[c], one[c], err_msg=c)
        else:
            np.testing.assert_allclose(two[c], one[c], rtol=1e-5, err_msg=c)
    # the disturbance is felt (so the comparison above tests it): far beyond that tolerance
    assert np.max(np.abs(one["final_e1"] / undisturbed["final_e1"] - 1)) > 1e-3


def test_objective_is_the_tables_columns():
    """The objective (one Metric of the kernel) and the table's metrics of the same names: the
    same loop, so they agree to the rounding of differently fused reductions."""
    b = _batch(8, seed=9)
    cfg = ob.SimConfig(t_final=T, dt=DT, checkpoint=False)
    m = ob.batch_metrics(b.as_arrays(), ob.make_context(), cfg)
    res = mc.simulate_batch(b, t_final=T, dt=DT, metrics=["ultimate_e1", "rms_e1", "max_e1", "max_thrust", "max_tilt"],
                            progress=False, devices=1, block_size=8)
    for name in ("ultimate_e1", "rms_e1", "max_e1", "max_thrust", "max_tilt"):
        np.testing.assert_allclose(np.asarray(getattr(m, name)), res.table[name], rtol=1e-5, err_msg=name)
    assert np.all(np.asarray(m.finite) == 1.0)


def test_objective_checkpoint_changes_nothing_but_memory():
    p = paper_params().as_arrays()
    ctx = ob.make_context(sup_eps=0.5, thrust_limit=8.0, tilt_limit=0.5)
    vals, grads = [], []
    for ck in (False, True):
        cfg = ob.SimConfig(t_final=T, dt=DT, checkpoint=ck)
        f = lambda q: ob.cost(ob.metrics(q, ctx, cfg), ob.make_weights())  # noqa: E731
        vals.append(float(f(p)))
        grads.append(jax.grad(f)(p))
    assert vals[0] == pytest.approx(vals[1], rel=1e-6)
    for a, c in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-4, atol=1e-7)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads[1]))
    assert float(jnp.abs(grads[1].kappa1)) > 0  # the gradient reaches the gains through the loop


def test_finiteness_check_is_per_element():
    """The health check flags a NaN or inf anywhere, and nothing else: large finite values whose
    sum overflows are finite (a check of the sum would call them non-finite)."""
    big = jnp.float32(3e38)
    y = {"a": jnp.array([big, big, 1.0], jnp.float32), "b": jnp.float32(2.0), "n": jnp.int32(7)}
    assert bool(kernel._all_finite(y))
    for bad in (jnp.nan, jnp.inf, -jnp.inf):
        assert not bool(kernel._all_finite({**y, "b": jnp.float32(bad)}))
        assert not bool(kernel._all_finite({**y, "a": y["a"].at[1].set(bad)}))
    # under vmap: one flag per sample
    batch = jnp.array([[1.0, 2.0], [jnp.nan, 0.0], [big, big]], jnp.float32)
    np.testing.assert_array_equal(jax.vmap(kernel._all_finite)(batch), [True, False, True])


def test_health_codes_from_one_reduction():
    """health's single reduction (the largest |element|, +inf for a NaN or inf) gives the three
    codes as a finiteness check and a blow-up check apart would, vmapped too: a NaN or inf is
    non-finite, large finite values are diverged (and ok without a threshold)."""
    from quavjax.mc.status import STATUS_DIVERGED, STATUS_NONFINITE, STATUS_OK

    def code(y, finite=True, blowup=1e6):
        return int(kernel.health(jnp.bool_(finite), y, blowup))

    y = {"a": jnp.array([1.0, -2.0, 3.0], jnp.float32), "b": jnp.float32(0.5)}
    assert code(y) == STATUS_OK
    assert code(y, finite=False) == STATUS_NONFINITE  # what the caller knows wins
    assert code({**y, "a": y["a"].at[2].set(-2e6)}) == STATUS_DIVERGED
    assert code({**y, "b": jnp.float32(3e38)}) == STATUS_DIVERGED
    for bad in (jnp.nan, jnp.inf, -jnp.inf):
        assert code({**y, "a": y["a"].at[0].set(bad)}) == STATUS_NONFINITE
        assert code({**y, "b": jnp.float32(bad)}, blowup=None) == STATUS_NONFINITE
    assert code({**y, "b": jnp.float32(3e38)}, blowup=None) == STATUS_OK
    # vmapped over a block wider than a vector register, a NaN beside a large value in every lane
    batch = jnp.tile(jnp.array([[0.0, 1.0], [jnp.nan, 5e6], [5e6, 0.0], [-7.0, 2.0]], jnp.float32), (64, 1))
    codes = jax.jit(jax.vmap(lambda r: kernel.health(jnp.bool_(True), r, 1e6)))(batch)
    np.testing.assert_array_equal(np.asarray(codes)[:4], [STATUS_OK, STATUS_NONFINITE, STATUS_DIVERGED, STATUS_OK])
    np.testing.assert_array_equal(np.asarray(codes).reshape(64, 4), np.tile(np.asarray(codes)[:4], (64, 1)))
