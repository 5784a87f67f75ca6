"""RK4 at dt = 1e-3 in float64 against the tight DOP853 solutions of golden.json."""

import jax
import numpy as np
import pytest

import quavjax as q


def _params(case):
    return q.paper_params().replace(**{k: np.asarray(v) for k, v in case["params"].items()})


@pytest.mark.parametrize("name", ["paper", "hover_nn_active", "paper_matrix_law", "hover_matrix_law"])
def test_golden_case(golden, name):
    case = next(c for c in golden["cases"] if c["name"] == name)
    with jax.enable_x64(True):
        tr = q.simulate(
            _params(case), t_final=max(case["t_eval"]), dt=1e-3, save_every=10,
            law=case["law"], model=case["model"], reference=case["reference"],
        )
        assert tr.p.dtype == np.float64
        for s in case["solution"]:
            i = int(round(s["t"] / 0.01))
            assert abs(float(tr.t[i]) - s["t"]) < 1e-12
            np.testing.assert_allclose(np.asarray(tr.p[i]), s["p"], rtol=0, atol=1e-6)
            np.testing.assert_allclose(np.asarray(tr.v[i]), s["v"], rtol=0, atol=1e-6)
            np.testing.assert_allclose(np.asarray(tr.e1[i]), s["e1"], rtol=0, atol=1e-6)
            np.testing.assert_allclose(np.asarray(tr.e2[i]), s["e2"], rtol=0, atol=1e-5)
            np.testing.assert_allclose(np.asarray(tr.U[i]), s["U"], rtol=1e-6, atol=1e-4)
            np.testing.assert_allclose(float(tr.S[i]), s["S"], rtol=1e-6, atol=1e-12)
            if "psi_hat" in s:
                np.testing.assert_allclose(float(tr.psi_hat[i]), s["psi_hat"], rtol=1e-6, atol=1e-9)
            if "W_fro" in s:
                np.testing.assert_allclose(float(tr.adapt_norm[i]), s["W_fro"], rtol=1e-6, atol=1e-9)


def test_golden_nn_is_active_where_claimed(golden):
    """The hover cases exercise the NN term (S well above 0), so the test above checks it."""
    case = next(c for c in golden["cases"] if c["name"] == "hover_nn_active")
    with jax.enable_x64(True):
        tr = q.simulate(_params(case), t_final=10.0, reference=case["reference"])
    assert float(np.max(np.asarray(tr.nn_term))) > 1e-2
    assert float(tr.psi_hat[-1]) > float(tr.psi_hat[0])  # psi_hat grew: the adaptation acted


def test_rk4_convergence_order(golden):
    """Error ratio per halving of dt is about 2^4 = 16 (classical RK4)."""
    case = next(c for c in golden["cases"] if c["name"] == "hover_nn_active")
    exact = np.asarray(next(s for s in case["solution"] if s["t"] == 1.0)["p"])
    with jax.enable_x64(True):
        errs = []
        for dt in (0.04, 0.02, 0.01):
            tr = q.simulate(_params(case), t_final=1.0, dt=dt, save_every=round(1.0 / dt), reference=case["reference"])
            errs.append(np.max(np.abs(np.asarray(tr.p[-1]) - exact)))
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    for r in ratios:
        assert 13.0 < r < 19.5, (errs, ratios)
