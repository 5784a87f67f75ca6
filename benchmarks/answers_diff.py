"""Before / after evidence for a refactor: do two source trees give the same answers?

    PYTHONPATH=OLD_TREE python benchmarks/answers_diff.py save old.npz
    PYTHONPATH=NEW_TREE python benchmarks/answers_diff.py compare old.npz [new.npz]

Runs six simulate_batch configurations (the paper's workload; ideal_attitude with gusts; the
full model with sensor noise; ideal_attitude with a delay, Kahan-compensated; dopri5; the matrix
law; N = 64, two saved and one worst trace each), simulate on two models and the analyses'
objective with its gradient on two models, and saves every column. ``compare`` prints the
tables' and traces' columns that are not bitwise equal (with their largest relative difference
and whether the NaN pattern is the same) and, for simulate / objective / gradient, the largest
difference relative to the column's largest value. Used for the one-kernel refactor (issue 11).

``--x64`` (after the file names) runs the same in float64 (jax_enable_x64): a change that moves
float32 columns by rounding should move the float64 ones by float64 rounding only.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np
import jax
import jax.numpy as jnp

import quavjax as qj
from quavjax.analysis import objective as ob
from quavjax.params import field_names, paper_params
from workload import params_batch


def configs():
    n = 64
    pb = params_batch(n, seed=3)
    seeds = jnp.arange(n) * 1.0
    gust = pb.replace(gust_std=jnp.full((n, 3), 0.3), gust_omega=jnp.full((n,), 2.0), dist_seed=seeds)
    noise = pb.replace(noise_p=jnp.full((n, 3), 0.01), noise_v=jnp.full((n, 3), 0.02), dist_seed=seeds)
    delay = pb.replace(delay=jnp.full((n,), 0.02))
    return {
        "paper": (pb, dict(t_final=5.0, dt=1e-3)),
        "ideal_gust": (gust, dict(t_final=5.0, dt=1e-3, model="ideal_attitude")),
        "full_noise": (noise, dict(t_final=2.0, dt=1e-3, model="full")),
        "delay_comp": (delay, dict(t_final=2.0, dt=1e-3, model="ideal_attitude", compensated=True)),
        "dopri5": (pb, dict(t_final=5.0, dt=0.01, integrator="dopri5", rtol=1e-5)),
        "matrix": (pb, dict(t_final=3.0, dt=1e-3, law="matrix")),
    }


def run() -> dict:
    out = {}
    for name, (pb, kw) in configs().items():
        r = qj.simulate_batch(pb, save_traces=[0, 5], worst_traces=1, progress=False, **kw)
        for k, v in r.table.items():
            out[f"tab/{name}/{k}"] = np.asarray(v)
        for k, v in dict(r.traces or {}).items():
            if np.asarray(v).dtype != object:
                out[f"trace/{name}/{k}"] = np.asarray(v)
    p = paper_params()
    for model in ("intermediary", "full"):
        tr = qj.simulate(p, t_final=2.0, dt=1e-3, save_every=10, model=model)
        for k, v in tr._asdict().items():
            if v is not None and k != "inner":
                out[f"sim/{model}/{k}"] = np.asarray(v)
    for model in ("intermediary", "full"):
        cfg = ob.SimConfig(t_final=2.0, dt=1e-2, model=model)
        ctx = ob.make_context(sup_eps=0.5, thrust_limit=8.0, tilt_limit=0.5)
        for k, v in ob.batch_metrics(params_batch(8, seed=1), ctx, cfg)._asdict().items():
            out[f"obj/{model}/{k}"] = np.asarray(v)
        g = jax.grad(lambda q: ob.cost(ob.metrics(q, ctx, cfg), ob.make_weights()))(p.as_arrays())
        for f in field_names():
            out[f"grad/{model}/{f}"] = np.asarray(getattr(g, f))
    return out


def _save(path, out):
    np.savez(path, **{k.replace("/", "|"): v for k, v in out.items()})


def compare(base: dict, out: dict) -> int:
    bad = 0
    for k in sorted(set(base) | set(out)):
        if k not in base or k not in out:
            print("MISSING", k, "in old:", k in base, "in new:", k in out)
            bad += 1
            continue
        a, b = base[k], out[k]
        if a.shape != b.shape:
            print("SHAPE", k, a.shape, b.shape)
            bad += 1
            continue
        num = a.dtype.kind in "fc"
        if np.array_equal(a, b, equal_nan=num):
            continue
        af, bf = (a.astype(float), b.astype(float)) if num else (None, None)
        if k.startswith(("tab/", "trace/")):
            extra = ""
            if num:
                fin = np.isfinite(af) & np.isfinite(bf)
                rel = np.abs(af - bf)[fin] / np.maximum(np.abs(af[fin]), 1e-30)
                extra = (f" max rel {rel.max() if rel.size else 0:.3g}, "
                         f"NaN pattern same: {np.array_equal(np.isnan(af), np.isnan(bf))}")
            print("DIFF", k + extra)
            bad += 1
        elif num:
            d = np.nanmax(np.abs(af - bf)) / max(np.nanmax(np.abs(af)), 1e-30) if af.size else 0.0
            print(f"max|diff|/max|old| {k}: {d:.3g}")
    print("table / trace columns not bitwise equal (or missing):", bad, "of", len(out))
    return bad


if __name__ == "__main__":
    if "--x64" in sys.argv:
        sys.argv.remove("--x64")
        jax.config.update("jax_enable_x64", True)
    mode, path = sys.argv[1], sys.argv[2]
    result = run()
    if mode == "save":
        _save(path, result)
        print("saved", len(result), "columns")
    else:
        if len(sys.argv) > 3:
            _save(sys.argv[3], result)
        compare({k.replace("|", "/"): v for k, v in np.load(path).items()}, result)
