import json

import numpy as np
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


# --- the growth test (issue 13, item 1) ------------------------------------------------------

HOVER = {"kind": "hover", "point": [0, 0, 1]}
GKW = dict(reference=HOVER, t_final=30.0, dt=2e-2)  # one compiled kernel for both tests below
# draws of run_gain_conditions(2000, 0, K_range=(-3, 1), ...): 84 (a slow instability behind the
# gravity offset) and 1537 (PD-unstable in z, held bounded by the NN at gamma = 3)
D84 = dict(kappa1=1.273234755599229, kappa2=0.10319678270920167, m=0.5493299698835519,
           K=[-0.21828843932966002, 0.10007254708611946, 0.49212332254104707],
           p0=[0.5968729112015307, 0.22522451397535986, 0.14550539421258363],
           v0=[0.6146059953278702, 1.3463466271869116, 0.968251544169223])
D1537 = dict(kappa1=2.7482326993603183, kappa2=2.434910957319045, m=0.49684419169272387,
             K=[-0.3099969059915244, -0.08559761092361295, -1.3872959854756082],
             p0=[0.9100732778590988, 0.6132137589935471, -0.35442406493999773],
             v0=[1.3811600203023615, 0.29768334720236256, 0.376831112475829])


def _draws(*rows):
    return {k: [r[k] for r in rows] for k in ("kappa1", "kappa2", "K", "m", "p0", "v0")}


def _pd(k1, k2, K, m, p0=(0.3, 0.3, 0.3), v0=(0.5, 0.5, 0.5)):
    return dict(kappa1=k1, kappa2=k2, K=list(K), m=m, p0=list(p0), v0=list(v0))


def _max_re_lambda(d, beta):
    """Largest real part of the linear loop's eigenvalues: per axis [[0, 1], [-k1 k2, -(k2 + K/m)]], and -beta."""
    lam = [-beta]
    for Ki in d["K"]:
        A = np.array([[0.0, 1.0], [-d["kappa1"] * d["kappa2"], -(d["kappa2"] + Ki / d["m"])]])
        lam.append(np.linalg.eigvals(A).real.max())
    return max(lam)


def test_growth_rate_is_the_eigenvalue_on_the_linear_loop():
    from quavjax.params import paper_params

    rows = [D84,  # max Re lambda = 0.147: ||e1|| ~ 1e2 m at 30 s, below diverge_e1, hidden by the 74.7 m offset
            _pd(1.0, 0.5, (-0.252, 0.25, 0.25), 0.5),  # k2 + K/m = -0.004: max Re lambda = +0.002
            _pd(1.0, 0.5, (-0.248, 0.25, 0.25), 0.5),  # +0.004: max Re lambda = -0.002 (slowly stable)
            _pd(1.0, 2.0, (0.25, 0.25, 0.25), 0.5)]  # clearly stable: -1.25
    base = paper_params().replace(gamma=0.0)  # NN off: the loop is linear
    r = gains.run_gain_conditions(4, 0, base=base, draws=_draws(*rows), **GKW)
    t = r.table
    lam = np.array([_max_re_lambda(d, 2.0) for d in rows])
    assert lam == pytest.approx([0.1470877, 0.002, -0.002, -1.25], abs=1e-7)
    # the rate is the eigenvalue for any window (float32 rounding: measured <= 4e-6 1/s)
    assert np.abs(t["growth_rate"] - lam).max() < 2e-5
    for half in ("growth_rate_early", "growth_rate_late"):  # each half of the window too
        assert np.abs(t[half] - lam).max() < 2e-5
    assert np.all(t["growth_rate_norm"] >= t["growth_rate"] - 1e-6)  # the FTLE bounds it from above
    assert t["growth_window"] == pytest.approx([15.0] * 4)
    assert t["cls"][:2].tolist() == ["diverged", "diverged"] and "diverged" not in t["cls"][2:].tolist()
    assert t["rate_grows"][:2].all() and (t["ultimate_e1"][0] < r.config["diverge_e1"])  # caught by the rate only
    assert not t["growing"][2:].any()
    json.dumps(r.summary())


def test_growth_rate_does_not_call_a_held_bounded_run_diverged():
    from quavjax.params import paper_params

    stable = _pd(1.0, 2.0, (0.25, 0.25, 0.25), 0.5)
    r = gains.run_gain_conditions(4, 0, base=paper_params(), draws=_draws(D1537, D1537, stable, stable), **GKW)
    t = r.table
    assert not t["linear_stable"][0]  # PD-unstable in z: k2 + K_z/m = -0.357
    assert t["cls"][0] != "diverged" and t["growth_rate"][0] < -1e-2
    assert t["ultimate_e1"][0] == pytest.approx(0.9087, abs=0.02)  # the long-run value (dt = 5e-3)
    assert t["cls"][2] != "diverged"


def test_section_states_the_growth_rule(pair, tmp_path):
    from quavjax.report import gains as rep

    sec = rep.section(list(pair), tmp_path)
    assert "How 'diverged' is decided" in sec.text and "rate_tol" in sec.text and "Limits" in sec.text
    tabs = [tb for tb in sec.tables if "verdict's tests" in tb.caption]
    assert len(tabs) == 2
    unstable = pair[1].table
    rows = {row[0]: row[1] for row in tabs[1].rows}
    n_size = int(((unstable["status"] != 0) | (unstable["ultimate_e1"] > 1e3)).sum())
    assert rows["blow-up, non-finite or ultimate ||e1|| > diverge_e1"] == n_size
    assert np.all(unstable["growth_rate"][unstable["status"] == 0] > 0)  # K/m <= -5: fast instabilities
