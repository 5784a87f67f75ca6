"""The paper section's prose on cases off the paper's: every number a sentence states is read
back from the text and compared with the value recomputed here from the run's trajectories;
statements that hold only on the paper's case appear only when they were measured to hold.

Small runs (t_f = 2 s, dt = 0.01 s), built in-process: three cases off the paper's (other
gains; a hover reference with the matrix law on the ideal-attitude plant, the issue's case;
a step reference with the matrix law and a wide basis on which the NN term acts), then the
issue's case through the app with a small Monte Carlo (summary of verdicts at the top, the
warning for a set parameter the Monte Carlo draws, strict summary.json)."""

from __future__ import annotations

import json
import math
import re

import jax
import numpy as np
import pytest

from quavjax.analysis import paper as ap
from quavjax.basis import paper_basis
from quavjax.params import paper_params
from quavjax.reference import make_reference
from quavjax.report import paper as rp

T_FINAL, DT = 2.0, 0.01
NUM = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?|NaN|inf|-inf|n/a)"

CASES = {
    "gains": dict(params=dict(kappa1=5.0, kappa2=3.0, gamma=10.0, beta=0.5, psi0=2.0, K=[0.0, 0.5, 1.0]),
                  model="intermediary", law="scalar", reference=None, width=1.0),
    "issue": dict(params=dict(kappa1=5.0, K=[0.0, 0.5, 1.0]), model="ideal_attitude", law="matrix",
                  reference={"kind": "hover"}, width=1.0),
    "step_wide_basis": dict(params=dict(kappa2=6.0, m=0.8), model="intermediary", law="matrix",
                            reference={"kind": "step"}, width=4.0),
}


def _run(case):
    c = CASES[case]
    p = paper_params().replace(**c["params"]).as_arrays()
    return ap.run_paper(p, t_final=T_FINAL, dt=DT, save_every=1, compensated=False, model=c["model"], law=c["law"],
                        reference=c["reference"], basis=paper_basis(width=c["width"]))


@pytest.fixture(scope="module", params=list(CASES))
def case(request, tmp_path_factory):
    r = _run(request.param)
    out = tmp_path_factory.mktemp(f"paper_{request.param}")
    sec = rp.section(r, str(out))
    return request.param, r, sec


def _f(s: str) -> float:
    return math.nan if s in ("n/a", "NaN") else float(s)


def _close(text_value: str, true: float, digits: int = 4, what: str = ""):
    """The printed value (digits significant) is the true one, to its printed precision
    (float32 runs against float64 recomputation: one unit of the last digit)."""
    v = _f(text_value)
    if true is None or (isinstance(true, float) and math.isnan(true)):
        assert math.isnan(v), (what, text_value, true)
        return
    true = float(true)
    if true == 0:
        assert abs(v) <= 1e-12, (what, text_value, true)
        return
    ulp = 10.0 ** (math.floor(math.log10(abs(true))) - digits + 1)
    assert abs(v - true) <= 1.01 * ulp + 1e-6 * abs(true), (what, text_value, true)


def _grab(pattern: str, text: str):
    m = re.search(pattern, text)
    assert m, f"not found: {pattern!r} in\n{text}"
    return m.groups()


def _vec(s: str):
    return [x.strip() for x in s.strip("[]()").split(",")]


def _verdict(sec, start):
    hits = [v for v in sec.verdicts if v.startswith(start)]
    assert len(hits) == 1, (start, sec.verdicts)
    return hits[0]


def _tail(n):
    return slice(int(0.75 * (n - 1)), n)


