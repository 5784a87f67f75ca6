"""quavjax: a JAX-vectorised Monte Carlo robustness analyser for the adaptive NN
backstepping position controller of a quadrotor (AIMS Mathematics 8(7), 2023).

One run: ``simulate(paper_params())``. Many: ``simulate_batch(sample(spec, n, seed))``.
Analyses (bound checks, gain conditions, claims, worst case, tuning, sensitivity) live in
``quavjax.analysis``; reports in ``quavjax.report``; the Hydra app in ``quavjax.app``.
"""

from . import stats
from .basis import Basis, grid_basis, make_basis, paper_basis
from .mc import Results, UncertaintySpec, load_results, sample, simulate_batch, summary
from .params import Params, paper_params
from .reference import make_reference
from .sim import Trajectory, simulate

__version__ = "0.1.0"

__all__ = [
    "Basis",
    "Params",
    "Results",
    "Trajectory",
    "UncertaintySpec",
    "grid_basis",
    "load_results",
    "make_basis",
    "make_reference",
    "paper_basis",
    "paper_params",
    "sample",
    "simulate",
    "simulate_batch",
    "stats",
    "summary",
]
