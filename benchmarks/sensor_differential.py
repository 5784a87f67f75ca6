"""Differential tests of the delay sensor's code: the (2,2) Pade states and the measurement as
quavjax computes them (disturbance.Sensor, disturbance._pade: pairs (p (3,), v (3,)), the delayed
measurement y = u - delay dx with no select) against a reference formula run in the same process:
no answer may change beyond rounding.

    python benchmarks/sensor_differential.py               # the covering and CI rows with a delay
    python benchmarks/sensor_differential.py --full        # every configuration with a delay
    python benchmarks/sensor_differential.py --reference concatenated --only dopri5 --json out.json

--reference select (the default): the same pairs with y = where(delay > 0, u - delay dx, u), the
formula before 2026-12-25. Exact in real and in floating-point arithmetic alike (at delay = 0 the
gains are 0, dx stays 0 and u - 0 * 0 = u); what the select changed is XLA's fusion on the CPU.
--reference concatenated: the same equations on one concatenated (6,) vector sliced back into p
and v, with the select (the layout before 2026-12-21).
The arithmetic per channel is the same either way; what changes is XLA's fusion on the CPU, and
so, possibly, the rounding of the code around it. Batches, tolerances and rounding envelope as
benchmarks/differential.py's, scored by basis_differential.compare, both runs in this one process.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _swap(init_sensor, pade):
    """A context manager: disturbance.init_sensor and _pade replaced by these two."""
    from quavjax import disturbance as D

    @contextlib.contextmanager
    def swap():
        saved = D.init_sensor, D._pade
        D.init_sensor, D._pade = init_sensor, pade
        try:
            yield
        finally:
            D.init_sensor, D._pade = saved

    return swap()


def select():
    """A context manager: the delayed measurement through a select, as before 2026-12-25."""
    import jax.numpy as jnp

    from quavjax import disturbance as D

    pade_now = D._pade  # quavjax's own, saved before the swap

    def pade(u, s, delay, gains=None):  # y = where(delay > 0, u - delay dx, u), the rates as quavjax's
        y, ds = pade_now(u, s, delay, gains)
        return tuple(jnp.where(delay > 0, yi, ui) for yi, ui in zip(y, u)), ds

    return _swap(D.init_sensor, pade)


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

    return _swap(init_sensor, pade)


REFERENCES = {"select": select, "concatenated": concatenated}


def main(argv=None):
    sys.path.insert(0, HERE)
    import basis_differential as B

    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--reference", choices=sorted(REFERENCES), default="select")
    ns, rest = ap.parse_known_args(argv)
    print(f"reference: {ns.reference}", flush=True)
    compare = B.swapped(REFERENCES[ns.reference], ("quavjax", ns.reference))
    return B.cli(rest, __doc__, lambda configs: [c for c in configs if c["disturbance"] == "delay"], compare,
                 what="configurations with a measurement delay")


if __name__ == "__main__":
    sys.exit(main())
