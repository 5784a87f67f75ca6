"""The paper's claims, measured.

(a) computation: wall time per RK4 step and memory of the scalar law (one adaptive scalar)
    against the matrix law (W_hat in R^{P x 3}) as the neuron count P grows, side by side in one
    run. Both laws evaluate all P basis functions per step (the scalar law needs
    ||varpi||^2 = sum_i varpi_i^2), so the expected saving is in the adaptive state (1 vs 3P
    numbers) and the W^T varpi / varpi e2^T products, not in the basis.
(b) amplitude: psi_hat against ||W_hat||_F on the paper's case and across samples. Note that
    psi_hat estimates psi* = ||Psi*||^2 while W_hat estimates Psi* itself, so sqrt(psi_hat) is
    the like-for-like amplitude; both are reported.
(c) NN activity: peak and time-average of gamma psi_hat ||varpi||^2 relative to kappa2 (the
    NN term's share of the feedback gain in (3.14)), and how it changes with basis width and
    centre placement (quavjax.basis.paper_basis(count, low, high, width)).

Timing belongs here (an analysis run), never in a test assertion.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import basis as rbf
from .. import stats
from ..mc.progress import chunk_feed, make_progress, progress_enabled
from ..params import broadcast_batch, paper_params
from ..kernel import _make_body, _one_sample, simulate
from ..sim import make_setup, steps_for

__all__ = ["NNActivity", "ClaimsResult", "measure_computation", "measure_amplitude", "measure_activity",
           "run_claims"]


# ----------------------------------------------------------------------------- (a) computation


def _program(params, setup, *, law, dt, n_steps):
    """The kernel's loop (quavjax.kernel._one_sample) with no metrics: what simulate and
    simulate_batch run per sample. Returns its status and fail step."""
    inf = jnp.asarray(jnp.inf, jnp.result_type(params.kappa1))
    return _one_sample(params, None, setup, inf, dt=dt, n_steps=n_steps, model="intermediary", law=law, metrics=(),
                       compensated=False, unroll=1)


def _one_step(params, setup, *, law, dt):
    """One step of that loop (its scan body, from y(0)): what XLA's flop estimate is taken of."""
    inf = jnp.asarray(jnp.inf, jnp.result_type(params.kappa1))
    init, body, _, _ = _make_body(params, None, setup, dt=dt, n_steps=1, model="intermediary", law=law, metrics=(),
                                  blowup=inf, compensated=False)
    return body(init(), None)[0]


def measure_computation(counts: Sequence[int] = (16, 64, 256, 1024, 4096), *, n_steps: int = 2000,
                        dt: float = 1e-3, repeats: int = 5, batch: int = 1, progress=None) -> dict:
    """Per law and neuron count P: median wall time per step (after compiling), XLA's memory
    analysis of the compiled run (temp / argument / output bytes), the adaptive-state size and
    XLA's flop estimate of one step. batch > 1 vmaps the run over copies of the paper's case.
    Returns a dict of NumPy arrays indexed [law, count]. progress: a line on stderr per finished
    (law, count) program (quavjax.mc.progress; written outside the timed calls)."""
    progress_enabled(progress)
    counts = [int(c) for c in counts]
    if not counts or min(counts) < 1:
        raise ValueError(f"counts must be positive ints, got {counts}")
    if not (isinstance(n_steps, int) and n_steps >= 1):
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"repeats must be an int >= 1, got {repeats!r}")
    laws = ("scalar", "matrix")
    shape = (len(laws), len(counts))
    out = {k: np.full(shape, np.nan) for k in ("s_per_step", "s_per_step_min", "temp_bytes", "arg_bytes",
                                                   "out_bytes", "state_floats", "flops_per_step", "compile_s")}
    p = paper_params()
    pb = broadcast_batch(p, batch) if batch > 1 else p
    bar = make_progress(progress, len(laws) * len(counts), label="claims computation", unit="programs")
    for j, P in enumerate(counts):
        setup = make_setup(None, rbf.paper_basis(P), 0.0)
        for i, law in enumerate(laws):
            run = functools.partial(_program, law=law, dt=dt, n_steps=n_steps)
            fn = jax.jit(jax.vmap(run, in_axes=(0, None)) if batch > 1 else run)
            t0 = time.perf_counter()
            compiled = fn.lower(pb, setup).compile()
            out["compile_s"][i, j] = time.perf_counter() - t0
            try:
                ma = compiled.memory_analysis()
                out["temp_bytes"][i, j] = ma.temp_size_in_bytes
                out["arg_bytes"][i, j] = ma.argument_size_in_bytes
                out["out_bytes"][i, j] = ma.output_size_in_bytes
            except Exception:  # memory analysis is backend-dependent
                pass
            one = jax.jit(functools.partial(_one_step, law=law, dt=dt))
            try:
                ca = one.lower(p, setup).compile().cost_analysis()
                ca = ca[0] if isinstance(ca, (list, tuple)) else ca
                out["flops_per_step"][i, j] = float(ca.get("flops", np.nan))
            except Exception:
                pass
            y = compiled(pb, setup)
            jax.block_until_ready(y)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(compiled(pb, setup))
                times.append(time.perf_counter() - t0)
            out["s_per_step"][i, j] = float(np.median(times)) / n_steps
            out["s_per_step_min"][i, j] = float(np.min(times)) / n_steps
            out["state_floats"][i, j] = 6 + (1 if law == "scalar" else 3 * P)
            bar.update(1)  # each program compiles: none is "warm", all count in the rate
    bar.close()
    out["counts"] = np.asarray(counts)
    out["laws"] = laws
    out["config"] = dict(n_steps=n_steps, dt=dt, repeats=repeats, batch=batch, device=str(jax.devices()[0]),
                         dtype=str(np.dtype(jnp.result_type(float))))
    out["speedup"] = out["s_per_step"][1] / out["s_per_step"][0]  # matrix time / scalar time
    return out


