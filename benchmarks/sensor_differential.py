"""Differential test of the delay sensor's layout: the (2,2) Pade states and the measurement kept
as pairs (p (3,), v (3,)) (disturbance.Sensor, disturbance._pade) against the same equations on
one concatenated (6,) vector sliced back into p and v (the layout before, held here as the
reference): no answer may change beyond rounding.

    python benchmarks/sensor_differential.py               # the covering and CI rows with a delay
    python benchmarks/sensor_differential.py --full        # every configuration with a delay
    python benchmarks/sensor_differential.py --only dopri5 --json out.json

The arithmetic per channel is the same; what the layout changes is XLA's fusion on the CPU (no
(B, 6) concatenation and slices in the time loop), and so, possibly, the rounding of the code
around it. Batches, tolerances and rounding envelope as benchmarks/differential.py's, scored by
basis_differential.compare, both runs in this one process (the reference run gets the
concatenated layout).
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def concatenated():
    """A context manager: the delay sensor on one (6,) vector, as before the pair layout."""
    import jax.numpy as jnp

    from quavjax import disturbance as D

    def init_sensor(params):
        u = jnp.concatenate([params.p0, params.v0])
        return D.Sensor(u, jnp.zeros_like(u))

    def pade(u, s, delay, gains=None):  # u: the (p, v) pair measure() passes
        a, b = D._pade_gains(delay) if gains is None else gains
        u = jnp.concatenate(u)
        ddx = a * (u - s.x) - b * s.dx
        y = jnp.where(delay > 0, u - delay * s.dx, u)
        return (y[:3], y[3:]), D.Sensor(s.dx, ddx)

    @contextlib.contextmanager
    def swap():
        saved = D.init_sensor, D._pade
        D.init_sensor, D._pade = init_sensor, pade
        try:
            yield
        finally:
            D.init_sensor, D._pade = saved

    return swap()


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(concatenated, ("pairs", "concatenated"))
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["disturbance"] == "delay"], compare,
                 what="configurations with a measurement delay")


if __name__ == "__main__":
    sys.exit(main())
