"""The paper's own case on the `full` model: what happens, and why, in measured numbers.

``measure()`` runs the paper's case (``paper_params()``: the helix, kappa1 = 18, kappa2 = 12,
p0 = 0.3, v0 = 0.5, (4.1) as printed) on the full model, in float32 and float64, and the
measurements that explain the outcome; ``section(facts, outdir)`` renders them. Every sentence
of the section is built from the numbers in ``facts`` (JSON-able; benchmarks/full_paper_case.py
writes them to benchmarks/results/).

What is measured:

* the paper's case (uz_min = -inf): finiteness, max ||e1|| over t >= 15 s, the time ||e1||
  passes 1e3 m, max tilt, max rotor speed against omega_max, and the same run on the
  ideal_attitude model (the attitude of (4.1) applied instantly: no attitude dynamics at all),
  with the growth rate of ||e1|| on both. U_z(0) < 0 and (4.1)'s arctan keeps the body z-axis
  up (cos(phi) cos(theta) >= 0), so the realised vertical acceleration has the opposite sign
  of the demanded one;
* the same case with the vertical demand floored at U_z >= 0 (uz_min = 0, the variant the paper
  section also shows): the full model, and what following the ideal_attitude trajectory would
  ask of the rotors: the thrust, the rotor speed it needs, the rate and the angular acceleration
  of the thrust direction d = R e3 (|d x d'| and |d x d''|, the least body rate and angular
  acceleration that turn the body z-axis along d), against the most angular acceleration that
  rotors which cannot reverse give at that thrust: with omega_i^2 >= 0 and sum b omega_i^2 = u_p,
  |tau_roll, tau_pitch| <= l u_p / sqrt(2), so |dOmega/dt| <= l u_p / (sqrt(2) I_x) (I_x = I_y,
  the gyroscopic term is zero for a rotation about a horizontal body axis);
* the paper's controller, gains and helix from a start the rotors can follow (DEMO: 10 cm below
  the reference's start, moving with it; (4.1) as printed), on both models, float32 and float64.
"""

from __future__ import annotations

import math

import numpy as np

from .section import Figure, Section, Table

TAIL_FROM = 15.0  # [s] the tracking criterion: max ||e1|| over t >= TAIL_FROM below TAIL_LIMIT
TAIL_LIMIT = 0.5  # [m]
BLOWUP = 1e3  # [m] ||e1|| counted as divergence
# where the rotors can follow: the paper's case (gains, helix, (4.1) as printed, attitude loop
# defaults) started 10 cm below the reference's start p_r(0) = [0, 5, 0], with its velocity
DEMO = dict(p0=[0.0, 5.0, -0.1], v0=[5.0, 0.0, 1.0])


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else (None if math.isnan(x) else (math.inf if x > 0 else -math.inf))


def _run_facts(tr, params, model):
    """The facts of one run (NumPy trajectory)."""
    t = np.asarray(tr.t, np.float64)
    e = np.linalg.norm(np.asarray(tr.e1, np.float64), axis=1)
    fin = np.isfinite(e) & np.all(np.isfinite(np.asarray(tr.p, np.float64)), axis=1)
    bad = ~fin | (e > BLOWUP)
    out = {
        "model": model,
        "finite": bool(fin.all()),
        "first_nonfinite_t": _f(t[~fin][0]) if (~fin).any() else None,
        "blowup_t": _f(t[bad][0]) if bad.any() else None,
        "max_e1_tail": _f(np.max(e[t >= TAIL_FROM])) if fin[t >= TAIL_FROM].all() else math.inf,
        "max_e1": _f(np.max(e)) if fin.all() else math.inf,
        "max_thrust": _f(np.nanmax(np.asarray(tr.thrust, np.float64))),
    }
    a = np.asarray(tr.accel_in, np.float64)
    with np.errstate(all="ignore"):
        c = a[:, 2] / np.linalg.norm(a, axis=1)
    out["max_tilt_deg"] = _f(np.degrees(np.nanmax(np.arccos(np.clip(c, -1, 1))))) if np.isfinite(c).any() else None
    # growth rate of ||e1|| while it grows: slope of log ||e1|| between 1 s and the blow-up
    # (or 5 s), least squares
    lo, hi = (0.05, out["blowup_t"]) if out["blowup_t"] is not None and out["blowup_t"] < 2.0 else \
        (1.0, min(5.0, out["blowup_t"] or 5.0))
    m = (t >= lo) & (t <= hi) & fin & (e > 0)
    out["e1_growth_rate"] = _f(np.polyfit(t[m], np.log(e[m]), 1)[0]) if m.sum() > 10 else None
    return out


