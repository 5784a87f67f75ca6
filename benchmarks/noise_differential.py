"""Differential test of the sensor noise's fast path: the Monte Carlo loop's noise (disturbance._frame:
the window of sensor samples carried between steps, moved once per sensor instant, interpolated and
scaled channel by channel once per step) against the definition evaluated at every RK4 stage
(disturbance.measure from t: unit_noise hashes and interpolates its two samples at each stage), for
every configuration with sensor noise: no answer may change beyond rounding.

    python benchmarks/noise_differential.py              # the covering and CI rows with noise, N = 64
    python benchmarks/noise_differential.py --full       # every configuration with noise (rk4 only)
    python benchmarks/noise_differential.py --only full-scalar-rk4 --json out.json

The reference run is gust_differential.py's (disturbance.prepare replaced by "no fast path"); the
batches, tolerances and rounding envelope are benchmarks/differential.py's, scored by
basis_differential.compare, both runs in this one process. Where the two disagree beyond the
tolerances, the fast-path run is repeated with every continuous input perturbed by a few ulps; a
sample whose answer moves under that perturbation, or whose reference answer lies inside the range
the perturbed runs span, is rounding-sensitive (explained). Any other difference fails the
configuration (exit status 1). The interpolation weight f = t / noise_period - floor(...) is
computed from the stage time either way; the fast path reads the stage times t_k + dt/2 and t_k + dt
as the loop forms them, so the two agree to the rounding of the interpolation.
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B
    import gust_differential as G

    compare = B.swapped(G.definitions, ("fast", "definition"))
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["disturbance"] == "noise"], compare,
                 what="configurations with sensor noise")


if __name__ == "__main__":
    sys.exit(main())
