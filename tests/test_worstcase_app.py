"""The worst_case, tuning and sensitivity experiments from Hydra: compose, validate and run
end to end through the app (tiny settings shaped like the unit tests, so compiles are shared)."""

import json

import pytest

from quavjax.app import compose, experiments, schema
from quavjax.app.cli import run_experiment

COMMON = ["integrator.t_final=2.0", "integrator.dt=0.01", "jax.cache=false", "progress=false"]
TINY = {
    "worst_case": ["~analysis.worst_case.box.m", "~analysis.worst_case.box.wind", "analysis.worst_case.n_starts=4",
                   "analysis.worst_case.n_iters=12", "+analysis.worst_case.mc_chunk=64",
                   "+analysis.worst_case.measure_cost=false"],
    "tuning": ["~analysis.tuning.box.p0", "~analysis.tuning.box.v0", "analysis.tuning.n_train=8",
               "analysis.tuning.n_test=24", "analysis.tuning.n_iters=25", "analysis.tuning.lr=0.1"],
    "sensitivity": ["~analysis.sensitivity.box.wind", "analysis.sensitivity.n=32", "analysis.sensitivity.n_boot=50",
                    "analysis.sensitivity.metric=rms_e1", "+analysis.sensitivity.chunk=64",
                    "+analysis.sensitivity.local_fields=[kappa1,kappa2,m,K,wind]"],
}


@pytest.mark.parametrize("name", sorted(TINY))
def test_experiment_composes_with_its_defaults(name):
    c = schema.validate(compose([f"experiment={name}"]))
    assert c["analyses"] == [name] and name in experiments.ANALYSES
    experiments.check(c)  # every analysis.<name>.* option is a keyword of the producer
    assert c["integrator"]["t_final"] == 5.0 and c["integrator"]["dt"] == 0.01


@pytest.mark.parametrize("name", sorted(TINY))
def test_experiment_runs_end_to_end(name, tmp_path):
    out = tmp_path / name
    summary = run_experiment(compose([f"experiment={name}", *COMMON, *TINY[name]]), str(out))
    assert (out / "report.html").exists() and (out / "summary.json").exists()
    data = json.loads((out / "summary.json").read_text())
    assert name in json.dumps(data)
    assert summary is not None
    if name == "worst_case":
        s = data[name] if name in data else summary[name]
        assert s["method_used"] == "gradient" and s["searches"]["mc"]["runs"] == s["budget_runs"]
    if name == "tuning":
        s = data[name] if name in data else summary[name]
        assert s["heldout"]["tuned_beats_paper"] is True


def test_bad_option_is_refused():
    c = schema.validate(compose(["experiment=worst_case", "+analysis.worst_case.bogus=1"]))
    with pytest.raises(Exception, match="bogus"):
        experiments.check(c)