def test_intro_states_this_runs_case(case):
    name, r, sec = case
    c, p = CASES[name], r.params
    text = sec.text
    for sym, field in (("κ1", "kappa1"), ("κ2", "kappa2"), ("γ", "gamma"), ("β", "beta"), ("ψ̂\\(0\\)", "psi0"),
                       ("m", "m")):
        (v,) = _grab(sym + " = " + NUM, text)
        _close(v, float(getattr(p, field)), what=field)
    (k,) = _grab(r"K = diag(\[[^\]]*\])", text)
    for a, b in zip(_vec(k), np.asarray(p.K)):
        _close(a, float(b), what="K")
    (nb, w) = _grab(r"(\d+) RBF centres of width " + NUM, text)
    assert int(nb) == 16
    _close(w, c["width"], what="width")
    (dt, tf) = _grab(r"dt = " + NUM + r" s, t_f = " + NUM + " s", text)
    _close(dt, DT)
    _close(tf, T_FINAL)
    kind = (c["reference"] or {"kind": "helix"})["kind"]
    assert text.startswith(f"The case of this run: the {kind} reference")
    assert f"the {rp.MODEL_WORDS[c['model']]}" in text
    assert "not** the paper's Section 4 case" in text  # every case here is off the paper's
    assert f"The configured law is the {c['law']} law" in text
    if kind != "helix":  # nothing about the helix unless the run used it
        assert "helix reference p_r" not in text.split("it differs in")[0]
        assert "υr(0)" not in text
        assert "helix" not in " ".join(sec.verdicts) and all("helix" not in f.caption for f in sec.figures)
    if float(p.kappa1) != 18:
        assert "κ1 = 18" not in text
    assert r.facts["is_paper_case"] is False
    # every difference is named, with the paper's value beside it
    for d in r.facts["differences_from_paper_case"]:
        if d["what"] in CASES[name]["params"]:
            sym = rp.GREEK.get(d["what"], d["what"])
            assert f"{sym} = " in text.split("it differs in")[1], d


def test_tracking_verdict_numbers(case):
    name, r, sec = case
    tr = r.primary
    e1n = np.linalg.norm(np.asarray(tr.e1, np.float64), axis=1)
    v = _verdict(sec, "Tracking")
    assert f"({r.law} law, {r.model} model)" in v
    tf, tail, whole, peak = _grab(r"last 25 % of the " + NUM + r" s run is " + NUM + r" m \(whole run " + NUM
                                  + r" m, peak " + NUM + r" m\)", v)
    _close(tf, T_FINAL)
    _close(tail, np.sqrt(np.mean(e1n[_tail(len(e1n))] ** 2)), what="rms tail")
    _close(whole, np.sqrt(np.mean(e1n**2)), what="rms")
    _close(peak, e1n.max(), what="peak")
    # the PD-law offset: recomputed here from the reference's derivatives at t_f
    ref = make_reference(CASES[name]["reference"])
    p = r.params
    t = np.asarray(tr.t)
    _, dpr, ddpr = (np.asarray(a, np.float64) for a in jax.vmap(ref)(np.asarray(t[_tail(len(t))], np.float32)))
    steady = [i for i in range(3) if np.ptp(dpr[:, i]) < 1e-6 * max(1, abs(dpr[:, i]).max() + abs(ddpr[:, i]).max())
              and np.ptp(ddpr[:, i]) < 1e-6 * max(1, abs(dpr[:, i]).max() + abs(ddpr[:, i]).max())]
    pred = ((np.asarray(p.wind, np.float64) - float(p.g) * np.eye(3)[2] - np.asarray(p.K, np.float64) * dpr[-1]
             / float(p.m) - ddpr[-1]) / (float(p.kappa1) * float(p.kappa2)))
    meas = np.asarray(tr.e1, np.float64)[_tail(len(t))].mean(0)
    if not steady:
        assert "not steady over the last 25 % on any axis" in v
        return
    axes, m_s, p_s = _grab(r"steady over the last 25 % \(([xyz, ]+)\) the mean error is \(([^)]*)\) m against "
                           r"\(([^)]*)\) m predicted", v)
    assert [("xyz".index(a.strip())) for a in axes.split(",")] == steady
    for i, a, b in zip(steady, _vec(m_s), _vec(p_s)):
        _close(a, meas[i], what=f"measured offset {i}")
        _close(b, pred[i], what=f"predicted offset {i}")
    agree = all(abs(meas[i] - pred[i]) <= 0.05 * abs(pred[i]) + 1e-4 for i in steady)
    assert ("they agree" in v) == agree and ("they differ" in v) == (not agree)


