"""The paper reproduction (Section 4, Figures 2-7): both laws on the configured case, and the
facts a reader needs to judge the figures (measured here, not quoted).

The case is whatever the run was given (gains, reference, model, basis); ``case_differences``
lists where it departs from the paper's Section 4 case, so the report can say whether a
statement is about the paper's case or about another one. The configured ``law`` is the
primary one (Figures 2-4 and the model variants); the other law runs beside it for the
comparison of Figures 5-7."""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import numpy as np

from ..options import RK4, ClosedLoop, flat_keywords, loop_and_solver
from .. import basis as rbf
from .. import controller
from ..choices import choices_in_force
from ..params import Params, field_names, paper_params
from ..reference import describe, make_reference
from ..kernel import Trajectory, simulate

LAWS = tuple(controller.LAWS)  # both laws run
MODELS = ("intermediary", "ideal_attitude", "full")

# "The NN term is inactive" is claimed only when measured below these (stated in the report):
NN_INACTIVE_OVER_KAPPA2 = 1e-3  # peak NN term / kappa2, both laws
PSI_DECAY_REL = 1e-3  # max |psi_hat - psi0 e^(-beta t)| / psi0
BLOWUP = 1e3  # ||e1|| [m] counted as divergence
STEADY_REL = 1e-6  # a reference axis is steady over the tail when dp_r, ddp_r vary less than this
OFFSET_AGREE_REL = 0.05  # the measured steady offset "agrees" with the PD-law prediction within 5 % (+ 1e-4 m)
OFFSET_AGREE_ABS = 1e-4


@dataclasses.dataclass
class PaperResult:
    scalar: Trajectory  # the paper's law, on the configured model
    matrix: Trajectory  # the comparison law of Figures 6-7, on the configured model
    ideal: Trajectory  # the primary law, ideal_attitude variant, (4.1) as printed (uz_min = -inf)
    ideal_clamped: Trajectory  # the same with the vertical demand floored at Uz >= 0 (uz_min = 0)
    params: Params
    facts: dict
    choices: list
    law: str = "scalar"  # the primary (configured) law
    model: str = "intermediary"
    reference: Any = None
    intermediary: Optional[Trajectory] = None  # the primary law on the intermediary model
    basis: Any = None
    settings: dict = dataclasses.field(default_factory=dict)  # dt, t_final, save_every, compensated

    @property
    def primary(self) -> Trajectory:
        return self.scalar if self.law == "scalar" else self.matrix

    @property
    def other(self) -> Trajectory:
        return self.matrix if self.law == "scalar" else self.scalar


def _np(tr: Trajectory) -> Trajectory:
    return jax.tree.map(np.asarray, tr)


def _min_centre_distance(chi, basis):
    c = np.asarray(basis.centres, dtype=np.float64)
    chi = np.asarray(chi, dtype=np.float64)
    chi = chi[np.isfinite(chi).all(1)]
    if chi.size == 0:
        return float("nan")
    d2 = (chi**2).sum(1)[:, None] - 2 * chi @ c.T + (c**2).sum(1)[None, :]
    return float(np.sqrt(max(d2.min(), 0.0)))


def _diverged(tr: Trajectory, threshold: float = BLOWUP):
    e1n = np.linalg.norm(tr.e1, axis=1)
    bad = ~np.isfinite(e1n) | (e1n > threshold)
    return bool(bad.any()), (float(tr.t[bad.argmax()]) if bad.any() else None)


