"""Theorem 1 held against random closed loops: the bound check of quavjax.analysis.bounds on
N random draws of gains, damping, mass and initial conditions (float64).

    python benchmarks/bound_study.py 512 [OUTDIR]

Writes OUTDIR/summary.json (per Psi choice: rates with Clopper-Pearson intervals, ratios,
conservatism) and the report section's figures; prints the verdicts.
"""

import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from quavjax.analysis import bounds  # noqa: E402
from quavjax.params import broadcast_batch, paper_params  # noqa: E402
from quavjax.report import bounds as rep  # noqa: E402


def main(n: int = 512, out: str = "benchmarks/results/bound_study") -> None:
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(0)
    base = paper_params()
    batch = broadcast_batch(base, n).replace(
        kappa1=rng.uniform(0.3, 25, n), kappa2=rng.uniform(0.5, 20, n), K=rng.uniform(0, 1, (n, 3)),
        m=rng.uniform(0.3, 1.0, n), p0=np.asarray(base.p0) + rng.uniform(-1, 1, (n, 3)),
        v0=np.asarray(base.v0) + rng.uniform(-1, 1, (n, 3)))
    t0 = time.time()
    res = bounds.run_bound_check(batch, dt=2e-3, n_traces=3, min_c_steps=200)
    summary = res.summary()
    summary["wall_s"] = time.time() - t0
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, default=str)
    sec = rep.section(res, out)
    for v in sec.verdicts:
        print("-", v)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 512, *(sys.argv[2:3]))
