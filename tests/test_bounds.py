import numpy as np
import pytest

import jax
import jax.numpy as jnp

from quavjax.analysis import bounds
from quavjax.params import broadcast_batch, paper_params

T, DT = 6.0, 2e-2  # coarse step: the checks are pointwise at the integrator's states
KW = dict(t_final=T, dt=DT, n_traces=2, min_c_steps=50, save_every=5)


def _two_samples():
    p = broadcast_batch(paper_params(), 2)
    return p.replace(kappa1=jnp.array([18.0, 0.4]))  # sample 1: a = min{-0.2, 22, 2} < 0


@pytest.fixture(scope="module")
def runs():
    # one batch (the paper's case and an a <= 0 case), checked honestly and with a planted c
    return dict(
        normal=bounds.run_bound_check(_two_samples(), **KW),
        planted=bounds.run_bound_check(_two_samples(), c_override=1e-3, **KW),
    )


def test_paper_case_satisfies_the_bound(runs):
    res = runs["normal"]
    for ch in bounds.PSI_CHOICES:
        t = {k: v[0] for k, v in res.choice_table(ch).items()}  # sample 0 = the paper's case
        assert t["a"] == pytest.approx(2.0)  # min{35, 22, 2}
        assert t["bound_exists"] and t["finite"]
        assert t["L2_0"] == pytest.approx(3560.13, rel=1e-5)
        # c from the initial transient: sup ||f|| ~ 720 (the basis is ~0 there)
        assert 650 < t["sup_eps"] < 800
        assert t["c_over_a"] == pytest.approx(t["c"] / t["a"])
        assert t["c"] == pytest.approx(0.5 * 2 * t["psi_star"] ** 2 + 0.5 * t["sup_eps"] ** 2 + 1 / 3, rel=1e-6)
        assert 0 < t["max_L2_over_envelope"] < 1
        assert t["c_env_needed"] <= t["c"]
        assert t["max_r"] <= t["c"]
        assert t["max_local_margin"] < 0
        assert not t["any_violation"] and not t["local_ineq_violated"]
        assert t["ultimate_e1"] < t["e1_bound"]
        assert "held in 1/1 samples" in res.verdict(ch)
    assert res.counterexamples == []
    t = res.table
    # min_c never worse than the other two (exact c on the same points)
    c1 = t["c_pass1"][0]
    assert c1[2] <= min(c1[0], c1[1]) * (1 + 1e-6)
    # ridge stays tame (the unregularised fit explodes here)
    assert t["psi_star"][0, 1] < 1.0
    tr = res.traces[0]
    assert tr["L2"].shape == tr["envelope"].shape and np.all(tr["L2"][:, 1:] <= tr["envelope"][:, 1:] * (1 + 1e-4))
    s = res.summary()
    for key in ("a", "c", "c_over_a", "psi_star", "sup_eps", "L2_0", "L2_final", "max_L2_over_envelope"):
        assert key in s["choices"]["zero"]


def test_no_bound_when_a_nonpositive(runs):
    res = runs["normal"]
    t = res.choice_table("zero")
    assert list(t["bound_exists"]) == [True, False]
    assert np.isnan(t["c_over_a"][1]) and np.isnan(t["max_L2_over_envelope"][1])
    assert not t["any_violation"][1]
    v = res.verdict("zero")
    assert "1/2 samples have a <= 0" in v and "no bound" in v
    assert np.all(np.isnan(res.traces[1]["envelope"]))
    assert res.summary()["choices"]["zero"]["rates"]["n_no_bound"] == 1


def test_planted_violation_is_caught(runs):
    # a c far too small: the inequality and the envelope must both be reported violated.
    # (The envelope itself is slack early on: L2 falls faster than e^{-2t} L2(0) for the first
    # seconds, so it only fails once e^{-2t} L2(0) drops below the tail's L2 ~ 0.45, t > ~4.5 s.)
    res = runs["planted"]
    t = res.choice_table("zero")
    assert t["ineq_violated"][0] and t["envelope_violated"][0] and t["any_violation"][0]
    assert not t["any_violation"][1]  # a <= 0: nothing to violate
    assert t["n_ineq_viol_steps"][0] > 0
    assert len(res.counterexamples) == 3  # sample 0, each Psi choice
    ce = res.counterexamples[0]
    assert ce["sample"] == 0 and "inequality (3.26)" in ce["failed"] and "trace" in ce
    assert "held in 0/1" in res.verdict("zero")
    assert res.rates("zero")["any_violation"]["k"] == 1
    assert t["t_c_env_needed"][0] > 4.0 and t["max_L2_over_envelope"][0] > 1.0


