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


def test_adaptive_integrator_from_the_command_line(tmp_path):
    """integrator=dopri5: the Monte Carlo runs the shared-step solver, its achieved error is checked
    with the same solver, and the other analyses refuse it with a clear message."""
    import pytest

    from quavjax.app.schema import ConfigError, validate

    cfg = compose(["experiment=robustness", "mc.n_samples=16", "mc.save_traces=2", "mc.worst_traces=0",
                   "mc.check_accuracy=4", "integrator=dopri5", "integrator.t_final=2.0", "integrator.rtol=1e-6",
                   "jax.cache=false", "progress=false"])
    run_experiment(cfg, str(tmp_path / "mc"))
    md = json.loads((tmp_path / "mc" / "mc_results.json").read_text())
    assert md["config"]["integrator"] == "dopri5" and md["config"]["rtol"] == 1e-6 and md["config"]["dt"] == 0.01
    assert 0 < md["accuracy"]["max_pos_error"] < 1e-4
    with pytest.raises(ConfigError, match="integrator.tol"):
        validate(compose(["experiment=robustness", "integrator=dopri5", "integrator.tol=1e-4"]))
    with pytest.raises(ConfigError, match="rtol"):
        validate(compose(["experiment=robustness", "integrator=dopri5", "integrator.rtol=0"]))
    with pytest.raises(ConfigError, match="Monte Carlo run"):
        run_experiment(compose(["integrator=dopri5", "jax.cache=false", "progress=false"]), str(tmp_path / "paper"))


def test_stiffness_groups_from_the_command_line(tmp_path):
    """integrator.group_by=stiffness: the run's blocks are of like stiffness, the accuracy check
    solves each checked sample in its block of the run, and the report says how it ran."""
    import pytest

    from quavjax.app.schema import ConfigError, validate

    cfg = compose(["experiment=robustness", "mc.n_samples=24", "mc.save_traces=2", "mc.worst_traces=0",
                   "mc.check_accuracy=4", "integrator=dopri5", "integrator.group_by=stiffness",
                   "integrator.t_final=2.0", "integrator.rtol=1e-6", "jax.cache=false", "progress=false"])
    run_experiment(cfg, str(tmp_path / "mc"))
    md = json.loads((tmp_path / "mc" / "mc_results.json").read_text())
    assert md["config"]["group_by"] == "stiffness"
    assert 0 < md["accuracy"]["max_pos_error"] < 1e-4 and md["accuracy"]["steps"]["blocks"] >= 1
    text = (tmp_path / "mc" / "report.md").read_text()
    assert f"one per block of {md['config']['block_size']} samples of like stiffness" in text
    assert "the metric grid dt = 0.01 s (dense output)" in text
    with pytest.raises(ConfigError, match="integrator.group_by must be null or stiffness"):
        validate(compose(["experiment=robustness", "integrator=dopri5", "integrator.group_by=mass"]))
    with pytest.raises(ConfigError, match="option of integrator=dopri5"):
        validate(compose(["experiment=robustness", "integrator.group_by=stiffness"]))
