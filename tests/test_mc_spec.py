"""Uncertainty spec validation and the sampling designs (NumPy only, no compilation)."""

import math

import numpy as np
import pytest

from quavjax.mc import Dist, FieldSpec, UncertaintySpec, sample
from quavjax.mc.sampling import grid_size, lhs_points, ndtri, sobol_points, transform
from quavjax.params import paper_params

SPEC = {
    "design": "random",
    "fields": {
        "kappa1": {"kind": "uniform", "low": 1, "high": 30},
        "kappa2": {"kind": "loguniform", "low": 2, "high": 20},
        "K": {"kind": "uniform", "low": 0, "high": 1},
        "m": {"kind": "truncnormal", "mean": 0.5, "std": 0.1, "low": 0.3, "high": 0.6},
        "gamma": {"kind": "choice", "values": [1, 3, 5]},
        "beta": {"kind": "normal", "mean": 2.0, "std": 0.1},
        "wind": {"dist": {"kind": "uniform", "low": -1, "high": 1}, "shared": True},
        "v0": [{"kind": "normal", "mean": 0, "std": 0.2}, 0.5, {"kind": "fixed", "value": -0.5}],
        "psi0": 0.1,
    },
}


def test_spec_from_dict_shorthands_and_roundtrip():
    s = UncertaintySpec.from_dict(SPEC)
    assert s.fields["K"] == FieldSpec(dist=Dist("uniform", low=0.0, high=1.0))
    assert s.fields["wind"].shared and s.fields["v0"].axes[1] == Dist("fixed", value=0.5)
    assert s.fields["psi0"].dist == Dist("fixed", value=0.1)
    # dimensions: kappa1, kappa2, K x3, m, gamma, beta, wind (shared: 1), v0 x-axis only
    dims = [(f, a) for f, a, _ in s.dimensions()]
    assert len(dims) == 10 and ("wind", None) in dims and ("v0", 0) in dims and ("v0", 1) not in dims
    assert UncertaintySpec.from_dict(s.to_dict()) == s


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"K": {"kind": "uniform", "low": 1.0, "high": 0.5}}, "uncertainty.fields.K.low must be <= high, got 1.0 > 0.5"),
        ({"Kx": {"kind": "uniform", "low": 0, "high": 1}}, "unknown parameter 'Kx'; allowed: ['kappa1'"),
        ({"kappa1": {"kind": "gauss", "mean": 1}}, "uncertainty.fields.kappa1.kind must be one of"),
        ({"kappa1": {"kind": "normal", "mean": 1}}, "uncertainty.fields.kappa1: kind 'normal' needs 'std'"),
        ({"kappa1": {"kind": "normal", "mean": 1, "std": -1}}, "uncertainty.fields.kappa1.std must be > 0, got -1.0"),
        ({"kappa2": {"kind": "loguniform", "low": 0, "high": 1}}, "uncertainty.fields.kappa2.low must be > 0"),
        ({"kappa1": {"kind": "uniform", "lo": 0, "high": 1}}, "unknown key(s) ['lo']"),
        ({"kappa1": {"kind": "uniform", "low": 0, "high": 1, "mean": 3}}, "takes ['low', 'high'], not ['mean']"),
        ({"K": [{"kind": "fixed", "value": 0}] * 2}, "uncertainty.fields.K.axes must list 3 distributions"),
        ({"kappa1": [1, 2, 3]}, "uncertainty.fields.kappa1 is a scalar parameter"),
        ({"m": {"kind": "normal", "mean": 0.5, "std": 0.1}}, "uncertainty.fields.m: m must be > 0"),
        ({"gamma": {"kind": "choice", "values": []}}, "uncertainty.fields.gamma.values must be a non-empty list"),
        ({"K": {"kind": "truncnormal", "mean": 0, "std": 1, "low": 1, "high": 1}}, "uncertainty.fields.K.low must be < high"),
    ],
)
def test_spec_validation_messages(fields, message):
    with pytest.raises(ValueError) as e:
        UncertaintySpec.from_dict({"fields": fields})
    assert message in str(e.value)


