"""Sobol estimator against analytic answers, and the closed-loop sensitivity analysis."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from quavjax.analysis import objective as ob
from quavjax.analysis.sensitivity import run_sensitivity, sobol_indices
from quavjax.params import broadcast_batch, paper_params


def ishigami(z, a=7.0, b=0.1):
    x = -np.pi + 2 * np.pi * np.asarray(z)
    return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])


def test_ishigami_indices_within_bootstrap_intervals():
    # analytic (a = 7, b = 0.1): S1 = (0.3139, 0.4424, 0), ST = (0.5576, 0.4424, 0.2437)
    S1 = np.array([0.3139, 0.4424, 0.0])
    ST = np.array([0.5576, 0.4424, 0.2437])
    r = sobol_indices(ishigami, 3, 4096, seed=0, n_boot=300, conf=0.99)
    assert np.all((r.S1_lo <= S1) & (S1 <= r.S1_hi)), (r.S1_lo, r.S1, r.S1_hi)
    assert np.all((r.ST_lo <= ST) & (ST <= r.ST_hi)), (r.ST_lo, r.ST, r.ST_hi)
    assert np.all(r.S1_hi - r.S1_lo < 0.12) and np.all(r.ST_hi - r.ST_lo < 0.12)  # informative intervals
    assert r.n_runs == 4096 * 5 and r.n_dropped == 0


def test_additive_model_and_grouping():
    # f = sum a_i x_i with x uniform: S_i = ST_i = a_i^2 / sum a^2; a group {1, 2} adds up
    a = np.array([4.0, 2.0, 1.0, 0.0])
    f = lambda z: np.asarray(z) @ a + 10.0  # noqa: E731  (a large mean must not hurt the estimator)
    exact = a**2 / np.sum(a**2)
    r = sobol_indices(f, 4, 2048, seed=1, n_boot=200, conf=0.99)
    assert np.all((r.S1_lo <= exact + 1e-12) & (exact - 1e-12 <= r.S1_hi))
    np.testing.assert_allclose(r.ST, exact, atol=0.02)
    g = sobol_indices(f, 4, 2048, groups=[(0,), (1, 2), (3,)], names=["a", "bc", "d"], seed=1)
    assert g.names == ("a", "bc", "d")
    np.testing.assert_allclose(g.ST, [exact[0], exact[1] + exact[2], 0.0], atol=0.02)


def test_non_finite_rows_are_dropped_and_counted():
    def f(z):
        v = np.asarray(z)[:, 0].copy()
        v[:5] = np.nan
        return v

    r = sobol_indices(f, 2, 256, seed=0, n_boot=50)
    assert r.n_dropped >= 1 and r.n == 256 - r.n_dropped
    assert np.all(np.isfinite(r.S1)) and r.ST[0] > 0.9 and abs(r.ST[1]) < 1e-9


def test_closed_loop_sensitivity_and_local_gradient(tmp_path):
    r = run_sensitivity(metric="rms_e1", box={"K": (0.0, 1.0), "m": (0.4, 0.6), "v0": (0.0, 1.0)}, n=32, seed=0,
                        n_boot=50, t_final=2.0, dt=1e-2, chunk=64, local_fields=["kappa1", "kappa2", "m", "K", "wind"])
    s = r.sobol
    assert s.names == ("K", "m", "v0") and s.n_runs == 32 * 5 and s.n_dropped == 0
    assert np.all(np.isfinite(s.ST)) and np.all(s.ST >= 0)
    # local: d rms / d m by reverse mode against a central difference of the same objective
    loc = r.local
    i = loc.names.index("m")
    ctx, cfg = ob.make_context(), ob.SimConfig(t_final=2.0, dt=1e-2)
    h = 1e-2
    b = broadcast_batch(paper_params(), 2).replace(m=jnp.array([0.5 + h, 0.5 - h]))
    v = np.asarray(ob.batch_metrics(b, ctx, cfg).rms_e1, float)
    fd = (v[0] - v[1]) / (2 * h)
    assert loc.derivative[i] == pytest.approx(fd, rel=2e-2)
    assert loc.elasticity[i] == pytest.approx(fd * 0.5 / loc.value, rel=2e-2)
    assert np.isnan(loc.elasticity[loc.names.index("wind[0]")])  # nominal wind = 0: no elasticity
    from quavjax.report import sensitivity as rs

    sec = rs.section(r, tmp_path)
    assert len(sec.figures) == 2 and all((tmp_path / f.path).exists() for f in sec.figures)
    json.dumps(sec.data)
    with pytest.raises(ValueError, match="metric"):
        run_sensitivity(metric="bogus")
    with pytest.raises(ValueError, match="local_fields"):
        run_sensitivity(local_fields=["nope"])
