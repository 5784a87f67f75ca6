"""A Monte Carlo asked for an accuracy (integrator.tol) gets a dt that meets it, checked after
the run against DOP853 and reported in the results and the report."""

import json

from quavjax.app import compose
from quavjax.app.cli import run_experiment


def test_tolerance_chooses_dt_and_the_achieved_error_is_reported(tmp_path):
    tol = 1e-3
    cfg = compose(["experiment=robustness", "mc.n_samples=16", "mc.save_traces=2", "mc.worst_traces=0",
                   "mc.check_accuracy=4", "integrator.t_final=2.0", f"integrator.tol={tol}",
                   "jax.cache=false", "progress=false"])
    run_experiment(cfg, str(tmp_path))
    md = json.loads((tmp_path / "mc_results.json").read_text())
    choice, acc = md["meta"]["dt_choice"], md["accuracy"]
    assert choice["tol"] == tol and choice["est_error"] <= tol
    assert md["config"]["dt"] == choice["dt"] != 5e-3  # integrator.dt was not used
    assert 0 < acc["max_pos_error"] <= tol and len(acc["indices"]) == 4
    assert "Accuracy measured after the run" in (tmp_path / "report.md").read_text()
