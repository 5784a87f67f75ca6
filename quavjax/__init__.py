"""quavjax: a JAX-vectorised Monte Carlo robustness analyser for the adaptive NN
backstepping position controller of a quadrotor (AIMS Mathematics 8(7), 2023).

One run: ``simulate(paper_params())``. Many: ``simulate_batch(sample(spec, n, seed))``.
Analyses (bound checks, gain conditions, claims, worst case, tuning, sensitivity) live in
``quavjax.analysis``; reports in ``quavjax.report``; the Hydra app in ``quavjax.app``.

Importing quavjax applies its CPU settings (quavjax._xla: XLA's ynn fusion off, one CPU device
per core) if no JAX backend exists yet and the user has not set them; ``QUAVJAX_XLA=0`` opts out.
"""

from . import _xla

_xla.configure()  # quavjax's CPU settings (its XLA flags, a device per core) if JAX has not started

from . import stats  # noqa: E402
from .basis import Basis, grid_basis, make_basis, paper_basis  # noqa: E402
from .mc import Results, UncertaintySpec, load_results, sample, simulate_batch, summary  # noqa: E402
from .params import Params, paper_params  # noqa: E402
from .reference import make_reference  # noqa: E402
from .kernel import Trajectory, simulate  # noqa: E402
from .options import RK4, ClosedLoop, Dopri5, Output  # noqa: E402
from .runner import Runner  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "Basis",
    "ClosedLoop",
    "Dopri5",
    "Output",
    "Params",
    "RK4",
    "Results",
    "Runner",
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
