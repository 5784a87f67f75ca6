"""Differential test of the RK4 scan unroll (quavjax.RK4(unroll=k): the loop body holds k steps)
against unroll=1: no answer may change beyond rounding.

    python benchmarks/unroll_differential.py             # unroll 2, the covering and CI rows with RK4
    python benchmarks/unroll_differential.py --unroll 3 --full   # every RK4 configuration
    python benchmarks/unroll_differential.py --only full --json out.json

The unroll changes no arithmetic: each step is the same operations on the same values. What it
changes is XLA's program (two steps per loop iteration: fusion across the step boundary, fewer
loop iterations and buffer copies), and so, possibly, the rounding of the code around them. The
dopri5 rows are not run (the shared-step solver has no unroll). Batches, tolerances and rounding
envelope as benchmarks/differential.py's, scored by basis_differential.compare, both runs in this
one process: every solver made without an unroll gets k (``default_unroll(k)``), the reference
run 1.
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


@contextlib.contextmanager
def default_unroll(k: int):
    """quavjax.RK4's default unroll set to k (what simulate_batch(..., unroll=k) asks for)."""
    from quavjax import options

    init = options.RK4.__init__
    saved = init.__defaults__
    names = init.__code__.co_varnames[1:init.__code__.co_argcount]  # (dt, compensated, unroll)
    defaults = dict(zip(names[len(names) - len(saved):], saved))
    init.__defaults__ = tuple({**defaults, "unroll": k}.values())
    try:
        yield
    finally:
        init.__defaults__ = saved


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    k = 2
    if "--unroll" in argv:  # this script's own option; the rest is basis_differential.cli's
        i = argv.index("--unroll")
        k = int(argv[i + 1])
        del argv[i:i + 2]
    if k < 2:
        raise SystemExit(f"--unroll must be an int >= 2, got {k}")
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(lambda: default_unroll(1), (f"unroll{k}", "unroll1"))
    with default_unroll(k):
        return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["integrator"] != "dopri5"], compare,
                     what=f"fixed-step RK4 configurations (unroll {k} against 1)")


if __name__ == "__main__":
    sys.exit(main())