def trajectory_facts(tr: Trajectory, params: Params, dt_saved: float, basis) -> dict:
    """Steady-state error, RMS error, adaptive amplitude, NN activity, time with Uz <= 0."""
    t = tr.t
    n = len(t)
    tail = slice(int(0.75 * (n - 1)), n)  # last 25 % of the horizon
    e1n = np.linalg.norm(tr.e1, axis=1)
    kappa2 = float(params.kappa2)
    uz_le0 = tr.U[:, 2] <= 0
    diverged, blowup_t = _diverged(tr)
    with np.errstate(all="ignore"):
        return {
            "e1_final": tr.e1[-1].tolist(),
            "e1_tail_mean": tr.e1[tail].mean(0).tolist(),
            "e1_tail_max_abs": np.abs(tr.e1[tail]).max(0).tolist(),
            "rms_e1": float(np.sqrt(np.mean(e1n**2))),
            "rms_e1_tail": float(np.sqrt(np.mean(e1n[tail] ** 2))),
            "max_e1": float(e1n.max()),
            "adapt_final": float(tr.adapt_norm[-1]),
            "adapt_max": float(tr.adapt_norm.max()),
            "nn_term_peak": float(tr.nn_term.max()),
            "nn_term_peak_over_kappa2": float(tr.nn_term.max() / kappa2),
            "nn_term_mean_over_kappa2": float(tr.nn_term.mean() / kappa2),
            "S_max": float(tr.S.max()),
            "min_chi_centre_distance": _min_centre_distance(tr.chi, basis),
            "U0": tr.U[0].tolist(),
            "Uz_le0_time": float(uz_le0[:-1].sum() * dt_saved),
            "Uz_le0_last_t": float(t[uz_le0].max()) if uz_le0.any() else None,
            "max_thrust": float(tr.thrust.max()),
            "L2_0": float(tr.L2[0]),
            "L2_final": float(tr.L2[-1]),
            "diverged": diverged,
            "blowup_time": blowup_t,
        }


def _blowup_facts(tr: Trajectory, base: Trajectory, threshold: float = BLOWUP) -> dict:
    """Did a variant run stay bounded? When ||e1|| first exceeded `threshold`, and how far it
    stayed from the intermediary run while it was finite."""
    e1n = np.linalg.norm(tr.e1, axis=1)
    diverged, blowup_t = _diverged(tr, threshold)
    finite = np.isfinite(tr.p).all(1) & np.isfinite(base.p).all(1)
    fin_e1 = e1n[np.isfinite(e1n)]
    dt_saved = float(tr.t[1] - tr.t[0]) if len(tr.t) > 1 else 0.0
    return {
        "diverged": diverged,
        "blowup_time": blowup_t,
        "max_e1_finite": float(fin_e1.max()) if fin_e1.size else None,
        "e1_final_norm": float(e1n[-1]) if np.isfinite(e1n[-1]) else None,
        "max_position_diff_vs_intermediary": (float(np.abs(tr.p[finite] - base.p[finite]).max())
                                              if finite.any() else None),
        "Uz_le0_time": float((tr.U[:-1, 2] <= 0).sum() * dt_saved),
        "max_thrust_finite": (float(np.nanmax(np.where(np.isfinite(tr.thrust), tr.thrust, np.nan)))
                              if np.isfinite(tr.thrust).any() else None),
    }


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.all((a == b) | np.isclose(a, b, rtol=1e-6, atol=1e-9)))


def _val(x):
    a = np.asarray(x, dtype=np.float64)
    return float(a) if a.ndim == 0 else a.reshape(-1).tolist()


def case_differences(params: Params, *, model: str, reference, basis) -> list[dict]:
    """Where this case departs from the paper's Section 4 case (quavjax's reading of it:
    paper_params(), the helix reference, the intermediary model, the paper's 16-centre basis).
    Each entry: {"what": name, "value": this run's, "paper": the paper case's}."""
    out = []
    base = paper_params()
    for f in field_names():
        v, p = getattr(params, f), getattr(base, f)
        if not _same(v, p):
            out.append({"what": f, "value": _val(v), "paper": _val(p)})
    if model != "intermediary":
        out.append({"what": "model", "value": model, "paper": "intermediary"})
    ref, pref = describe(reference), describe(make_reference(None))
    if ref.get("kind") != pref["kind"] or any(not _same(ref.get(k), pref[k]) for k in pref if k != "kind"):
        out.append({"what": "reference", "value": ref, "paper": pref})
    pb = rbf.paper_basis()
    b_c, p_c = np.asarray(basis.centres), np.asarray(pb.centres)
    if b_c.shape != p_c.shape or not _same(b_c, p_c) or not _same(basis.width, pb.width):
        out.append({"what": "basis", "value": {"size": int(b_c.shape[0]), "width": float(np.asarray(basis.width))},
                    "paper": {"size": int(p_c.shape[0]), "width": float(np.asarray(pb.width))}})
    return out


