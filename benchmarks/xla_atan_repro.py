"""Minimal reproducer: --xla_cpu_prefer_vector_width=512 miscompiles jnp.arctan (jaxlib 0.10.2, AVX-512 CPU).

    python benchmarks/xla_atan_repro.py          # one row per XLA setting, each in a fresh process

jnp.arctan lowers to HLO atan2(x, broadcast(1)); XLA CPU emits it as a call to its intrinsic
``xla.atan.v16f32`` (``v8f64`` in float64). With 512-bit vectors preferred, the fused kernel passes
the <16 x float> argument in a register while the intrinsic, compiled for a target without
AVX-512, declares it ``ptr byval(<16 x float>)``: it reads memory through whatever pointer the
register holds. The result is wrong for 7 of every 8 elements of an array of >= 64 elements and
differs from call to call (see the LLVM IR: XLA_FLAGS=--xla_dump_to=DIR, *ir-with-opt.ll).
Every other elementwise op tried (sin ... erf, atan2 of two arrays) is inlined and correct.

tests/test_xla_settings.py runs ``probe`` under every setting quavjax may choose: a fault of
this kind coming back under those settings fails CI.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

SETTINGS = {
    "none": "",
    "quavjax (ynn off)": "--xla_cpu_experimental_ynn_fusion_type=",
    "512-bit vectors": "--xla_cpu_prefer_vector_width=512",
}


def probe(sizes=(16, 64, 1000, 4096)) -> dict:
    """Max |jnp.arctan(x) - numpy arctan(x)| (and the same for arctan composed in a fusion) per
    dtype and size, and whether two identical calls agree, in this process's XLA settings."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    out = {}
    rng = np.random.default_rng(0)
    for dt in ("float32", "float64"):
        for n in sizes:
            x = rng.uniform(-50, 50, n).astype(dt)
            for name, f, ref in (("arctan", jnp.arctan, np.arctan(x.astype(np.float64))),
                                 ("sin(arctan(x/2))", lambda v: jnp.sin(jnp.arctan(v / 2)),
                                  np.sin(np.arctan(x.astype(np.float64) / 2)))):
                g = jax.jit(f)
                a, b = np.asarray(g(x)), np.asarray(g(x))
                out[f"{name} {dt} n={n}"] = {"max_err": float(np.max(np.abs(a - ref))),
                                             "repeatable": bool(np.array_equal(a, b, equal_nan=True))}
    return out


def run(flags: str) -> dict:
    """probe() in a fresh process with XLA_FLAGS=flags (quavjax not imported: nothing else set)."""
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    code = f"import sys, json; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); " \
           "import xla_atan_repro as r; print(json.dumps(r.probe()))"
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    if p.returncode:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    import jax

    print(f"jax {jax.__version__}; one fresh process per setting; max |error| of arctan against NumPy")
    for name, flags in SETTINGS.items():
        res = run(flags)
        worst = max(res.items(), key=lambda kv: kv[1]["max_err"])
        bad = sum(v["max_err"] > 1e-5 for v in res.values())
        rep = all(v["repeatable"] for v in res.values())
        print(f"{name:20s} XLA_FLAGS={flags!r:45s} wrong cases {bad}/{len(res)}, worst {worst[1]['max_err']:.3g} "
              f"({worst[0]}), repeatable {rep}")


if __name__ == "__main__":
    main()
