"""Gain tuning with optax, judged on a held-out Monte Carlo set."""

import json

import numpy as np
import pytest

from quavjax.analysis.tuning import run_tuning


def test_tuned_gains_beat_the_paper_on_a_held_out_set(tmp_path):
    # With a thrust limit of 20 N the paper's gains are clearly not optimal: kappa1 = 18 turns the
    # initial 4.7 m error into e2(0) of about 84 m/s and a ~500 N thrust demand (docs/equations.md).
    r = run_tuning(box={"K": (0.0, 1.0), "m": (0.4, 0.6)}, n_train=8, n_test=24, n_iters=25, lr=0.1, seed=0,
                   t_final=2.0, dt=1e-2, thrust_limit=20.0)
    s = r.summary_stats
    assert r.config["test_seed"] != r.config["seed"]
    assert s["tuned_beats_paper"] is True
    assert s["tuned"]["mean"] < 0.5 * s["paper"]["mean"]
    assert s["paired_ci95"][0] > 0 and s["n_compared"] == 24
    assert r.train_loss_tuned < r.train_loss_paper
    assert r.tuned_gains["kappa1"] < 18.0  # less aggressive position gain: less thrust
    for g, (lo, hi) in r.bounds.items():
        assert lo - 1e-6 <= r.tuned_gains[g] <= hi * (1 + 1e-6)
    assert r.theorem_conditions["paper"]["holds"]
    assert r.test_cost_paper.shape == (24,) and np.all(np.isfinite(r.test_cost_tuned))
    from quavjax.report import tuning as rt

    sec = rt.section(r, tmp_path)
    assert (tmp_path / sec.figures[0].path).exists()
    assert any("beat the paper" in v for v in sec.verdicts)
    json.dumps(sec.data)


def test_tuning_validates_its_arguments():
    with pytest.raises(ValueError, match="test_seed"):
        run_tuning(seed=3, test_seed=3)
    with pytest.raises(ValueError, match="no field"):
        run_tuning(gains=("kappa9",))
    with pytest.raises(ValueError, match="bounds"):
        run_tuning(bounds={"kappa1": (5.0, 1.0)})
    with pytest.raises(ValueError, match="objective"):
        run_tuning(objective="median")
    with pytest.raises(ValueError, match="both tuned gains and uncertain"):
        run_tuning(box={"kappa1": (1.0, 2.0)})
