"""Analyses on top of the simulator and the Monte Carlo engine; each returns plain tables
and has a report section in ``quavjax.report.<topic>``."""

from .bounds import run_bound_check
from .claims import run_claims
from .gains import run_gain_conditions, run_gain_study
from .paper import run_paper
from .sensitivity import run_sensitivity
from .tuning import run_tuning
from .worstcase import run_worst_case

__all__ = [
    "run_bound_check",
    "run_claims",
    "run_gain_conditions",
    "run_gain_study",
    "run_paper",
    "run_sensitivity",
    "run_tuning",
    "run_worst_case",
]