def steady_offset(tr: Trajectory, params: Params, ref) -> dict:
    """The steady error of the PD law U = -kappa2 e2 (NN term off) on the intermediary plant,
    axis by axis: e1 = (wind - g e3 - K dp_r/m - ddp_r) / (kappa1 kappa2), exact where the
    reference's velocity and acceleration are constant (checked over the last 25 %)."""
    t = np.asarray(tr.t)
    n = len(t)
    tail = slice(int(0.75 * (n - 1)), n)
    _, dpr, ddpr = (np.asarray(a, dtype=np.float64) for a in jax.vmap(ref)(np.asarray(t[tail], dtype=tr.p.dtype)))
    k1, k2, m, g = (float(params.kappa1), float(params.kappa2), float(params.m), float(params.g))
    K, wind = np.asarray(params.K, np.float64), np.asarray(params.wind, np.float64)
    e3 = np.array([0.0, 0.0, 1.0])
    pred = (wind - g * e3 - K * dpr[-1] / m - ddpr[-1]) / (k1 * k2)
    scale = np.maximum(1.0, np.abs(dpr).max(0) + np.abs(ddpr).max(0))
    steady = (np.ptp(dpr, 0) <= STEADY_REL * scale) & (np.ptp(ddpr, 0) <= STEADY_REL * scale)
    meas = np.asarray(tr.e1[tail], np.float64).mean(0)
    with np.errstate(all="ignore"):
        diff = np.abs(meas - pred)
        agree = np.isfinite(meas) & (diff <= OFFSET_AGREE_REL * np.abs(pred) + OFFSET_AGREE_ABS)
    return {"predicted": pred.tolist(), "measured_tail_mean": meas.tolist(), "steady_axes": steady.tolist(),
            "abs_diff": diff.tolist(), "agree": agree.tolist(),
            "criterion": {"rel": OFFSET_AGREE_REL, "abs": OFFSET_AGREE_ABS, "steady_rel": STEADY_REL}}


# the ClosedLoop / RK4 fields run_paper takes by name (besides loop= and solver=)
_FLAT = ("model", "law", "reference", "basis", "dt", "compensated")