def _full_extras(tr, params):
    """Rotor speeds, pitch and quaternion norm along a full-model trace."""
    import jax

    from .. import full

    pa = params.as_arrays()
    pl = tr.inner.plant
    fin = np.all(np.isfinite(np.asarray(tr.p)), axis=1)
    w = np.asarray(jax.vmap(lambda U, xs: full.realise(U, xs, pa)[0].w)(tr.U, pl), np.float64)
    qn = np.linalg.norm(np.asarray(pl.q, np.float64), axis=1)
    eta = np.asarray(pl.eta, np.float64)
    wmax = float(params.omega_max)
    with np.errstate(all="ignore"):
        om = np.sqrt(np.max(w[fin], axis=1))
    return {
        "max_rotor_speed": _f(np.nanmax(om)) if fin.any() else None,
        "omega_max": _f(wmax),
        "max_abs_pitch_deg": _f(np.degrees(np.nanmax(np.abs(eta[fin, 1])))) if fin.any() else None,
        "max_quat_norm_dev": _f(np.nanmax(np.abs(qn[fin] - 1.0))) if fin.any() else None,
    }


def _requirement(params, dt_fine, t_window):
    """What following the ideal_attitude trajectory of the floored case asks of the rotors."""
    from ..kernel import simulate

    floored = params.replace(uz_min=np.asarray(0.0))
    tr = simulate(floored, model="ideal_attitude", t_final=t_window, dt=dt_fine, save_every=1)
    t = np.asarray(tr.t, np.float64)
    a = np.asarray(tr.accel_in, np.float64)
    u = np.asarray(tr.thrust, np.float64)
    U = np.asarray(tr.U, np.float64)
    d = a / np.linalg.norm(a, axis=1)[:, None]
    dd = np.gradient(d, dt_fine, axis=0)
    ddd = np.gradient(dd, dt_fine, axis=0)
    rate = np.linalg.norm(np.cross(d, dd), axis=1)
    acc = np.linalg.norm(np.cross(d, ddd), axis=1)
    ix, l = float(np.asarray(params.inertia)[0]), float(params.arm)
    bound = l * u / (math.sqrt(2.0) * ix)
    inner = slice(2, len(t) - 2)  # one-sided differences at the ends
    ratio = acc[inner] / bound[inner]
    k = int(np.argmax(ratio))
    # where the requirement exceeds the bound, before U_z leaves the floor (that kink is a spike of
    # the finite differences, not a requirement)
    floor_end = t[np.where(U[:, 2] <= 0)[0][-1]] if (U[:, 2] <= 0).any() else t[-1]
    over = (ratio > 1.0) & (t[inner] < floor_end - 50 * dt_fine)
    weight = float(params.m) * float(params.g)
    b = float(params.rotor_b)
    turn = np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], 1), -1, 1)))
    ti = t[inner]
    t_over = ti[over]
    span = (t >= (t_over[0] if over.any() else 0)) & (t <= (t_over[-1] if over.any() else 0))
    span = span[1:] & span[:-1]
    return {
        "dt": dt_fine, "window": t_window,
        "Uz0": _f(U[0, 2]), "u_p0": _f(u[0]), "weight": weight, "thrust_to_weight0": _f(u[0] / weight),
        "rotor_speed_for_u_p0": _f(math.sqrt(u[0] / (4 * b))), "hover_rotor_speed": _f(math.sqrt(weight / (4 * b))),
        "max_dir_rate": _f(rate[inner].max()), "max_dir_rate_t": _f(ti[np.argmax(rate[inner])]),
        "max_ratio": _f(ratio[k]), "max_ratio_t": _f(ti[k]), "acc_at_max_ratio": _f(acc[inner][k]),
        "bound_at_max_ratio": _f(bound[inner][k]), "u_p_at_max_ratio": _f(u[inner][k]),
        "time_over_bound": _f(over.sum() * dt_fine),
        "over_from": _f(t_over[0]) if over.any() else None, "over_to": _f(t_over[-1]) if over.any() else None,
        "turn_deg_while_over": _f(turn[span].sum()) if over.any() else 0.0,
        "Uz_le0_until": _f(t[np.where(U[:, 2] <= 0)[0][-1]]) if (U[:, 2] <= 0).any() else None,
    }


