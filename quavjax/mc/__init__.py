"""Monte Carlo engine: uncertainty specs, sampling designs, ``simulate_batch`` with streaming
metrics (chunked, sharded over local devices, resumable), result tables and summaries."""

from .accuracy import TightSolve, check_accuracy, choose_dt
from .engine import run, simulate_batch
from .status import STATUS_NAMES
from .metrics import Ctx, Metric, default_metrics
from .results import Results, column_stats, column_unit, format_summary, load_results, summary
from .sampling import sample
from .spec import Dist, FieldSpec, UncertaintySpec

__all__ = [
    "Ctx",
    "Dist",
    "FieldSpec",
    "Metric",
    "Results",
    "STATUS_NAMES",
    "UncertaintySpec",
    "TightSolve",
    "check_accuracy",
    "choose_dt",
    "column_stats",
    "column_unit",
    "default_metrics",
    "format_summary",
    "load_results",
    "run",
    "sample",
    "simulate_batch",
    "summary",
]
