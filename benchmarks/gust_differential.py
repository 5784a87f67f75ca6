"""Differential test of the gusts' fast path: the Monte Carlo loop's gusts (disturbance.sine in
float32, each sinusoid once per step, t_k + dt/2 from the half-angle identity) against the
definition evaluated at every RK4 stage with XLA's own sin (disturbance.gust from t, jnp.sin), for
every configuration with gusts: no answer may change beyond rounding.

    python benchmarks/gust_differential.py              # the covering and CI rows with gusts, N = 64
    python benchmarks/gust_differential.py --full       # every configuration with gusts (36 rows)
    python benchmarks/gust_differential.py --only full-scalar-rk4 --json out.json

The batches, tolerances and rounding envelope are benchmarks/differential.py's, scored by
basis_differential.compare, both runs in this one process: the reference run replaces
disturbance.prepare by "no fast path" (the loop then evaluates gust() and measure() from t at each
stage, as simulate does) and disturbance.sine by jnp.sin. Where the two disagree beyond the
tolerances, the fast-path run is repeated with every continuous input perturbed by a few ulps; a
sample whose answer moves under that perturbation, or whose reference answer lies inside the range
the perturbed runs span, is rounding-sensitive (explained). Any other difference fails the
configuration (exit status 1). The dopri5 rows evaluate gust() from t in both runs (the adaptive
loop has no fast path): there only the sine differs.
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


@contextlib.contextmanager
def definitions():
    """The disturbances from their definitions at every stage, with jnp.sin."""
    import jax.numpy as jnp

    from quavjax import disturbance as dist

    saved = dist.prepare, dist.sine
    dist.prepare = lambda *a, **kw: None
    dist.sine = jnp.sin
    try:
        yield
    finally:
        dist.prepare, dist.sine = saved


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(definitions, ("fast", "definition"))
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["disturbance"] == "gusts"], compare,
                 what="configurations with gusts")


if __name__ == "__main__":
    sys.exit(main())