# ----------------------------------------------------------------------------- (c) activity metric


@dataclasses.dataclass(frozen=True)
class NNActivity:
    """nn_peak_rel, nn_mean_rel: peak and time-average of gamma psi_hat ||varpi||^2 / kappa2
    (scalar law); nn_active_frac: fraction of states where it exceeds `active` (default 1 %);
    S_peak: max ||varpi||^2."""

    active: float = 0.01
    name: str = "nn_activity"

    def init(self, sig, y, ctx):
        z = jnp.zeros((), sig.e1.dtype)
        return (z, z, z, z)

    def update(self, carry, k, t, sig, y, ctx):
        peak, s, n_act, Smax = carry
        rel = jnp.abs(sig.nn_term) / ctx.params.kappa2
        return (jnp.maximum(peak, rel), s + rel, n_act + (rel > self.active), jnp.maximum(Smax, sig.S))

    def finalize(self, carry, ctx):
        peak, s, n_act, Smax = carry
        n = ctx.n_steps + 1
        return {"nn_peak_rel": peak, "nn_mean_rel": s / n, "nn_active_frac": n_act / n, "S_peak": Smax}


def _draw(n, seed, base=None):
    """Samples inside the theorem's region: kappa1 ~ U(1, 25), kappa2 ~ U(2, 20), K_i ~ U(0, 1),
    m ~ U(0.3, 1), p0, v0 = paper +- U(1) per axis."""
    rng = np.random.default_rng(seed)
    base = base or paper_params()
    pb = broadcast_batch(base, n)
    return pb.replace(kappa1=rng.uniform(1, 25, n), kappa2=rng.uniform(2, 20, n), K=rng.uniform(0, 1, (n, 3)),
                      m=rng.uniform(0.3, 1.0, n),
                      p0=np.asarray(base.p0) + rng.uniform(-1, 1, (n, 3)),
                      v0=np.asarray(base.v0) + rng.uniform(-1, 1, (n, 3)))


def _prepend_paper(pb):
    p = paper_params()
    return jax.tree.map(lambda a, b: jnp.concatenate([jnp.asarray(a)[None], jnp.asarray(b)]), p, pb)


# ----------------------------------------------------------------------------- (b) amplitude


