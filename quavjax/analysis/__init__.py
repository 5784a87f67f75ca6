"""Analyses on top of the simulator and the Monte Carlo engine; each returns plain tables
and has a report section in ``quavjax.report.<topic>``."""

from .bounds import BoundFit, run_bound_check
from .claims import run_claims
from .gains import Classify, GainDraws, run_gain_conditions, run_gain_study
from .paper import run_paper
from .sensitivity import Sobol, run_sensitivity
from .tuning import Training, run_tuning
from .worstcase import Search, run_worst_case

# each analysis' own option group (its fields are also taken by name)
__all__ = [
    "BoundFit",
    "Classify",
    "GainDraws",
    "Search",
    "Sobol",
    "Training",
    "run_bound_check",
    "run_claims",
    "run_gain_conditions",
    "run_gain_study",
    "run_paper",
    "run_sensitivity",
    "run_tuning",
    "run_worst_case",
]
