"""What one elementwise op costs XLA CPU per layout: a block's (B, 3) array (the vmapped loop's
layout: a sample per row, its 3 components in a row) against the same numbers as (3, B) (the
components first, the samples contiguous) and flat (3 B,), and a row padded to 4 components.

    python benchmarks/layout_cost.py                    # B = 1024, 20,000 iterations per shape
    python benchmarks/layout_cost.py --flags="--xla_cpu_experimental_enable_tiling_propagation=true"

Each shape: a jitted fori_loop whose body is x <- x + y, y <- barrier(y * c) (two elementwise
ops on arrays of that shape, each a fusion of its own: the barrier stops XLA from merging the
iterations), timed warm, one CPU device, the API's XLA settings (import quavjax) plus --flags,
which are tried in a subprocess of their own each (XLA reads flags when its backend starts).
Printed: microseconds per iteration and the ratio to the (3, B) layout. Why it matters: the
closed loop's states (p, v, e1, e2, U, ...) are (B, 3) under vmap, and XLA CPU's fusion
emitter compiles a (B, 3) loop row by row (in the LLVM IR: a <3 x float> load widened to
<4 x float>, a stack temporary and a memcpy per row) where a (3, B) loop is 8-wide vectors;
a row of 4 (a power of two) does not take that path.
Writes benchmarks/results/layout-cost-<UTC stamp>.json and .md (--no-write: print only).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
SHAPES = ("B,3", "3,B", "3B", "B,4", "B,6", "6,B", "B")


def shape_of(name, b):
    return tuple(b if s == "B" else 3 * b if s == "3B" else int(s) for s in name.split(","))


def measure(b, iters, dtype):
    """{shape name: microseconds per iteration} in this process."""
    import time

    import quavjax  # noqa: F401  (its XLA settings)
    import jax
    import jax.numpy as jnp

    out = {}
    for name in SHAPES:
        shape = shape_of(name, b)
        x0 = jnp.ones(shape, dtype)
        y0 = jnp.full(shape, 1e-7, dtype)

        @jax.jit
        def loop(x, y):
            def body(i, c):
                x, y = c
                return x + y, jax.lax.optimization_barrier(y * 1.0000001)

            return jax.lax.fori_loop(0, iters, body, (x, y))

        jax.block_until_ready(loop(x0, y0))
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(loop(x0, y0))
            best = min(best, time.perf_counter() - t0)
        out[name] = 1e6 * best / iters
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--b", type=int, default=1024, help="samples per block (simulate_batch's default block: 1024)")
    ap.add_argument("--iters", type=int, default=20000)
    ap.add_argument("--x64", action="store_true", help="float64")
    ap.add_argument("--flags", action="append", default=[], help="extra XLA_FLAGS to compare (repeatable; write --flags=\"--xla_...\")")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--no-write", action="store_true", help="print only")
    ns = ap.parse_args(argv)
    if ns.b < 1 or ns.iters < 1:
        ap.error("--b and --iters must be >= 1")
    if ns.worker is not None:  # one setting, in this process
        import jax

        if ns.x64:
            jax.config.update("jax_enable_x64", True)
        print(json.dumps(measure(ns.b, ns.iters, "float64" if ns.x64 else "float32")))
        return 0
    sys.path.insert(0, HERE)
    import _rounds

    rows = {}
    for flags in [""] + ns.flags:
        env = {**os.environ, "JAX_NUM_CPU_DEVICES": "1"}
        if flags:
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
        cmd = [sys.executable, os.path.abspath(__file__), f"--worker={flags or '-'}", "--b", str(ns.b),
               "--iters", str(ns.iters)] + (["--x64"] if ns.x64 else [])
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
        if r.returncode:
            raise SystemExit(f"layout_cost: the run with flags {flags!r} failed:\n{r.stderr[-2000:]}")
        rows[flags or "(the API's settings)"] = json.loads(r.stdout.strip().splitlines()[-1])
    dtype = "float64" if ns.x64 else "float32"
    stamp = _rounds.stamp()
    lines = [f"# Layout cost, {stamp}\n",
             f"Two elementwise ops per iteration on one array shape, B = {ns.b}, {dtype}, {ns.iters} iterations, "
             f"one CPU device, the API's XLA settings plus the row's flags; min of 3 warm runs; "
             f"commit {_rounds.git('rev-parse', '--short', 'HEAD')}, {os.cpu_count()} CPUs.\n",
             "| XLA flags | " + " | ".join(f"({s}) [us]" for s in SHAPES) + " | (B,3) / (3,B) |",
             "|---" * (len(SHAPES) + 2) + "|"]
    for flags, us in rows.items():
        lines.append(f"| {flags} | " + " | ".join(f"{us[s]:.2f}" for s in SHAPES) + f" | {us['B,3'] / us['3,B']:.1f} |")
    text = "\n".join(lines)
    print(text)
    if not ns.no_write:
        _rounds.write("layout-cost", stamp, text, {"b": ns.b, "iters": ns.iters, "dtype": dtype, "rows": rows,
                                                    "commit": _rounds.git("rev-parse", "--short", "HEAD")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
