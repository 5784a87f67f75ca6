"""A metric name means one thing everywhere: the analyses' differentiable objective
(quavjax.analysis.objective) and the Monte Carlo table (quavjax.mc.metrics) give the same value
for every name they share, and both equal a direct computation from an every-step trace
(issue 11). The horizon has 2003 steps, where the two windows of 'ultimate' used to differ."""

import jax
import numpy as np
import pytest

import quavjax as q
from quavjax.analysis import objective as obj
from quavjax.mc.metrics import ultimate_start

SHARED = ("ultimate_e1", "rms_e1", "max_e1", "max_thrust", "max_tilt")
T_FINAL, DT = 2.003, 1e-3  # 2003 steps


def _direct(tr):
    e1 = np.linalg.norm(np.asarray(tr.e1, np.float64), axis=-1)
    a = np.asarray(tr.accel_in, np.float64)
    tilt = np.arctan2(np.hypot(a[:, 0], a[:, 1]), a[:, 2])
    n = len(e1) - 1
    return {"ultimate_e1": e1[ultimate_start(n):].max(), "rms_e1": np.sqrt(np.mean(e1**2)), "max_e1": e1.max(),
            "max_thrust": float(np.max(tr.thrust)), "max_tilt": tilt.max()}


@pytest.mark.parametrize("model", ["intermediary", "ideal_attitude"])
def test_objective_table_and_trace_agree_name_by_name(model):
    with jax.enable_x64(True):
        p = q.paper_params().replace(kappa1=3.0, kappa2=4.0)
        ref = {"kind": "hover", "point": [0.5, -0.5, 1.5]}
        tr = q.simulate(p, t_final=T_FINAL, dt=DT, save_every=1, model=model, reference=ref)
        direct = _direct(tr)
        m = obj.metrics(p, obj.make_context(reference=ref), obj.SimConfig(t_final=T_FINAL, dt=DT, model=model))
        batch = jax.tree.map(lambda x: np.asarray(x)[None], p)
        tab = q.simulate_batch(batch, t_final=T_FINAL, dt=DT, model=model, reference=ref, progress=False).table
    assert ultimate_start(2003) == 2003 - 501  # the window of the last 25 %: 502 states
    for k in SHARED:
        assert float(getattr(m, k)) == pytest.approx(direct[k], rel=1e-9, abs=1e-12), ("objective", k)
        assert float(tab[k][0]) == pytest.approx(direct[k], rel=1e-9, abs=1e-12), ("table", k)
    assert direct["max_tilt"] > 1e-3  # a tilt that is not trivially zero is compared
