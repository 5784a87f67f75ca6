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


# analytic (a = 7, b = 0.1): S1 = (0.3139, 0.4424, 0), ST = (0.5576, 0.4424, 0.2437)
_V1, _V2, _V13 = 0.5 * (1 + 0.1 * np.pi**4 / 5) ** 2, 49 / 8, 0.01 * np.pi**8 * (1 / 18 - 1 / 50)
ISH_S1 = np.array([_V1, _V2, 0.0]) / (_V1 + _V2 + _V13)
ISH_ST = np.array([_V1 + _V13, _V2, _V13]) / (_V1 + _V2 + _V13)

G_A = np.array([0.0, 1.0, 4.5, 9.0, 99.0, 99.0])


def gfun(z):
    return np.prod((np.abs(4 * np.asarray(z) - 2) + G_A) / (1 + G_A), axis=1)


_Vi = 1 / (3 * (1 + G_A) ** 2)
G_S1 = _Vi / (np.prod(1 + _Vi) - 1)
G_ST = np.array([_Vi[i] * np.prod(np.delete(1 + _Vi, i)) for i in range(6)]) / (np.prod(1 + _Vi) - 1)


def test_analytic_constants():
    np.testing.assert_allclose(ISH_S1, [0.3139, 0.4424, 0.0], atol=1e-4)
    np.testing.assert_allclose(ISH_ST, [0.5576, 0.4424, 0.2437], atol=1e-4)
    np.testing.assert_allclose(G_S1[:3], [0.7163, 0.1791, 0.0237], atol=1e-4)
    np.testing.assert_allclose(G_ST[:3], [0.7873, 0.2422, 0.0343], atol=1e-4)


@pytest.mark.parametrize("fun,d,S1,ST,replicates,tol", [
    # tolerances: 2.2-2.6x the largest per-index RMSE over 100 seeds at N = 4096 (0.0045 and 0.018
    # on Ishigami with 1 and 8 replicates, 0.0026 and 0.0061 on the G-function); seed 3 is typical
    (ishigami, 3, ISH_S1, ISH_ST, 1, 0.012), (ishigami, 3, ISH_S1, ISH_ST, 8, 0.04),
    (gfun, 6, G_S1, G_ST, 1, 0.006), (gfun, 6, G_S1, G_ST, 8, 0.015)])
def test_analytic_indices_at_fixed_seed(fun, d, S1, ST, replicates, tol):
    r = sobol_indices(fun, d, 4096, seed=3, replicates=replicates, n_boot=50)
    np.testing.assert_allclose(r.S1, S1, atol=tol)
    np.testing.assert_allclose(r.ST, ST, atol=tol)
    assert r.n_runs == 4096 * (d + 2) and r.n_dropped == 0 and r.replicates == replicates
    assert r.interval == ("replicates" if replicates > 1 else "bootstrap")
    assert np.all((r.S1_lo <= r.S1) & (r.S1 <= r.S1_hi)) and np.all((r.ST_lo <= r.ST) & (r.ST <= r.ST_hi))


@pytest.mark.parametrize("replicates", [1, 8])
def test_error_shrinks_from_n_to_4n(replicates):
    # RMSE over 30 seeds: the error falls at least at about Monte Carlo's n^-1/2 (0.5 from n to
    # 4n). Over 300 seeds the ratio is 0.51 with 8 replicates (each n/8 points: the rate of
    # Monte Carlo); over 6 seeds it scattered from 0.35 to 0.75, so the bound leaves room for
    # the 30-seed scatter, and a constant error (ratio 1) or a bias fails it
    def err(n):
        e = [np.concatenate([r.S1 - ISH_S1, r.ST - ISH_ST]) for r in
             (sobol_indices(ishigami, 3, n, seed=s, replicates=replicates, n_boot=10) for s in range(30))]
        return float(np.sqrt(np.mean(np.square(e))))

    e1, e4 = err(1024), err(4096)
    assert e4 < 0.65 * e1, (e1, e4)


def test_replicate_interval_coverage():
    # 80 independent designs of 1024 rows (8 replicates of 128) on Ishigami: each of the 6
    # nominal 95 % intervals holds the analytic index in about 95 % of them (measured 0.958 here;
    # the benchmark measures 500 designs). Fails for intervals that are too narrow (< 90 %) and
    # for ones as conservative as the row bootstrap on a Sobol net (1.000 on these 80 designs).
    hits = []
    for s in range(80):
        r = sobol_indices(ishigami, 3, 1024, seed=1000 + s, replicates=8, conf=0.95)
        hits.append(np.concatenate([(r.S1_lo <= ISH_S1) & (ISH_S1 <= r.S1_hi), (r.ST_lo <= ISH_ST) & (ISH_ST <= r.ST_hi)]))
    cov = float(np.mean(hits))
    assert 0.90 <= cov <= 0.99, cov


def test_same_seed_same_indices():
    a = sobol_indices(ishigami, 3, 512, seed=11)
    b = sobol_indices(ishigami, 3, 512, seed=11)
    c = sobol_indices(ishigami, 3, 512, seed=12)
    for f in ("S1", "S1_lo", "S1_hi", "ST", "ST_lo", "ST_hi"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.S1, c.S1)
    boot = [sobol_indices(ishigami, 3, 512, seed=11, replicates=1, n_boot=40) for _ in range(2)]
    np.testing.assert_array_equal(boot[0].S1_lo, boot[1].S1_lo)


def test_bad_arguments():
    with pytest.raises(ValueError, match="replicates"):
        sobol_indices(ishigami, 3, 64, replicates=0)
    with pytest.raises(ValueError, match="too few"):
        sobol_indices(ishigami, 3, 8, replicates=8)
    with pytest.raises(ValueError, match="interval"):
        sobol_indices(ishigami, 3, 64, interval="normal")
    with pytest.raises(ValueError, match="at least 2 replicates"):
        sobol_indices(ishigami, 3, 64, replicates=1, interval="replicates")


def test_ishigami_indices_within_intervals():
    r = sobol_indices(ishigami, 3, 4096, seed=0, n_boot=300, conf=0.99, replicates=1)
    assert np.all((r.S1_lo <= ISH_S1) & (ISH_S1 <= r.S1_hi)), (r.S1_lo, r.S1, r.S1_hi)
    assert np.all((r.ST_lo <= ISH_ST) & (ISH_ST <= r.ST_hi)), (r.ST_lo, r.ST, r.ST_hi)
    assert np.all(r.S1_hi - r.S1_lo < 0.12) and np.all(r.ST_hi - r.ST_lo < 0.12)  # informative intervals
    assert r.n_runs == 4096 * 5 and r.n_dropped == 0 and r.n_boot == 300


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