def test_spec_top_level_validation():
    with pytest.raises(ValueError, match=r"uncertainty.design must be one of \['random', 'lhs', 'sobol', 'grid'\]"):
        UncertaintySpec.from_dict({"design": "halton"})
    with pytest.raises(ValueError, match="unknown key"):
        UncertaintySpec.from_dict({"kappa1": {"kind": "uniform", "low": 0, "high": 1}})
    with pytest.raises(ValueError, match="p0_mode must be one of"):
        UncertaintySpec.from_dict({"p0_mode": "offset"})


def test_sample_reproducible_ranges_and_prefix():
    a = sample(SPEC, 2000, seed=7)
    b = sample(SPEC, 2000, seed=7)
    c = sample(SPEC, 2000, seed=8)
    for f in ("kappa1", "K", "m", "wind", "v0"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.kappa1, c.kappa1)
    # random design: the first rows do not depend on n
    np.testing.assert_array_equal(sample(SPEC, 100, seed=7).kappa1, a.kappa1[:100])
    assert a.kappa1.shape == (2000,) and a.K.shape == (2000, 3) and a.g.shape == (2000,)
    assert 1 <= a.kappa1.min() and a.kappa1.max() <= 30
    assert 2 <= a.kappa2.min() and a.kappa2.max() <= 20
    assert np.all((a.m >= 0.3) & (a.m <= 0.6))
    assert set(np.unique(a.gamma)) == {1.0, 3.0, 5.0}
    assert np.all(a.wind[:, 0] == a.wind[:, 1]) and np.all(a.wind[:, 1] == a.wind[:, 2])
    assert np.all(a.v0[:, 1] == 0.5) and np.all(a.v0[:, 2] == -0.5) and a.v0[:, 0].std() > 0.1
    assert np.all(a.psi0 == 0.1)
    np.testing.assert_array_equal(a.g, 9.81)  # untouched fields keep the base values
    # K per axis independent: correlation near 0
    assert abs(np.corrcoef(a.K[:, 0], a.K[:, 1])[0, 1]) < 0.1
    # log-uniform: log is uniform on [log 2, log 20]; its mean is the midpoint
    assert abs(np.mean(np.log(a.kappa2)) - 0.5 * (math.log(2) + math.log(20))) < 0.05


def test_distribution_moments_against_scipy():
    stats = pytest.importorskip("scipy.stats")
    u = (np.arange(200000) + 0.5) / 200000
    d = Dist("truncnormal", low=0.3, high=0.6, mean=0.5, std=0.1).validate("x")
    x = transform(d, u)
    ref = stats.truncnorm((0.3 - 0.5) / 0.1, (0.6 - 0.5) / 0.1, loc=0.5, scale=0.1)
    assert abs(x.mean() - ref.mean()) < 1e-5 and abs(x.std() - ref.std()) < 1e-5
    # upper-tail truncation (mirrored internally)
    d = Dist("truncnormal", low=3.0, high=5.0, mean=0.0, std=1.0).validate("x")
    x = transform(d, u)
    ref = stats.truncnorm(3.0, 5.0)
    assert abs(x.mean() - ref.mean()) < 1e-5 and x.min() >= 3.0 and x.max() <= 5.0
    p = np.concatenate([np.linspace(1e-10, 1 - 1e-10, 10001), [1e-300]])
    np.testing.assert_allclose(ndtri(p), stats.norm.ppf(p), rtol=2e-9, atol=2e-9)