def test_nn_activity_is_measured(case):
    name, r, sec = case
    s_tr, m_tr, p = r.scalar, r.matrix, r.params
    k2 = float(p.kappa2)
    v = _verdict(sec, "NN term")
    ps, pm, ds, dm, dev, rel = _grab(
        r"its peak is " + NUM + r"·κ2 with the scalar law .* and " + NUM + r"·κ2 with the matrix law .*; χ comes within "
        + NUM + r" \(scalar\) and " + NUM + r" \(matrix\) of a centre; ψ̂ departs from pure decay .* by at most "
        + NUM + r" \(" + NUM + r" % of ψ̂\(0\)\)", v)
    nn_s, nn_m = float(np.max(s_tr.nn_term)) / k2, float(np.max(m_tr.nn_term)) / k2
    _close(ps, nn_s, 3, "scalar peak")
    _close(pm, nn_m, 3, "matrix peak")

    def min_dist(chi):  # brute force, float64
        c = np.asarray(r.basis.centres, np.float64)
        chi = np.asarray(chi, np.float64)
        return np.sqrt(((chi[:, None, :] - c[None]) ** 2).sum(-1)).min()

    _close(ds, min_dist(s_tr.chi), 3, "scalar distance")
    _close(dm, min_dist(m_tr.chi), 3, "matrix distance")
    decay = float(p.psi0) * np.exp(-float(p.beta) * np.asarray(s_tr.t, np.float64))
    d = np.abs(np.asarray(s_tr.psi_hat, np.float64) - decay).max()
    _close(dev, d, 3, "psi deviation")
    _close(rel, 100 * d / float(p.psi0), 3, "psi deviation %")
    inactive = nn_s < 1e-3 and nn_m < 1e-3 and d <= 1e-3 * float(p.psi0)
    assert ("never acts" in v) == inactive
    assert ("The NN term acts in this run" in v) == (not inactive)
    laws = _verdict(sec, "Scalar and matrix laws")
    (diff,) = _grab(r"differ by at most " + NUM + " m", laws)
    _close(diff, np.abs(np.asarray(s_tr.p, np.float64) - np.asarray(m_tr.p, np.float64)).max(), 3, "law diff")
    assert ("reduce to U = −κ2·e2" in laws) == inactive
    # Figure 5's caption carries the same measured deviation, not "they coincide"
    cap = [f.caption for f in sec.figures if f.path == "fig5_psi_hat.png"][0]
    assert "coincide" not in cap
    (dev5,) = _grab(r"differ by at most " + NUM, cap)
    _close(dev5, d, 3)


def test_vertical_demand_is_measured(case):
    name, r, sec = case
    other = "matrix" if r.law == "scalar" else "scalar"
    tr, to = r.primary, r.other
    v = _verdict(sec, "U(0)")
    (u0,) = _grab(r"U\(0\) = (\[[^\]]*\])", v)
    for a, b in zip(_vec(u0), np.asarray(tr.U[0])):
        _close(a, float(b), what="U0")
    uz = np.asarray(tr.U[:, 2])
    t_le0 = float((uz[:-1] <= 0).sum()) * DT
    assert ("a downward force" in v) == bool(uz[0] < 0)
    if t_le0 > 0:
        tle, last = _grab(r"Uz ≤ 0 is asked for during " + NUM + r" s of the .* \(last at t = " + NUM + r" s\)", v)
        _close(tle, t_le0, what="Uz time")
        _close(last, float(np.asarray(tr.t)[uz <= 0].max()), what="Uz last")
    else:
        assert "Uz stays > 0 at every saved step" in v
    (to_le0,) = _grab(rf"with the {other} law Uz ≤ 0 during " + NUM + " s", v)
    _close(to_le0, float((np.asarray(to.U[:-1, 2]) <= 0).sum()) * DT, what="other law Uz time")


def test_variants_and_figures(case):
    name, r, sec = case
    v = _verdict(sec, "On the ideal-attitude model")
    assert "the paper's own case" not in v and "this run's case" in v
    e = np.linalg.norm(np.asarray(r.ideal.e1, np.float64), axis=1)
    div = bool((~np.isfinite(e) | (e > 1e3)).any())
    assert ("this run's case DIVERGES" in v) == div
    if not div:
        mx, fin, dd = _grab(r"stays bounded: max ‖e1‖ " + NUM + r" m, final ‖e1‖ " + NUM + r" m, at most " + NUM
                            + " m from the intermediary run", v)
        _close(mx, e.max())
        _close(fin, e[-1])
        _close(dd, np.abs(np.asarray(r.ideal.p, np.float64) - np.asarray(r.intermediary.p, np.float64)).max(), 3)
    kind = (CASES[name]["reference"] or {"kind": "helix"})["kind"]
    caps = {f.path: f.caption for f in sec.figures}
    assert f"({r.law} law, {r.model} model)" in caps["fig2_tracking.png"] and kind in caps["fig2_tracking.png"]
    other = "matrix" if r.law == "scalar" else "scalar"
    assert f"with the {other} law" in caps["fig6_tracking_matrix.png"]
    assert sec.tables[0].caption == f"Measured on this run's case ({r.model} model, {kind} reference)"
    assert "intermediary model)" not in sec.tables[0].caption or r.model == "intermediary"


