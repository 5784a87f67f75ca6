import json

import numpy as np
import pytest

from quavjax.analysis import claims


@pytest.fixture(scope="module")
def comp():
    return claims.measure_computation((4,), n_steps=3, repeats=1)


def test_computation_table_structure(comp):
    c = comp
    assert c["s_per_step"].shape == (2, 1) and np.all(c["s_per_step"] > 0)
    assert c["state_floats"].tolist() == [[7], [18]]  # 6 + 1 vs 6 + 3P
    assert np.all(np.isfinite(c["speedup"]))
    with pytest.raises(ValueError, match="counts"):
        claims.measure_computation((0,))


@pytest.fixture(scope="module")
def small():
    amp = claims.measure_amplitude(2, 0, t_final=1.0, dt=2e-2, save_every=5)
    act = claims.measure_activity((1.0, 8.0), ((-9.0, 9.0),), n_samples=2, t_final=1.0, dt=2e-2)
    return claims.ClaimsResult(None, amp, act)


def test_amplitude_and_activity_known_answers(small):
    t = small.amplitude["table"]
    assert t["psi_hat_max"].shape == (3,)
    assert t["psi_hat_max"][0] >= 0.6 - 1e-6  # psi_hat(0) = 0.6 and it starts the run
    assert np.all(t["W_max"] >= 0)
    act = small.activity
    peak, mean = act["nn_peak_rel"], act["nn_mean_rel"]
    assert np.all(peak >= mean)
    # a wider basis reaches the far-off chi of the run: far more NN activity on the paper's case
    assert mean[1, 0, 0] > 100 * mean[0, 0, 0]
    assert act["S_peak"][1, 0, 0] > act["S_peak"][0, 0, 0]
    v = small.verdicts()
    assert any("amplitude, paper's case" in s for s in v) and any("NN activity" in s for s in v)
    json.dumps(small.summary())


def test_section_draws(small, comp, tmp_path):
    from quavjax.report import claims as rep

    sec = rep.section(claims.ClaimsResult(comp, small.amplitude, small.activity), tmp_path)
    assert sec.key == "claims" and len(sec.figures) == 3 and len(sec.tables) == 2
    for f in sec.figures:
        assert (tmp_path / f.path).stat().st_size > 1000
    json.dumps(sec.data)