@flat_keywords(_FLAT)
def run_paper(
    params: Params | None = None,
    *,
    loop: Optional[ClosedLoop] = None,
    solver: Optional[RK4] = None,
    t_final: float = 20.0,
    save_every: int = 1,
    **flat,
) -> PaperResult:
    """Run the case with both laws on `model`, and the primary `law` on the intermediary and
    ideal_attitude models (the variants figure).

    law: the primary law (Figures 2-4 and the variants); the other law runs for the comparison.
    compensated: Kahan-compensated RK4 update (keeps float32 roundoff out of the steady-state
    insets; about 5e-6 m against float64 instead of 5e-5 m)."""
    loop, solver = loop_and_solver("run_paper", flat, loop, solver, dt=1e-3, compensated=True,
                                   takes=_FLAT)
    model, law, reference, basis = (loop.model, loop.law, loop.reference, loop.basis)
    dt = solver.dt
    compensated = solver.compensated
    if law not in LAWS:
        raise ValueError(f"law must be one of {list(LAWS)}, got {law!r}")
    params = paper_params() if params is None else params
    basis = rbf.paper_basis() if basis is None else basis
    ref = make_reference(reference)
    kw = dict(t_final=t_final, dt=dt, save_every=save_every, reference=ref, basis=basis, compensated=compensated)
    runs = {lw: _np(simulate(params, law=lw, model=model, **kw)) for lw in LAWS}
    primary = runs[law]
    base = primary if model == "intermediary" else _np(simulate(params, law=law, model="intermediary", **kw))
    printed = params.replace(uz_min=np.asarray(-np.inf, dtype=np.asarray(params.uz_min).dtype))
    floored = params.replace(uz_min=np.asarray(0.0, dtype=np.asarray(params.uz_min).dtype))
    uz_min = float(params.uz_min)
    if model == "ideal_attitude" and uz_min == -np.inf:
        ideal = primary
    else:
        ideal = _np(simulate(printed, law=law, model="ideal_attitude", **kw))
    if model == "ideal_attitude" and uz_min == 0.0:
        ideal_clamped = primary
    else:
        ideal_clamped = _np(simulate(floored, law=law, model="ideal_attitude", **kw))
    dts = dt * save_every
    fs = trajectory_facts(runs["scalar"], params, dts, basis)
    fm = trajectory_facts(runs["matrix"], params, dts, basis)
    beta, psi0 = float(params.beta), float(params.psi0)
    sc = runs["scalar"]
    decay = psi0 * np.exp(-beta * sc.t.astype(np.float64))
    with np.errstate(all="ignore"):
        psi_dev = float(np.abs(sc.psi_hat - decay).max())
        pos_diff = float(np.abs(runs["scalar"].p - runs["matrix"].p).max())
    psi_rel = psi_dev / psi0 if psi0 > 0 else float("nan")
    nn_inactive = {
        lw: bool(np.isfinite(f["nn_term_peak_over_kappa2"]) and f["nn_term_peak_over_kappa2"] < NN_INACTIVE_OVER_KAPPA2
                 and (lw != "scalar" or (np.isfinite(psi_dev) and psi_dev <= PSI_DECAY_REL * max(psi0, 1e-30))))
        for lw, f in (("scalar", fs), ("matrix", fm))
    }
    off = steady_offset(primary, params, ref)
    diffs = case_differences(params, model=model, reference=ref, basis=basis)
    facts = {
        "law": law,
        "model": model,
        "reference": describe(ref),
        "is_paper_case": not diffs,
        "differences_from_paper_case": diffs,
        "scalar": fs,
        "matrix": fm,
        "psi_hat_vs_pure_decay_max_abs": psi_dev,
        "psi_hat_vs_pure_decay_max_rel": psi_rel,
        "nn_inactive": nn_inactive,
        "nn_inactive_criterion": {"nn_term_peak_over_kappa2_below": NN_INACTIVE_OVER_KAPPA2,
                                  "psi_hat_vs_pure_decay_rel_below": PSI_DECAY_REL},
        "scalar_vs_matrix_max_position_diff": pos_diff,
        "steady_offset": off,
        "ideal_attitude": {"law": law, **_blowup_facts(ideal, base)},
        "ideal_attitude_uz_min_0": {"law": law, **_blowup_facts(ideal_clamped, base)},
        # the z entry of steady_offset: -(g + Kz zr'/m + zr'' - wind_z)/(kappa1 kappa2) at t_f
        "gravity_offset_prediction_z": off["predicted"][2],
    }
    choices = choices_in_force(params, model=model, law="scalar and matrix", reference=ref, basis=basis,
                               dt=dt, t_final=t_final)
    if describe(ref)["kind"] != "helix":  # this [choice] is about the paper's helix only
        choices = [c for c in choices if not c.startswith("The paper's 'υr(0)")]
    return PaperResult(runs["scalar"], runs["matrix"], ideal, ideal_clamped, params, facts, choices, law=law,
                       model=model, reference=ref, intermediary=base, basis=basis,
                       settings={"dt": dt, "t_final": t_final, "save_every": save_every,
                                 "compensated": compensated})