def measure(*, t_final: float = 20.0, dt: float = 1e-3, dtypes=("float32", "float64"), dt_fine: float = 1e-5,
            t_window: float = 0.3, params=None) -> dict:
    """The facts (JSON-able dict) of the paper's case on the full model; see the module docstring."""
    import jax

    from ..params import paper_params
    from ..kernel import simulate

    base = paper_params() if params is None else params
    kw = dict(t_final=t_final, dt=dt, save_every=10)
    facts = {"settings": {"t_final": t_final, "dt": dt, "tail_from": TAIL_FROM, "tail_limit": TAIL_LIMIT,
                          "blowup": BLOWUP, "dtypes": list(dtypes), "demo": DEMO}}
    for dtype in dtypes:
        with jax.enable_x64(dtype == "float64"):
            def runs_of(p):
                """Facts of p on the full and ideal-attitude models, and the full model's trace."""
                runs, tr_full = {}, None
                for model in ("full", "ideal_attitude"):
                    tr = jax.tree.map(np.asarray, simulate(p, model=model, **kw))
                    f = _run_facts(tr, p, model)
                    if model == "full":
                        f.update(_full_extras(tr, p))
                        tr_full = tr
                    runs[model] = f
                return runs, tr_full

            paper = {name: runs_of(p)[0]
                     for name, p in (("printed", base), ("floored", base.replace(uz_min=np.asarray(0.0))))}
            demo, tr_full = runs_of(base.replace(**{k: np.asarray(v) for k, v in DEMO.items()}))
            facts[dtype] = {"paper": paper, "demo": demo, "_demo_trace": tr_full}
    if "float32" in facts and "float64" in facts:
        a = np.asarray(facts["float32"]["_demo_trace"].p, np.float64)
        b = np.asarray(facts["float64"]["_demo_trace"].p, np.float64)
        facts["demo_float32_vs_float64_max_position_diff"] = _f(np.max(np.abs(a - b)))
    for dtype in dtypes:
        facts[dtype].pop("_demo_trace")
    with jax.enable_x64(True):
        facts["requirement"] = _requirement(base, dt_fine, t_window)
    return facts


def _num(x, digits=3):
    if x is None:
        return "n/a"
    x = float(x)
    if math.isinf(x):
        return "∞" if x > 0 else "-∞"
    return f"{x:.{digits}g}"


