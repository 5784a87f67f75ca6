"""The full model and the disturbances run from Hydra (model=full, params.gust_std=...):
the engine compiles the gusts in from the concrete batch and they change the outcome."""

import json

import numpy as np

from quavjax.app import compose
from quavjax.app.cli import run_experiment

BASE = ["experiment=robustness", "mc.n_samples=8", "mc.save_traces=2", "mc.worst_traces=0",
        "integrator.t_final=1.0", "integrator.dt=0.005", "integrator.save_dt=0.05",
        "reference=hover", "params.kappa1=3", "params.kappa2=4", "jax.cache=false", "progress=false"]


def test_full_model_with_gusts_from_hydra(tmp_path):
    # the calm run is the comparison only: the gust run alone checks its accuracy against DOP853
    calm = run_experiment(compose([*BASE, "model=full", "mc.check_accuracy=0"]), str(tmp_path / "calm"))
    gust = run_experiment(compose([*BASE, "model=full", "params.gust_std=[1.0,1.0,0.5]", "params.dist_seed=3"]),
                          str(tmp_path / "gust"))
    for s in (calm, gust):
        assert s["robustness"]["counts"] == {**s["robustness"]["counts"], "n": 8, "ok": 8}
        assert s["config"]["model"]["name"] == "full"
    assert (tmp_path / "calm" / "report.html").is_file()
    e_calm = np.load(tmp_path / "calm" / "mc_results.npz")["ultimate_e1"]
    e_gust = np.load(tmp_path / "gust" / "mc_results.npz")["ultimate_e1"]
    assert np.all(np.isfinite(e_calm)) and np.all(np.isfinite(e_gust))
    assert np.max(np.abs(e_gust - e_calm)) > 1e-4  # the gusts reached the simulation
    # the gust run's achieved error, measured after the run against DOP853 on the full model
    md = {k: json.loads((tmp_path / k / "mc_results.json").read_text()) for k in ("calm", "gust")}
    acc = md["gust"]["accuracy"]
    assert acc["n_compared"] >= 1 and 0 < acc["max_pos_error"] < 1e-4, acc
    assert "accuracy" not in md["calm"]
