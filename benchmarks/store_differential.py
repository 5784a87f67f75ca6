"""Differential test of the values written to memory once (integrate.stored) against the same loop
without the store: no answer may change beyond rounding. Two sites (--site):

- plant (default): the attitude angles, once per evaluation (sim.signals_and_rate passes the store
  to the plant, which applies it to the full model's Euler read-out and to (4.1)'s attitude
  command); the full model's rows;
- gusts: the gust sinusoids of each step (disturbance._frame); the fixed-step RK4 rows with gusts
  (the shared-step dopri5 evaluates the gust from t, without frames).

    python benchmarks/store_differential.py               # the covering and CI rows of the full model
    python benchmarks/store_differential.py --full        # every full-model configuration (44 rows)
    python benchmarks/store_differential.py --site gusts  # the covering and CI rows with gusts and RK4
    python benchmarks/store_differential.py --only dopri5 --json out.json

The store is the identity on every value (a conditional whose taken branch returns its operand);
what it changes is XLA's fusion on the CPU (each arctan2, or each step's sines, computed once, in
vectorised code, not inlined into every fusion that reads it), and so, possibly, the rounding of
the code around it. The other models pass the plant's store to nothing the rate reads (the
intermediary and ideal_attitude models' angles are signals only), so their rows are not run for
that site. Batches, tolerances and rounding envelope as benchmarks/differential.py's, scored by
basis_differential.compare, both runs in this one process (the reference run gets the identity
at the site instead).
"""

from __future__ import annotations

import contextlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


SITES = {  # site -> (the module whose `stored` is swapped, the configurations it can change)
    "plant": ("sim", lambda c: c["model"] == "full"),
    "gusts": ("disturbance", lambda c: c["disturbance"] == "gusts" and c["integrator"] != "dopri5"),
}


def not_stored(site="plant"):
    """A context manager: the site's store replaced by the identity (the loop before the store)."""
    import importlib

    module = importlib.import_module(f"quavjax.{SITES[site][0]}")

    @contextlib.contextmanager
    def swap():
        saved = module.stored
        module.stored = lambda t, tree: tree
        try:
            yield
        finally:
            module.stored = saved

    return swap()


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    site = "plant"
    if "--site" in argv:  # this script's own option; the rest is basis_differential.cli's
        i = argv.index("--site")
        site = argv[i + 1]
        del argv[i:i + 2]
    if site not in SITES:
        raise SystemExit(f"--site must be one of {list(SITES)}, got {site!r}")
    sys.path.insert(0, HERE)
    import basis_differential as B

    compare = B.swapped(lambda: not_stored(site), ("stored", "inline"))
    keep = SITES[site][1]
    return B.cli(argv, __doc__, lambda configs: [c for c in configs if keep(c)], compare,
                 what=f"configurations the {site} store can change")


if __name__ == "__main__":
    sys.exit(main())
