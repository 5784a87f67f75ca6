"""The paper reproduction measures what the figures show (short horizon to stay fast)."""

import os

import numpy as np

from quavjax.analysis.paper import run_paper
from quavjax.report.paper import section


def test_paper_reproduction_facts_and_figures(tmp_path):
    r = run_paper(t_final=6.0, dt=2e-3, save_every=1)
    f = r.facts
    fs = f["scalar"]
    # U(0) of the paper's case (docs/equations.md worked check)
    np.testing.assert_allclose(fs["U0"], [-10.8, 1009.2, -58.8], rtol=1e-5)
    # NN inactive: chi never within ~4.9 of a centre, so psi_hat is pure decay and the laws agree
    assert 4.5 < fs["min_chi_centre_distance"] < 5.5
    assert fs["nn_term_peak_over_kappa2"] < 1e-9
    assert f["psi_hat_vs_pure_decay_max_abs"] < 1e-5
    assert f["scalar_vs_matrix_max_position_diff"] < 1e-5
    # steady z error equals the PD-law prediction -(g + Kz zr'/m)/(k1 k2)
    assert abs(fs["e1_tail_mean"][2] - f["gravity_offset_prediction_z"]) < 5e-4
    assert fs["Uz_le0_time"] > 0.0
    # (4.1) as printed diverges on this case, with Uz floored at 0 it tracks
    assert f["ideal_attitude"]["diverged"]
    assert not f["ideal_attitude_uz_min_0"]["diverged"]
    sec = section(r, str(tmp_path))
    names = {x.path for x in sec.figures}
    for k in range(2, 8):
        assert any(n.startswith(f"fig{k}_") for n in names), k
    for n in names:
        assert os.path.getsize(tmp_path / n) > 10_000
    assert any("DIVERGES" in v for v in sec.verdicts)
    assert len(sec.tables[0].rows) >= 10