def test_dL2dt_matches_the_closed_form():
    # the jvp rate inside the metric equals e1.(e2 - k1 e1) + e2.(f + U) + (psi - psi*) dpsi/dt
    from quavjax.sim import initial_state, make_setup, signals_and_rate

    p = paper_params()
    setup = make_setup()
    y = initial_state(p, setup.basis, "scalar")
    y = y._replace(v=y.v + jnp.array([1.0, -2.0, 0.5]), adapt=jnp.asarray(1.7))
    t = jnp.asarray(0.37)
    psi_star = jnp.asarray([0.0, 0.9])
    ex = bounds.BoundExtras(setup, jnp.asarray(2.0), psi_star, jnp.zeros((2, 16, 3)), jnp.ones(2),
                            jnp.full(6, -jnp.inf), jnp.full(6, jnp.inf))

    @jax.jit
    def both(t, y, ex):
        L2, r, *_ = bounds.BoundMetric()._eval(t, y, bounds.Ctx(p, ex, 1e-3, 10))
        sig, rate = signals_and_rate(t, y, p, setup, model="intermediary", law="scalar")
        f = bounds.f_target(sig.chi, p)
        closed = (sig.e1 @ (sig.e2 - p.kappa1 * sig.e1) + sig.e2 @ (f + sig.U)
                  + (y.adapt - psi_star) * rate.adapt)
        return L2, r, closed

    L2, r, closed = both(t, y, ex)
    np.testing.assert_allclose(np.asarray(r - 2.0 * L2), np.asarray(closed), rtol=1e-4)


def test_min_c_against_constrained_reference():
    scipy_opt = pytest.importorskip("scipy.optimize")
    rng = np.random.default_rng(1)
    n, P = 60, 3
    phi = rng.uniform(0, 1, (n, P))
    Psi_true = rng.normal(0, 2, (P, 3))
    F = phi @ Psi_true + rng.normal(0, 0.3, (n, 3))
    beta, gamma = 0.05, 3.0
    phi_j, F_j = jnp.asarray(phi), jnp.asarray(F)
    c0 = float(bounds.c_exact(jnp.zeros((P, 3)), phi_j, F_j, beta, gamma)[0])
    Psi, c = bounds.fit_min_c(phi_j, F_j, beta, gamma, jnp.zeros((P, 3)), steps=1500)
    c = float(c)
    assert c == pytest.approx(float(bounds.c_exact(Psi, phi_j, F_j, beta, gamma)[0]))

    # epigraph form: min beta/2 ||Psi||^4 + s/2 + 1/gamma  s.t.  s >= ||eps_j||^2
    def obj(z):
        return 0.5 * beta * np.sum(z[:-1] ** 2) ** 2 + 0.5 * z[-1] + 1 / gamma

    cons = {"type": "ineq", "fun": lambda z: z[-1] - np.sum((F - phi @ z[:-1].reshape(P, 3)) ** 2, 1)}
    z0 = np.concatenate([np.asarray(Psi).ravel(), [2 * c]])
    ref = scipy_opt.minimize(obj, z0, constraints=[cons], method="SLSQP", options=dict(maxiter=500, ftol=1e-12))
    assert c < 0.5 * c0  # a real improvement over Psi = 0
    assert c <= ref.fun * 1.05  # within 5 % of the constrained optimum


def test_box_omega_and_validation():
    res = bounds.run_bound_check(_two_samples(), omega=dict(low=-2.0, high=2.0, n_points=256), **KW)
    t = res.table
    # the paper's run starts far outside [-2, 2]^6 (d alpha/dt(0) = [81, -14, 9])
    assert (t["outside_fraction"] > 0).all()
    # finite, sane constants for every choice (a device miscompile once gave 1e87 for Psi = 0)
    assert np.all(np.isfinite(t["c"])) and np.all(t["c"] < 1e6)
    assert np.all(t["c_pass1"][:, 2] <= t["c_pass1"][:, 0] * (1 + 1e-6))
    assert res.config["c_pass1_device_vs_host_rel"] < 1e-3
    assert res.config["omega"]["n_points"] == 256
    with pytest.raises(ValueError, match="law"):
        bounds.run_bound_check(law="matrix", t_final=0.1, dt=DT)
    with pytest.raises(ValueError, match="psi_choices"):
        bounds.run_bound_check(psi_choices=("best",), t_final=0.1, dt=DT)
    with pytest.raises(ValueError, match="omega"):
        bounds.run_bound_check(omega=dict(low=1.0, high=0.0), t_final=0.1, dt=DT, save_every=5)
    with pytest.raises(ValueError, match="omega"):
        bounds.run_bound_check(omega="everywhere", t_final=0.1, dt=DT, save_every=5)


def test_section_draws(runs, tmp_path):
    import json

    from quavjax.report import bounds as rep

    sec = rep.section(runs["planted"], tmp_path)
    assert sec.key == "bound_check" and len(sec.figures) == 2
    for f in sec.figures:
        assert (tmp_path / f.path).stat().st_size > 1000
    assert any("counterexample" in v for v in sec.verdicts)
    assert len(sec.tables) == 2
    json.dumps(sec.data)
