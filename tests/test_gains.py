import json

import pytest

from quavjax.analysis import gains

KW = dict(t_final=4.0, dt=2e-2, mass_range=(0.5, 0.5), p0_spread=0.5, v0_spread=0.5)


@pytest.fixture(scope="module")
def pair():
    # small gains, far below the theorem's region: with K >= 0 the PD law must stay stable;
    # with K/m <= -5 < -kappa2 it must diverge (trace of the error dynamics > 0)
    stable = gains.run_gain_conditions(8, 0, kappa1_range=(0.05, 0.4), kappa2_range=(0.05, 0.5),
                                       K_range=(0.0, 1.0), name="K>=0", **KW)
    unstable = gains.run_gain_conditions(8, 0, kappa1_range=(0.05, 0.4), kappa2_range=(0.05, 0.5),
                                         K_range=(-3.0, -2.5), name="K<0", **KW)
    return stable, unstable


def test_pd_law_stable_below_the_region_with_nonnegative_damping(pair):
    stable, _ = pair
    t = stable.table
    assert t["linear_stable"].all()
    assert not (t["cls"] == "diverged").any()
    assert not ((t["kappa1"] > 0.5) & (t["kappa2"] > 1)).any()  # all outside the theorem's region
    v = " ".join(stable.verdicts())
    assert "holds here" in v and "0/8 diverged" in v


def test_negative_damping_diverges_and_is_predicted(pair):
    _, unstable = pair
    t = unstable.table
    assert not t["linear_stable"].any()
    assert (t["cls"] == "diverged").all()
    r = unstable.rates()["outside the theorem region"]["diverged"]
    assert r["k"] == 8 and r["one_sided"] and r["lo"] == pytest.approx(0.05 ** (1 / 8))
    assert "0/8 runs" in " ".join(unstable.verdicts()) or "disagrees with the simulation in 0/8" in " ".join(unstable.verdicts())
    json.dumps(unstable.summary())


def test_linear_prediction_known_cases():
    assert gains.linear_prediction([1.0], [2.0], [[0.0, 0.0, 0.0]], [1.0]).tolist() == [True]
    assert gains.linear_prediction([1.0], [2.0], [[0.0, -2.5, 0.0]], [1.0]).tolist() == [False]
    assert gains.linear_prediction([1.0], [2.0], [[0.0, -0.9, 0.0]], [0.5]).tolist() == [True]


def test_validation():
    with pytest.raises(ValueError, match="kappa1_range"):
        gains.run_gain_conditions(4, 0, kappa1_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="ideal_attitude"):
        gains.run_gain_conditions(4, 0, thrust_to_weight=2.0)
    with pytest.raises(ValueError, match="n must"):
        gains.run_gain_conditions(0, 0)


def test_section_draws(pair, tmp_path):
    from quavjax.report import gains as rep

    sec = rep.section(list(pair), tmp_path)
    assert sec.key == "gain_conditions" and len(sec.figures) == 2
    for f in sec.figures:
        assert (tmp_path / f.path).stat().st_size > 1000
    assert sec.verdicts and json.dumps(sec.data)
