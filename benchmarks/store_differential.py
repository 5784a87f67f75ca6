"""Differential test of the attitude angles written to memory once per evaluation (sim.signals_and_rate
passes integrate.stored to the plant, which applies it to the full model's Euler read-out and to
(4.1)'s attitude command) against the same loop without it: no answer may change beyond rounding.

    python benchmarks/store_differential.py               # the covering and CI rows of the full model
    python benchmarks/store_differential.py --full        # every full-model configuration (44 rows)
    python benchmarks/store_differential.py --only dopri5 --json out.json

The store is the identity on every value (a conditional whose taken branch returns its operand);
what it changes is XLA's fusion on the CPU (each arctan2 computed once, in vectorised code, not
inlined into every fusion that reads it), and so, possibly, the rounding of the code around it.
The other models pass it to nothing the rate reads (the intermediary and ideal_attitude models'
angles are signals only), so their rows are not run. Batches, tolerances and rounding envelope as
benchmarks/differential.py's, scored by basis_differential.compare, both runs in this one process
(the reference run gives the plant the identity instead).
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


@contextlib.contextmanager
def not_stored():
    """sim.signals_and_rate's store replaced by the identity (the loop before the store)."""
    from quavjax import sim

    saved = sim.stored
    sim.stored = lambda t, tree: tree
    try:
        yield
    finally:
        sim.stored = saved


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(not_stored, ("stored", "inline"))
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["model"] == "full"], compare,
                 what="full-model configurations")


if __name__ == "__main__":
    sys.exit(main())