def section(facts: dict, outdir: str | None = None) -> Section:
    """The full model on the paper's case (no figures: every number is in the tables)."""
    dt_key = "float64" if "float64" in facts else facts["settings"]["dtypes"][0]
    F = facts[dt_key]
    pr, fl, demo = F["paper"]["printed"], F["paper"]["floored"], F["demo"]
    req = facts["requirement"]
    st = facts["settings"]
    crit = f"max ‖e1‖ over t ≥ {_num(st['tail_from'])} s below {_num(st['tail_limit'])} m"
    ok_paper = all(facts[d]["paper"]["printed"]["full"]["finite"]
                   and facts[d]["paper"]["printed"]["full"]["max_e1_tail"] < st["tail_limit"]
                   for d in st["dtypes"])
    verdicts = []
    if ok_paper:
        verdicts.append(f"The paper's case on the full model is finite and meets the tracking criterion ({crit}).")
    else:
        verdicts.append(
            f"The paper's case does NOT fly on the full model ({crit} fails): with (4.1) as printed it diverges on the "
            f"ideal-attitude model too (‖e1‖ > {_num(st['blowup'])} m at t = {_num(pr['ideal_attitude']['blowup_t'])} s "
            f"there, {_num(pr['full']['blowup_t'])} s on the full model), so no model that realises (4.1) can fly it; with the "
            f"vertical demand floored at 0 it asks the rotors for up to {_num(req['max_ratio'])}x the angular "
            f"acceleration rotors that cannot reverse can give (t = {_num(req['max_ratio_t'])} s).")
    d_ok = demo["full"]["finite"] and demo["full"]["max_e1_tail"] < st["tail_limit"]
    verdicts.append(
        f"From a start the rotors can follow (the paper's gains, helix and (4.1) as printed; p0 = {DEMO['p0']} m, "
        f"v0 = {DEMO['v0']} m/s, 10 cm below the reference) the full model {'tracks' if d_ok else 'does not track'}: "
        f"max ‖e1‖ over t ≥ {_num(st['tail_from'])} s = {_num(demo['full']['max_e1_tail'])} m (ideal attitude: "
        f"{_num(demo['ideal_attitude']['max_e1_tail'])} m; float32 against float64: positions within "
        f"{_num(facts.get('demo_float32_vs_float64_max_position_diff'))} m).")
    text = (
        "The full model's attitude is a unit quaternion (normalised on read, norm held at 1), so its state has no "
        "Euler singularity; the paper's Euler-angle attitude controller (5.5)-(5.8) reads its Euler angles from it. "
        f"The paper's case was run with fixed-step RK4, dt = {_num(st['dt'])} s over {_num(st['t_final'])} s.\n\n"
        f"**(4.1) as printed.** The case starts with U_z(0) = {_num(req['Uz0'])} m/s² < 0 (the position loop asks "
        "to accelerate downwards). (4.1)'s arctan keeps the body z-axis up (cos φ cos θ ≥ 0), so the realised vertical "
        "acceleration has the opposite sign, the vertical error grows and U_z grows more negative: a positive "
        "feedback of the command equation, present with or without attitude dynamics. Measured growth rate of ‖e1‖: "
        f"{_num(pr['full']['e1_growth_rate'])} 1/s on the full model, {_num(pr['ideal_attitude']['e1_growth_rate'])} "
        "1/s on the ideal-attitude model.\n\n"
        "**U_z floored at 0.** Following the ideal-attitude trajectory needs a thrust of "
        f"{_num(req['u_p0'])} N at t = 0 ({_num(req['thrust_to_weight0'])}x the weight, rotor speed "
        f"{_num(req['rotor_speed_for_u_p0'])} rad/s against {_num(req['hover_rotor_speed'])} rad/s in hover), pointed "
        f"horizontally (pitch 90° while U_z ≤ 0, until t = {_num(req['Uz_le0_until'])} s), and then turning the thrust "
        f"direction by {_num(req['turn_deg_while_over'])}° between t = {_num(req['over_from'])} s and "
        f"{_num(req['over_to'])} s, at up to {_num(req['max_dir_rate'])} rad/s. The angular acceleration this takes "
        f"peaks at {_num(req['acc_at_max_ratio'])} rad/s² (t = {_num(req['max_ratio_t'])} s, thrust "
        f"{_num(req['u_p_at_max_ratio'])} N), while rotors that cannot reverse give at most l u_p / (√2 I_x) = "
        f"{_num(req['bound_at_max_ratio'])} rad/s² at that thrust: {_num(req['max_ratio'])}x short, and above the "
        f"bound for {_num(req['time_over_bound'])} s in all (with ω_max = {_num(fl['full']['omega_max'])} rad/s the bound "
        "comes from ω_i² ≥ 0 alone; a finite ω_max only lowers it). The full model, which must obey the bound, "
        "loses the thrust direction there (its tilt reaches "
        f"{_num(fl['full']['max_tilt_deg'])}°) and does not settle on the helix "
        f"(max ‖e1‖ over t ≥ {_num(st['tail_from'])} s = {_num(fl['full']['max_e1_tail'])} m; the ideal-attitude "
        f"model, which turns its thrust instantly, {_num(fl['ideal_attitude']['max_e1_tail'])} m). The state stays "
        f"finite throughout although the pitch sits at 90° (max |pitch| {_num(fl['full']['max_abs_pitch_deg'])}°), "
        f"with |‖q‖ − 1| at most {_num(fl['full']['max_quat_norm_dev'])}. (After the transient the floored run is "
        "chaotic: float32 and float64 end at different errors, "
        + ", ".join(f"{d} {_num(facts[d]['paper']['floored']['full']['max_e1_tail'])} m" for d in st["dtypes"])
        + ".)")
    cols = ["case", "model", "dtype", "finite", f"max ‖e1‖, t ≥ {_num(st['tail_from'])} s [m]", "‖e1‖ > 1e3 m at [s]",
            "max tilt [°]", "max thrust [N]", "max rotor speed [rad/s]", "ω_max [rad/s]"]
    rows = []
    for d in st["dtypes"]:
        for case, runs in (("paper, (4.1) as printed", facts[d]["paper"]["printed"]),
                           ("paper, Uz floored at 0", facts[d]["paper"]["floored"]),
                           ("start 10 cm below (DEMO)", facts[d]["demo"])):
            for model in ("full", "ideal_attitude"):
                r = runs[model]
                rows.append([case, model, d, r["finite"], _num(r["max_e1_tail"]), _num(r["blowup_t"]),
                             _num(r["max_tilt_deg"]), _num(r["max_thrust"]), _num(r.get("max_rotor_speed")),
                             _num(r.get("omega_max")) if model == "full" else ""])
    req_rows = [["U_z(0) [m/s²]", _num(req["Uz0"])], ["thrust at t = 0 [N]", _num(req["u_p0"])],
                ["thrust / weight at t = 0", _num(req["thrust_to_weight0"])],
                ["rotor speed for it [rad/s] (hover)", f"{_num(req['rotor_speed_for_u_p0'])} ({_num(req['hover_rotor_speed'])})"],
                ["max thrust-direction rate [rad/s]", f"{_num(req['max_dir_rate'])} at t = {_num(req['max_dir_rate_t'])} s"],
                ["max required / available angular acceleration",
                 f"{_num(req['max_ratio'])} ({_num(req['acc_at_max_ratio'])} / {_num(req['bound_at_max_ratio'])} rad/s²) "
                 f"at t = {_num(req['max_ratio_t'])} s"],
                ["time above the bound [s]", _num(req["time_over_bound"])]]
    tables = [Table("The paper's case, floored, and from a feasible start, on the full and ideal-attitude models",
                    cols, rows),
              Table(f"What following the floored ideal-attitude trajectory asks of the rotors (float64, dt = "
                    f"{_num(req['dt'])} s)", ["quantity", "value"], req_rows)]
    data = {k: v for k, v in facts.items()}
    return Section(key="full_paper_case", title="The full model on the paper's case", text=text,
                   tables=tables, verdicts=verdicts, data=data)
