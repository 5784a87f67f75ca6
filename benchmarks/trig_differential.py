"""Differential test of quavjax.trig's float32 arctan2 / arctan / arcsin (a reduction and Cephes'
atanf polynomial, written in jnp) against XLA's own jnp.arctan2 / jnp.arctan / jnp.arcsin, on every
float32 configuration of the full model (its Euler read-out, euler_of, and its attitude commands,
(4.1) in plant.attitude_from_U): no answer may change beyond rounding.

    python benchmarks/trig_differential.py               # the covering and CI rows it selects, N = 64
    python benchmarks/trig_differential.py --full        # every float32 full-model configuration (22 rows)
    python benchmarks/trig_differential.py --only rk4-none --json out.json

Float64 runs jnp's functions themselves (tests/test_trig.py), and the other models read these
angles only into signals no table column uses (the ideal_attitude model's force is
plant.commanded_body_z, without angles; benchmarks/attitude_differential.py), so their rows are not
run. The batches, tolerances and rounding envelope are benchmarks/differential.py's, scored by
basis_differential.compare, both runs in this one process: the reference run replaces the three
functions of quavjax.trig by jnp's. Where the two disagree beyond the tolerances the trig run is
repeated with every continuous input perturbed by a few ulps; a sample whose answer moves under
that perturbation, or whose reference answer lies inside the range the perturbed runs span, is
rounding-sensitive (explained). Any other difference fails the row (exit status 1).
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


@contextlib.contextmanager
def xla_inverse_trig():
    """quavjax.trig's arctan2, arctan and arcsin replaced by jnp's."""
    import jax.numpy as jnp

    from quavjax import trig

    saved = trig.arctan2, trig.arctan, trig.arcsin
    trig.arctan2, trig.arctan, trig.arcsin = jnp.arctan2, jnp.arctan, jnp.arcsin
    try:
        yield
    finally:
        trig.arctan2, trig.arctan, trig.arcsin = saved


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(xla_inverse_trig, ("trig", "xla"))
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if c["model"] == "full" and c["dtype"] == "float32"],
                 compare, what="float32 full-model configurations")


if __name__ == "__main__":
    sys.exit(main())