def measure_amplitude(n_samples: int = 64, seed: int = 0, *, t_final: float = 20.0, dt: float = 1e-3,
                      basis=None, reference=None, save_every: int = 10, progress=None) -> dict:
    """psi_hat vs ||W_hat||_F: the paper's case (traces of both laws) and n_samples draws (row 0
    of the table is the paper's case). progress: a line on stderr over both laws' runs."""
    progress_enabled(progress)
    from ..mc.engine import simulate_batch
    from ..mc.metrics import FinalE1, MaxAdapt, UltimateE1

    p = paper_params()
    tr_s = simulate(p, t_final=t_final, dt=dt, save_every=save_every, law="scalar", basis=basis, reference=reference)
    tr_m = simulate(p, t_final=t_final, dt=dt, save_every=save_every, law="matrix", basis=basis, reference=reference)
    paper = dict(t=np.asarray(tr_s.t), psi_hat=np.asarray(tr_s.psi_hat), W_norm=np.asarray(tr_m.adapt_norm),
                 e1_scalar=np.linalg.norm(np.asarray(tr_s.e1), axis=-1),
                 e1_matrix=np.linalg.norm(np.asarray(tr_m.e1), axis=-1))
    pb = _prepend_paper(_draw(n_samples, seed)) if n_samples > 0 else jax.tree.map(lambda x: jnp.asarray(x)[None], p)
    cols = {}
    N = int(np.shape(pb.kappa1)[0])
    bar = make_progress(progress, 2 * N, label="claims amplitude", n_steps=steps_for(t_final, dt))
    for law in ("scalar", "matrix"):
        r = simulate_batch(pb, t_final=t_final, dt=dt, law=law, basis=basis, reference=reference,
                           metrics=[MaxAdapt(), FinalE1(), UltimateE1()], progress=False,
                           on_chunk=chunk_feed(bar, N))
        t = r.table
        cols[law] = dict(max_adapt=np.asarray(t["max_adapt"], float), final_e1=np.asarray(t["final_e1"], float),
                         ultimate_e1=np.asarray(t["ultimate_e1"], float), status=np.asarray(t["status"]))
    bar.close()
    ok = (cols["scalar"]["status"] == 0) & (cols["matrix"]["status"] == 0)
    table = dict(
        psi_hat_max=cols["scalar"]["max_adapt"], W_max=cols["matrix"]["max_adapt"],
        ultimate_e1_scalar=cols["scalar"]["ultimate_e1"], ultimate_e1_matrix=cols["matrix"]["ultimate_e1"],
        ok=ok,
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        table["ratio_W_over_psi"] = table["W_max"] / table["psi_hat_max"]
        table["ratio_W_over_sqrt_psi"] = table["W_max"] / np.sqrt(table["psi_hat_max"])
    smaller = ok & (table["psi_hat_max"] < table["W_max"])
    return dict(paper=paper, table=table, n=int(len(ok)),
                psi_smaller=stats.rate_with_ci(smaller, valid=ok) if ok.any() else None,
                sqrt_psi_smaller=stats.rate_with_ci(ok & (np.sqrt(table["psi_hat_max"]) < table["W_max"]), valid=ok)
                if ok.any() else None,
                config=dict(n_samples=n_samples, seed=seed, t_final=t_final, dt=dt))


# ----------------------------------------------------------------------------- (c) activity


def measure_activity(widths: Sequence[float] = (0.5, 1.0, 2.0, 4.0, 8.0),
                     placements: Sequence[tuple] = ((-9.0, 9.0), (-3.0, 3.0), (-20.0, 20.0), (-5.0, 5.0)),
                     *, count: int = 16, n_samples: int = 32, seed: int = 0, t_final: float = 20.0,
                     dt: float = 1e-3, reference=None, active: float = 0.01, progress=None) -> dict:
    """NN activity per (width, centre range): peak/mean of gamma psi_hat ||varpi||^2 / kappa2 and
    the active fraction, for the paper's case (row 0) and n_samples draws. Arrays indexed
    [width, placement, sample]. progress: a line on stderr over all (width, placement) runs."""
    progress_enabled(progress)
    from ..mc.engine import simulate_batch
    from ..mc.metrics import UltimateE1

    widths = [float(w) for w in widths]
    placements = [(float(a), float(b)) for a, b in placements]
    if min(widths) <= 0:
        raise ValueError(f"widths must be > 0, got {widths}")
    for lo, hi in placements:
        if not hi > lo:
            raise ValueError(f"placements need low < high, got {(lo, hi)}")
    pb = _prepend_paper(_draw(n_samples, seed)) if n_samples > 0 else jax.tree.map(lambda x: jnp.asarray(x)[None], paper_params())
    N = n_samples + 1
    shape = (len(widths), len(placements), N)
    out = {k: np.full(shape, np.nan) for k in ("nn_peak_rel", "nn_mean_rel", "nn_active_frac", "S_peak", "ultimate_e1")}
    bar = make_progress(progress, len(widths) * len(placements) * N, label="claims activity",
                        n_steps=steps_for(t_final, dt))
    for i, w in enumerate(widths):
        for j, (lo, hi) in enumerate(placements):
            b = rbf.paper_basis(count, lo, hi, w)
            r = simulate_batch(pb, t_final=t_final, dt=dt, law="scalar", basis=b, reference=reference,
                               metrics=[NNActivity(active), UltimateE1()], progress=False, on_chunk=chunk_feed(bar, N))
            for k in out:
                out[k][i, j] = np.where(np.asarray(r.table["status"]) == 0, np.asarray(r.table[k], float), np.nan)
    bar.close()
    out["widths"] = np.asarray(widths)
    out["placements"] = np.asarray(placements)
    out["config"] = dict(count=count, n_samples=n_samples, seed=seed, t_final=t_final, dt=dt, active=active)
    return out


# ----------------------------------------------------------------------------- all of it


@dataclasses.dataclass
class ClaimsResult:
    computation: Optional[dict]
    amplitude: Optional[dict]
    activity: Optional[dict]

    def verdicts(self) -> list:
        v = []
        c = self.computation
        if c is not None:
            sp = c["speedup"]
            cnt = c["counts"]
            v.append("computation: matrix-law time per step / scalar-law time per step = "
                     + ", ".join(f"{r:.2f} at P={n}" for n, r in zip(cnt, sp))
                     + f" (device {c['config']['device']}, batch {c['config']['batch']})")
            fl = c["flops_per_step"]
            if np.all(np.isfinite(fl)):
                v.append("XLA flop estimate per step, matrix / scalar law = "
                         + ", ".join(f"{b / a:.2f} at P={n}" for n, a, b in zip(cnt, fl[0], fl[1]))
                         + " (deterministic; wall times on a shared CPU are noisy)")
            v.append("adaptive state: 1 number (scalar law) vs 3P numbers (matrix law), "
                     + f"{int(3 * cnt[-1])} at P={cnt[-1]}")
        a = self.amplitude
        if a is not None:
            t = a["table"]
            v.append(f"amplitude, paper's case: max psi_hat = {t['psi_hat_max'][0]:.3g}, max ||W_hat||_F = "
                     f"{t['W_max'][0]:.3g}; ultimate ||e1||: scalar {t['ultimate_e1_scalar'][0]:.3g} m, "
                     f"matrix {t['ultimate_e1_matrix'][0]:.3g} m")
            if a["psi_smaller"] is not None:
                v.append("amplitude across samples: max psi_hat < max ||W_hat|| in "
                         + stats.describe_rate(a["psi_smaller"], "samples")
                         + "; like-for-like sqrt(max psi_hat) < max ||W_hat|| in "
                         + stats.describe_rate(a["sqrt_psi_smaller"], "samples"))
        act = self.activity
        if act is not None:
            i1 = int(np.argmin(np.abs(act["widths"] - 1.0)))
            v.append(f"NN activity, paper's case (width {act['widths'][i1]:g}, centres "
                     f"[{act['placements'][0][0]:g}, {act['placements'][0][1]:g}]): peak gamma psi_hat ||varpi||^2 / "
                     f"kappa2 = {act['nn_peak_rel'][i1, 0, 0]:.3g}, time-average {act['nn_mean_rel'][i1, 0, 0]:.3g}")
            best = np.unravel_index(np.nanargmax(np.nanmedian(act["nn_mean_rel"], axis=-1)), act["nn_mean_rel"].shape[:2])
            v.append(f"NN activity is largest (median over samples of the time-average "
                     f"{np.nanmedian(act['nn_mean_rel'][best]):.3g}) at width {act['widths'][best[0]]:g}, centres "
                     f"[{act['placements'][best[1]][0]:g}, {act['placements'][best[1]][1]:g}]")
        return v

    def summary(self) -> dict:
        def js(x):
            if isinstance(x, dict):
                return {k: js(v) for k, v in x.items() if k not in ("paper",)}
            if isinstance(x, np.ndarray):
                return np.where(np.isfinite(x), x, np.nan).tolist() if x.dtype.kind == "f" else x.tolist()
            if isinstance(x, (tuple, list)):
                return [js(v) for v in x]
            if isinstance(x, (np.floating, np.integer, np.bool_)):
                return x.item()
            return x

        return {"computation": js(self.computation), "amplitude": js(self.amplitude),
                "activity": js(self.activity), "verdicts": self.verdicts()}


def run_claims(*, counts=(16, 64, 256, 1024, 4096), n_steps_timing: int = 2000, repeats: int = 5,
               timing_batch: int = 1, n_samples: int = 64, seed: int = 0, t_final: float = 20.0, dt: float = 1e-3,
               widths=(0.5, 1.0, 2.0, 4.0, 8.0), placements=((-9.0, 9.0), (-3.0, 3.0), (-20.0, 20.0), (-5.0, 5.0)),
               activity_samples: int = 32, parts=("computation", "amplitude", "activity"),
               progress=None) -> ClaimsResult:
    """All three claim checks (any subset via `parts`). progress: a line on stderr per part
    (None, default: when stderr is a terminal; True forced; False off; quavjax.mc.progress)."""
    progress_enabled(progress)
    for p in parts:
        if p not in ("computation", "amplitude", "activity"):
            raise ValueError(f"parts: unknown part {p!r}; allowed computation, amplitude, activity")
    comp = measure_computation(counts, n_steps=n_steps_timing, repeats=repeats, batch=timing_batch,
                               progress=progress) if "computation" in parts else None
    amp = measure_amplitude(n_samples, seed, t_final=t_final, dt=dt, progress=progress) \
        if "amplitude" in parts else None
    act = measure_activity(widths, placements, n_samples=activity_samples, seed=seed, t_final=t_final, dt=dt,
                           progress=progress) if "activity" in parts else None
    return ClaimsResult(comp, amp, act)
