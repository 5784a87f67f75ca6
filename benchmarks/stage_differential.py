"""Differential test of Dopri5's stage layout: the stages written out, each stage rate stored
(integrate.dopri5_step, what the intermediary and ideal_attitude models run) against the stage
loop over a stacked buffer of the k's (dopri5_step(loop=True), what ran before, held here as
the reference): no answer may change beyond rounding.

    python benchmarks/stage_differential.py               # the covering and CI rows with dopri5
    python benchmarks/stage_differential.py --full        # every configuration with dopri5
    python benchmarks/stage_differential.py --only ideal --json out.json

The tableau, the error estimate and the dense output are the same; the layout changes XLA's
fusion (and FMA contraction) on the CPU, so the rounding, and through the shared step's
accept / reject decisions the step sequence. The full model runs the loop either way
(plant.loop_stages), so its rows are left out. Batches, tolerances and
rounding envelope as benchmarks/differential.py's, scored by basis_differential.compare, both
runs in this one process.
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def looped():
    """A context manager: every plant's Dopri5 stages as the loop (the layout before)."""
    from quavjax import sim

    @contextlib.contextmanager
    def swap():
        saved = {name: pl.loop_stages for name, pl in sim.PLANTS.items()}
        for pl in sim.PLANTS.values():
            type(pl).loop_stages = True
        try:
            yield
        finally:
            for name, pl in sim.PLANTS.items():
                type(pl).loop_stages = saved[name]

    return swap()


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(looped, ("written_out", "loop"))
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["integrator"] == "dopri5" and c["model"] != "full"], compare,
                 what="configurations with dopri5 (intermediary, ideal_attitude)")


if __name__ == "__main__":
    sys.exit(main())
