"""Dopri5(group_by="stiffness"): the batch run in blocks of like stiffness (quavjax/mc/grouping.py).
The order is a permutation whose blocks are runs of the stiffness ranking dealt over the devices;
the stiffness estimate bounds the Jacobian's spectral radius from above; the table keeps the
batch's order, moves within the tolerance, takes fewer steps, and is bitwise independent of the
chunk size, the device count and a resume."""

from __future__ import annotations

import sys
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import quavjax as q
from quavjax import sim
from quavjax.mc import engine, grouping

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import workload  # noqa: E402

T, DT, RTOL = 4.0, 0.1, 1e-4


@pytest.mark.parametrize("n,chunk,block,devices", [(100, 32, 8, 2), (100, 96, 16, 3), (64, 64, 64, 1), (7, 8, 4, 2)])
def test_block_order_deals_runs_of_the_ranking_over_the_devices(n, chunk, block, devices):
    key = np.random.default_rng(n).permutation(n).astype(float)  # distinct keys
    key[3] = np.nan  # non-finite keys sort last
    order = grouping.block_order(key, chunk=chunk, block=block, n_devices=devices)
    assert sorted(order.tolist()) == list(range(n))
    rank = np.empty(n, int)
    rank[np.argsort(np.nan_to_num(key, nan=np.inf), kind="stable")] = np.arange(n)
    members = grouping.block_members(order, chunk=chunk, block=block)
    assert sum(len(m) for m in members) == n
    for m in members:  # every block: consecutive ranks
        r = np.sort(rank[m])
        assert np.array_equal(r, np.arange(r[0], r[0] + len(m)))
    # within a full chunk, device d's share holds the chunk's blocks d, d + D, ... in rank order
    for lo in range(0, n - chunk + 1, chunk):
        firsts = [int(rank[order[b:b + block]].min()) for b in range(lo, lo + chunk, block)]
        ranked = sorted(firsts)
        assert firsts == [ranked[i] for d in range(devices) for i in range(d, len(ranked), devices)]
    # the blocks' member sets depend on the block size only, not on chunk or devices
    other = grouping.block_order(key, chunk=block * 2, block=block, n_devices=1)
    assert ({frozenset(m.tolist()) for m in members}
            == {frozenset(m.tolist()) for m in grouping.block_members(other, chunk=block * 2, block=block)})


def test_stiffness_bounds_the_spectral_radius_and_follows_it():
    """||J^16||_F^(1/16) >= rho(J) (Gelfand), and close to it, against NumPy's eigenvalues of the
    same Jacobians (float64)."""
    with jax.enable_x64(True):
        pb = workload.params_batch(64, seed=1, dtype=jnp.float64)
        setup = sim.make_setup()
        host, _ = engine._host_batch(pb)
        est = grouping.stiffness(host, setup, model="intermediary", law="scalar", dtype=jnp.float64)

        def jac(p):
            flat, unravel = ravel_pytree(sim.initial_state(p, setup.basis, "scalar", model="intermediary", setup=setup))
            rate = lambda z: ravel_pytree(sim.signals_and_rate(0.0, unravel(z), p, setup, model="intermediary",  # noqa: E731
                                                               law="scalar")[1])[0]
            return jax.jacfwd(rate)(flat)

        rho = np.abs(np.linalg.eigvals(np.asarray(jax.vmap(jac)(pb)))).max(axis=1)
    assert np.all(est >= rho * (1 - 1e-9)) and np.all(est <= 1.5 * rho)
    assert np.corrcoef(est, rho)[0, 1] > 0.98
    # a non-finite sample: +inf, sorted last
    bad = dict(host, kappa1=np.where(np.arange(64) == 5, np.nan, host["kappa1"]))
    with jax.enable_x64(True):
        est_bad = grouping.stiffness(bad, setup, model="intermediary", law="scalar", dtype=jnp.float64)
    assert est_bad[5] == np.inf and np.isfinite(np.delete(est_bad, 5)).all()


def _run(pb, group_by, **runner):
    out = q.Output(metrics=["final_e1", "max_e1", "rms_e1"], save_traces=[3, 40, 90], worst_traces=1,
                   worst_by="max_e1")
    return q.simulate_batch(pb, solver=q.Dopri5(dt=DT, rtol=RTOL, group_by=group_by), t_final=T, output=out,
                            runner=q.Runner(progress=False, **{"block_size": 16, **runner}))


