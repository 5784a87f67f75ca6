"""quavjax: a JAX-vectorised Monte Carlo robustness analyser for the adaptive NN
backstepping position controller of a quadrotor (AIMS Mathematics 8(7), 2023)."""

from .basis import Basis, grid_basis, make_basis, paper_basis
from .params import Params, paper_params
from .reference import make_reference
from .sim import Trajectory, simulate

__version__ = "0.1.0"

__all__ = [
    "Basis",
    "Params",
    "Trajectory",
    "grid_basis",
    "make_basis",
    "make_reference",
    "paper_basis",
    "paper_params",
    "simulate",
]
