"""Worst-case search and the shared differentiable objective (quavjax.analysis.worstcase/objective)."""

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from quavjax.analysis import objective as ob
from quavjax.analysis.worstcase import run_worst_case
from quavjax.params import broadcast_batch, paper_params
from quavjax.kernel import simulate

T, DT = 2.0, 1e-2


BOX = {"K": (0.0, 1.0)}
KW = dict(n_starts=4, n_iters=12, t_final=T, dt=DT, mc_chunk=64, measure_cost=False)  # shared compiles


def _values(z, metric):
    bx = ob.make_box(BOX)
    return ob.evaluate_unit(np.asarray(z, float), bx, paper_params(), ob.make_context(), ob.make_weights(),
                            ob.SimConfig(t_final=T, dt=DT), metric, chunk=64)


def test_objective_matches_simulate():
    p = paper_params()
    tr = simulate(p, t_final=T, dt=DT, save_every=1)
    e = np.linalg.norm(np.asarray(tr.e1), axis=1)
    k_ult = int(np.ceil(0.75 * round(T / DT)))
    z = [[0.25, 0.25, 0.25]]  # the paper's K = 0.25 in the box [0, 1]^3
    assert _values(z, "ultimate_e1")[0] == pytest.approx(e[k_ult:].max(), rel=1e-5)
    assert _values(z, "rms_e1")[0] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-5)
    assert _values(z, "max_thrust")[0] == pytest.approx(np.asarray(tr.thrust).max(), rel=1e-5)


def test_a_diverging_sample_is_flagged_without_poisoning_the_batch():
    b = broadcast_batch(paper_params(), 2)
    b = b.replace(K=jnp.array([[0.25] * 3, [-400.0] * 3]))  # strongly negative damping blows up
    m = ob.batch_metrics(b, ob.make_context(), ob.SimConfig(t_final=T, dt=DT))
    assert np.asarray(m.finite).tolist() == [1.0, 0.0]
    assert np.isfinite(float(m.ultimate_e1[0])) and np.isnan(float(m.ultimate_e1[1]))


def test_box_validation_names_the_entry():
    bx = ob.make_box({"K": (0.0, 1.0), "m": {"kind": "uniform", "low": 0.4, "high": 0.6}, "wind[2]": (-1, 1)})
    assert bx.names == ("K[0]", "K[1]", "K[2]", "m", "wind[2]")
    assert [g for g, _ in bx.groups()] == ["K", "m", "wind"]
    for spec, word in [({"Q": (0, 1)}, "no field"), ({"m": (0.6, 0.4)}, "empty range"), ({"m": (0.0, 1.0)}, "> 0"),
                       ({"m[1]": (0.1, 1.0)}, "scalar field"), ({"K": ([0, 0], [1, 1])}, "length-3"),
                       ({"K": (0, np.inf)}, "finite")]:
        with pytest.raises(ValueError, match=word):
            ob.make_box(spec)
    with pytest.raises(ValueError, match="metric"):
        run_worst_case(metric="nope")
    with pytest.raises(ValueError, match="n_starts"):
        run_worst_case(n_starts=0)


def test_gradient_search_finds_the_worst_K_corner_and_beats_mc_at_equal_budget():
    # ultimate ||e1|| is monotone in each damping axis over [0, 1]: its maximum is a box corner.
    corners = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    vals = _values(corners, "ultimate_e1")
    best = corners[int(np.argmax(vals))]
    r = run_worst_case(metric="ultimate_e1", box=BOX, lr=0.1, seed=3, **KW)
    assert r.method_used == "gradient"
    np.testing.assert_allclose(r.worst_x, best, atol=1e-3)
    assert all(r.at_bound[f"K[{i}]"] == ("high" if best[i] else "low") for i in range(3))
    assert r.worst_value == pytest.approx(vals.max(), rel=1e-4)
    mc = r.searches["mc"]
    assert mc.n_runs == r.budget_runs == 4 * (12 * 16 + 1)  # default: a forward+backward = 16 runs
    assert r.worst_value >= mc.worst_value  # MC cannot exceed the global maximum
    assert r.worst_value > r.nominal_value
    # the best-so-far curves are monotone and end at the reported values
    for rec in r.searches.values():
        assert np.all(np.diff(rec.best[np.isfinite(rec.best)]) >= 0)
        assert rec.best[-1] == pytest.approx(rec.worst_value)
    assert r.trace["e1norm"][-1] > 0 and r.trace["t"][-1] == pytest.approx(T)


def test_zero_gradients_fall_back_to_cross_entropy(tmp_path):
    # over a 2 s horizon max L2/envelope is attained at t = 0 (ratio exactly 1 for every K):
    # the gradient is identically zero, a saturated case the search must detect.
    r = run_worst_case(metric="max_L2_over_envelope", box=BOX, seed=0, cem_pop=16, **KW)
    d = r.gradient_diagnostics
    assert d["zero_gradient"] == d["pairs"] == 4 * 12
    assert r.method_used == "cem" and "cross-entropy" in r.reason
    assert r.searches["cem"].n_runs <= r.budget_runs
    assert r.worst_value == pytest.approx(1.0, abs=1e-5)
    from quavjax.report import worstcase as rw

    sec = rw.section(r, tmp_path)
    assert sec.key == "worst_case" and all((tmp_path / f.path).exists() for f in sec.figures)
    assert any("cem" in v for v in sec.verdicts)
    import json

    json.dumps(sec.data)
