"""Differential test of the ideal_attitude model's closed form: the realised direction R(Theta) e3
read off U in sines and cosines (plant.commanded_body_z: no arctan, arcsin, sin or cos per step)
against the angles' route it replaced (the attitude (4.1) with the tilt limit, then body_z of those
angles), for every configuration of the ideal_attitude model, each without and with limits: no
answer may change beyond rounding.

    python benchmarks/attitude_differential.py            # the covering and CI rows of ideal_attitude
    python benchmarks/attitude_differential.py --full     # every ideal_attitude configuration (88 rows)
    python benchmarks/attitude_differential.py --only rk4-none-float32 --json out.json

Each configuration runs twice: as benchmarks/differential.py seeds it (no limits: (4.1) as printed),
and "+limits", the same batch with tilt_max ~ U[0.2, 1.2] rad, thrust_max = r m g with r ~ U[1.5, 4],
and uz_min = 0 on every other sample (-inf on the rest), so that both limits bind and the floor acts.
The batches, tolerances and rounding envelope are differential.py's, scored by
basis_differential.compare, both runs in this one process: the reference run replaces
IdealAttitude.realise by body_z(shape_command(U)). Where the two disagree beyond the tolerances the
closed-form run is repeated with every continuous input perturbed by a few ulps; a sample whose
answer moves under that perturbation, or whose reference answer lies inside the range the perturbed
runs span, is rounding-sensitive (explained). Any other difference fails the row (exit status 1).
The full model keeps its angles (its attitude loop tracks them) and is not affected.
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


@contextlib.contextmanager
def angles_route():
    """IdealAttitude.realise as it was: the angles of (4.1) with the tilt limit, then body_z."""
    from quavjax import plant

    saved = plant.IdealAttitude.realise

    def realise(self, U, plant_x, params, att_noise=None, store=None):
        att, up = plant.shape_command(U, params)
        return plant.body_z(att) * up / params.m, up, att, plant_x

    plant.IdealAttitude.realise = realise
    try:
        yield
    finally:
        plant.IdealAttitude.realise = saved


def with_limits(b, n, seed=0):
    """The batch of n samples with a tilt and a thrust limit that bind, and the floor uz_min = 0
    on every other sample."""
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(seed + 2)
    m, g = (np.broadcast_to(np.asarray(x, np.float64), (n,)) for x in (b.m, b.g))
    return b.replace(tilt_max=jnp.asarray(rng.uniform(0.2, 1.2, n)),
                     thrust_max=jnp.asarray(rng.uniform(1.5, 4.0, n) * m * g),
                     uz_min=jnp.asarray(np.where(np.arange(n) % 2 == 0, 0.0, -np.inf)))


def compare(c, n, t_final, dt):
    """One row (basis_differential.compare: the closed form against the angles), named with
    "+limits" where the limits are on."""
    sys.path.insert(0, HERE)
    import basis_differential as B

    row_of = B.swapped(angles_route, ("closed", "angles"), adjust=lambda c: with_limits if c.get("limits") else None)
    row = row_of(c, n, t_final, dt)
    if c.get("limits"):
        row["config"] += "+limits"
    return row


def rows_of(configs):
    """The ideal_attitude configurations, each without and with limits."""
    return [dict(c, limits=lim) for c in configs if c["model"] == "ideal_attitude" for lim in (False, True)]


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    return B.cli(argv, __doc__, rows_of, compare, what="ideal_attitude configurations")


if __name__ == "__main__":
    sys.exit(main())