def test_sobol_matches_scipy_unscrambled_and_scrambled_nets():
    qmc = pytest.importorskip("scipy.stats.qmc")
    for d in (1, 6, 25):
        np.testing.assert_array_equal(sobol_points(512, d, None, scramble=False),
                                      qmc.Sobol(d, scramble=False).random(512))
    x = sobol_points(1024, 12, seed=3)
    assert np.array_equal(x, sobol_points(1024, 12, seed=3)) and not np.array_equal(x, sobol_points(1024, 12, seed=4))
    # point i depends on i only: a later start continues the sequence
    np.testing.assert_array_equal(sobol_points(24, 12, seed=3, start=1000), x[1000:])
    # scrambling keeps the net: for n = 2^10 each 1-D projection has one point per 1/n cell,
    # and dims (0, 1) have exactly one point per 32 x 32 cell
    for j in range(12):
        assert np.array_equal(np.sort(np.floor(x[:, j] * 1024)), np.arange(1024))
    cells = np.floor(x[:, :2] * 32).astype(int)
    assert np.all(np.bincount(cells[:, 0] * 32 + cells[:, 1], minlength=1024) == 1)
    # discrepancy on par with SciPy's scrambled Sobol, far below i.i.d. points
    ours = qmc.discrepancy(x[:, :5])
    theirs = np.mean([qmc.discrepancy(qmc.Sobol(5, seed=s).random(1024)) for s in range(3)])
    iid = qmc.discrepancy(np.random.default_rng(0).random((1024, 5)))
    assert ours < 3 * theirs and ours < iid / 10


def test_lhs_is_stratified():
    x = lhs_points(500, 4, seed=1)
    for j in range(4):
        assert np.array_equal(np.sort(np.floor(x[:, j] * 500)), np.arange(500))
    s = sample({"design": "lhs", "fields": {"kappa1": {"kind": "uniform", "low": 1, "high": 30}}}, 300, seed=2)
    assert np.array_equal(np.sort(np.floor((s.kappa1 - 1) / 29 * 300)), np.arange(300))


def test_grid_design_and_relative_ics():
    spec = {"design": "grid", "grid_points": 3,
            "fields": {"kappa1": {"kind": "uniform", "low": 1, "high": 3},
                       "gamma": {"kind": "choice", "values": [1, 2]},
                       "K": {"axes": [{"kind": "uniform", "low": 0, "high": 1, "points": 2}, 0.0, 0.0]}}}
    assert grid_size(spec) == 12
    g = sample(spec, None, seed=0)
    rows = set(zip(g.kappa1.tolist(), g.gamma.tolist(), g.K[:, 0].tolist()))
    assert len(rows) == 12 and rows == {(a, b, c) for a in (1.0, 2.0, 3.0) for b in (1.0, 2.0) for c in (0.0, 1.0)}
    with pytest.raises(ValueError, match="n must equal the grid's size 12"):
        sample(spec, 10, seed=0)
    rel = {"p0_mode": "relative", "v0_mode": "relative", "psi0_mode": "relative",
           "fields": {"p0": {"kind": "uniform", "low": -0.1, "high": 0.1}, "v0": 0.0,
                      "psi0": {"kind": "uniform", "low": 0, "high": 0.2}}}
    r = sample(rel, 500, seed=0)
    # the paper's helix: p_r(0) = [0, 5, 0], dp_r(0) = [5, 0, 1]
    assert np.all(np.abs(r.p0 - np.array([0.0, 5.0, 0.0])) <= 0.1)
    np.testing.assert_allclose(r.v0, np.broadcast_to([5.0, 0.0, 1.0], (500, 3)))
    assert np.all((r.psi0 >= 0.6) & (r.psi0 <= 0.8))
    r2 = sample(rel, 5, seed=0, reference={"kind": "hover", "point": [1.0, 2.0, 3.0]})
    assert np.all(np.abs(r2.p0 - np.array([1.0, 2.0, 3.0])) <= 0.1)
    base = paper_params().replace(kappa1=7.0)
    assert np.all(sample(rel, 3, seed=0, base=base).kappa1 == 7.0)
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        sample(rel, 3, seed=-1)