def test_hover_point_is_drawn():
    r = _run("issue")
    fig = rp._tracking_3d(r.primary, "t", "hover")
    ax = fig.axes[0]
    labels = [c.get_label() for c in ax.collections]
    assert any(lab.startswith("hover") for lab in labels), labels  # the fixed point as a marker
    import matplotlib.pyplot as plt

    plt.close(fig)


# ----------------------------------------------------------------------------- through the app


@pytest.fixture(scope="module")
def app_run(tmp_path_factory):
    from quavjax.app import compose
    from quavjax.app.cli import run_experiment

    ov = ["params.kappa1=5", "params.K=[0,0.5,1]", "model=ideal_attitude", "law=matrix", "reference=hover",
          f"integrator.t_final={T_FINAL}", f"integrator.dt={DT}", f"integrator.save_dt={DT}",
          f"analysis.paper.dt={DT}", "analysis.paper.compensated=false", "mc.n_samples=16", "mc.check_accuracy=0",
          "mc.save_traces=0", "mc.worst_traces=0", "jax.cache=false", "progress=false"]
    x64 = jax.config.read("jax_enable_x64")
    out = tmp_path_factory.mktemp("app_issue_case")
    try:
        summary = run_experiment(compose(ov), str(out), meta={"overrides": ov})
    finally:
        jax.config.update("jax_enable_x64", x64)
    return out, summary


def test_app_report_verdicts_first_and_loud_sampling(app_run):
    out, summary = app_run
    md = (out / "report.md").read_text()
    heads = re.findall(r"^## (.+)$", md, flags=re.M)
    assert heads[0] == "Summary of verdicts", heads
    html = (out / "report.html").read_text()
    assert html.index("Summary of verdicts") < html.index("What was run") < html.index("Paper reproduction")
    first = md.split("## What was run")[0]
    assert "1. Monte Carlo robustness: WARNING: params.K = [0, 0.5, 1] was set" in first  # warnings first
    assert "uniform on [0, 1] kg/s" in first and "~uncertainty.fields.K" in first
    assert "helix" not in first and "κ1 = 18" not in first and "never acts" not in first
    mc = md.split("## Monte Carlo robustness")[1]
    assert "Drawn (design sobol, seed 0): K: uniform on [0, 1] kg/s" in mc and "κ1 = 5" in mc
    assert "hover reference" in mc
    # the section's numbers are the summary's numbers
    s = json.loads((out / "summary.json").read_text())
    f = s["sections"]["paper"]["data"]["facts"]
    assert f["law"] == "matrix" and f["model"] == "ideal_attitude" and f["reference"]["kind"] == "hover"
    tracking = [v for v in s["verdicts"] if "Tracking (matrix law" in v][0]
    (tail,) = _grab(r"last 25 % of the \S+ s run is " + NUM + " m", tracking)
    _close(tail, f["matrix"]["rms_e1_tail"])
    assert s["headline"]["paper.rms_e1_tail"] == f["matrix"]["rms_e1_tail"]  # the configured law's
    assert s["robustness"]["counts"]["n"] == 16
    assert s["sections"]["monte_carlo"]["data"]["params_replaced_by_uncertainty"] == [
        {"field": "K", "value": "[0, 0.5, 1]", "default": "[0.25, 0.25, 0.25]"}]


def test_app_summary_json_has_no_inf_strings(app_run):
    out, _ = app_run
    text = (out / "summary.json").read_text()
    s = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))

    def strings(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if k != "non_finite":
                    yield from strings(v)
        elif isinstance(x, list):
            for v in x:
                yield from strings(v)
        elif isinstance(x, str):
            yield x

    assert not {"inf", "-inf", "nan", "Infinity"} & set(strings(s))
    nf = s["non_finite"]
    assert nf["/config/params/thrust_max"] == "inf" and nf["/config/params/uz_min"] == "-inf"
    assert s["config"]["params"]["thrust_max"] is None
    for ptr in nf:  # every pointer resolves to a null
        node = s
        for part in ptr.split("/")[1:]:
            part = part.replace("~1", "/").replace("~0", "~")
            node = node[int(part)] if isinstance(node, list) else node[part]
        assert node is None, ptr
