"""The paper reproduction (Section 4, Figures 2-7): both laws on the paper's case, and the
facts a reader needs to judge the figures (measured here, not quoted)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .. import basis as rbf
from ..choices import choices_in_force
from ..params import Params, paper_params
from ..reference import make_reference
from ..sim import Trajectory, simulate


@dataclasses.dataclass
class PaperResult:
    scalar: Trajectory  # the paper's law
    matrix: Trajectory  # the comparison law of Figures 6-7
    ideal: Trajectory  # scalar law, ideal_attitude variant, (4.1) as printed
    ideal_clamped: Trajectory  # the same with the vertical demand floored at Uz >= 0 (uz_min = 0)
    params: Params
    facts: dict
    choices: list


def _np(tr: Trajectory) -> Trajectory:
    return jax.tree.map(np.asarray, tr)


def _min_centre_distance(chi, basis):
    c = np.asarray(basis.centres)
    d2 = (chi**2).sum(1)[:, None] - 2 * chi @ c.T + (c**2).sum(1)[None, :]
    return float(np.sqrt(max(d2.min(), 0.0)))


def trajectory_facts(tr: Trajectory, params: Params, dt_saved: float, basis) -> dict:
    """Steady-state error, RMS error, adaptive amplitude, NN activity, time with Uz <= 0."""
    t = tr.t
    n = len(t)
    tail = slice(int(0.75 * (n - 1)), n)  # last 25 % of the horizon
    e1n = np.linalg.norm(tr.e1, axis=1)
    kappa2 = float(params.kappa2)
    uz_le0 = tr.U[:, 2] <= 0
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
    }


def _blowup_facts(tr: Trajectory, base: Trajectory, threshold: float = 1e3) -> dict:
    """Did a variant run stay bounded? When ||e1|| first exceeded `threshold`, and how far it
    stayed from the intermediary run while it was finite."""
    e1n = np.linalg.norm(tr.e1, axis=1)
    bad = ~np.isfinite(e1n) | (e1n > threshold)
    finite = np.isfinite(tr.p).all(1)
    return {
        "diverged": bool(bad.any()),
        "blowup_time": float(tr.t[bad.argmax()]) if bad.any() else None,
        "max_e1_finite": float(e1n[np.isfinite(e1n)].max()),
        "e1_final_norm": float(e1n[-1]) if np.isfinite(e1n[-1]) else None,
        "max_position_diff_vs_intermediary": float(np.abs(tr.p[finite] - base.p[finite]).max()),
        "Uz_le0_time": float((tr.U[:-1, 2] <= 0).sum() * (tr.t[1] - tr.t[0])),
        "max_thrust_finite": float(np.nanmax(np.where(np.isfinite(tr.thrust), tr.thrust, np.nan))),
    }


def run_paper(
    params: Params | None = None,
    *,
    t_final: float = 20.0,
    dt: float = 1e-3,
    model: str = "intermediary",
    reference=None,
    basis: rbf.Basis | None = None,
    save_every: int = 1,
    compensated: bool = True,
) -> PaperResult:
    """Run the paper's case with both laws (and the scalar law on ideal_attitude).

    compensated: Kahan-compensated RK4 update (keeps float32 roundoff out of the steady-state
    insets; about 5e-6 m against float64 instead of 5e-5 m)."""
    params = paper_params() if params is None else params
    basis = rbf.paper_basis() if basis is None else basis
    ref = make_reference(reference)
    kw = dict(t_final=t_final, dt=dt, save_every=save_every, model=model, reference=ref, basis=basis,
              compensated=compensated)
    scalar = _np(simulate(params, law="scalar", **kw))
    matrix = _np(simulate(params, law="matrix", **kw))
    ideal = _np(simulate(params, law="scalar", **{**kw, "model": "ideal_attitude"}))
    ideal_clamped = _np(simulate(params.replace(uz_min=np.float32(0.0)), law="scalar", **{**kw, "model": "ideal_attitude"}))
    dts = dt * save_every
    fs = trajectory_facts(scalar, params, dts, basis)
    fm = trajectory_facts(matrix, params, dts, basis)
    beta, psi0 = float(params.beta), float(params.psi0)
    decay = psi0 * np.exp(-beta * scalar.t)
    facts = {
        "scalar": fs,
        "matrix": fm,
        "psi_hat_vs_pure_decay_max_abs": float(np.abs(scalar.psi_hat - decay).max()),
        "scalar_vs_matrix_max_position_diff": float(np.abs(scalar.p - matrix.p).max()),
        "ideal_attitude": _blowup_facts(ideal, scalar),
        "ideal_attitude_uz_min_0": _blowup_facts(ideal_clamped, scalar),
        # steady z offset of the PD law U = -kappa2 e2 with the NN off: -(g + Kz zr'/m)/(kappa1 kappa2)
        "gravity_offset_prediction_z": -(float(params.g) + float(params.K[2]) * float(ref(np.float32(t_final))[1][2])
                                         / float(params.m)) / (float(params.kappa1) * float(params.kappa2)),
    }
    choices = choices_in_force(params, model=model, law="scalar and matrix", reference=ref, basis=basis,
                               dt=dt, t_final=t_final)
    return PaperResult(scalar, matrix, ideal, ideal_clamped, params, facts, choices)