def test_grouped_run_keeps_the_order_takes_fewer_steps_and_moves_within_the_tolerance(tmp_path):
    pb = workload.params_batch(96, seed=2)
    given, grouped = _run(pb, None), _run(pb, "stiffness")
    tg, tk = given.table, grouped.table
    for f in ("kappa1", "kappa2", "psi0"):
        assert np.array_equal(tk[f], tg[f])  # the batch's order
    assert np.array_equal(tk["sample_index"], np.arange(96)) and (tk["status"] == 0).all()
    steps_g = (tg["n_accepted"] + tg["n_rejected"]).mean()
    steps_k = (tk["n_accepted"] + tk["n_rejected"]).mean()
    assert steps_k < 0.9 * steps_g, (steps_k, steps_g)
    assert not np.array_equal(tk["final_e1"], tg["final_e1"])  # other block mates, other steps
    np.testing.assert_allclose(tk["final_e1"], tg["final_e1"], atol=2e-3)
    np.testing.assert_allclose(tk["max_e1"], tg["max_e1"], rtol=1e-3)
    assert grouped.metadata["config"]["group_by"] == "stiffness" and given.metadata["config"]["group_by"] is None
    # traces: the requested samples, by their index in the batch, re-run bit for bit
    tr = grouped.traces
    assert list(tr["sample_index"][:3]) == [3, 40, 90] and tr["reproduces_table"].all()
    for j, s in enumerate(tr["sample_index"]):
        assert tr["status"][j] == tk["status"][s]
    np.testing.assert_array_equal(tr["e1_norm"][:, -1], tk["final_e1"][tr["sample_index"]])
    # bitwise: chunk size, device count, resume
    for kw in ({"chunk_size": 32}, {"devices": 1}):
        other = _run(pb, "stiffness", **kw).table
        for k in ("final_e1", "max_e1", "rms_e1", "n_accepted", "status"):
            assert np.array_equal(other[k], tk[k]), (kw, k)
    first = _run(pb, "stiffness", out_dir=str(tmp_path / "store"), chunk_size=32)
    again = _run(pb, "stiffness", out_dir=str(tmp_path / "store"), chunk_size=32)
    assert again.metadata["timing"]["chunks_computed"] == 0
    for k in ("final_e1", "max_e1", "n_accepted"):
        assert np.array_equal(first.table[k], tk[k]) and np.array_equal(again.table[k], tk[k])


def test_group_by_is_checked():
    with pytest.raises(ValueError, match="group_by must be None or 'stiffness'"):
        q.Dopri5(group_by="mass")


def test_accuracy_check_solves_each_sample_in_its_block_of_the_run():
    """A traced sample's positions in a grouped run are its home block's (grouping.home_blocks)
    dense-output positions; check_accuracy measures the run's error in those blocks."""
    from quavjax.mc import accuracy

    pb = workload.params_batch(96, seed=2)
    tr = _run(pb, "stiffness").traces
    host, _ = engine._host_batch(pb)
    idx = np.asarray(tr["sample_index"][:3])
    blocks, home = grouping.home_blocks(host, idx, sim.make_setup(), model="intermediary", law="scalar",
                                        dtype=jnp.float32, block=16)
    assert len(blocks) <= 3 and all(s in blocks[b] for s, b in zip(idx, home))
    for j, (s, b) in enumerate(zip(idx, home)):
        ps = accuracy._positions_adaptive(accuracy._take(host, blocks[b], jnp.float32), t_final=T, dt=DT,
                                          model="intermediary", law="scalar", reference=None, basis=None,
                                          rtol=RTOL, atol=RTOL, max_steps=100_000)[0]
        np.testing.assert_allclose(ps[int(np.flatnonzero(blocks[b] == s)[0])], tr["p"][j], rtol=0, atol=1e-5)
    acc = q.mc.check_accuracy(pb, solver=q.Dopri5(dt=DT, rtol=RTOL, group_by="stiffness"), t_final=T,
                              subsample=8, block_size=16)
    assert acc["n_compared"] == 8 and 0 < acc["max_pos_error"] < 1e-2, acc
    assert acc["steps"]["block_size"] == 16 and 1 <= acc["steps"]["blocks"] <= 8
