"""The benchmark compares like with like: its independent NumPy RK4 agrees with quavjax."""

import pathlib
import sys

import jax
import numpy as np

from quavjax import kernel

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import numpy_rk4  # noqa: E402
import workload  # noqa: E402


def test_numpy_reference_rk4_agrees_with_quavjax():
    with jax.enable_x64(True):
        draws = workload.sample_numpy(6, seed=3)
        y0, k1, k2, K = numpy_rk4.from_workload(draws)
        _, rec = numpy_rk4.rk4(y0, k1, k2, K, dt=1e-2, n_steps=100, record_every=10)
        pb = workload.params_batch(6, seed=3)
        assert pb.kappa1.dtype == np.float64
        for i in range(6):
            p = jax.tree.map(lambda a: a[i], pb)
            tr = kernel.simulate(p, t_final=1.0, dt=1e-2, save_every=10)
            # same RK4 on the same equations, both float64: agreement to roundoff
            np.testing.assert_allclose(np.asarray(tr.p), rec[:, :, i], rtol=0, atol=1e-11)
            np.testing.assert_allclose(np.asarray(tr.psi_hat)[-1], rk_psi(draws, i), rtol=1e-10)


def rk_psi(draws, i):
    y0, k1, k2, K = numpy_rk4.from_workload({k: v[i : i + 1] for k, v in draws.items()})
    return numpy_rk4.rk4(y0, k1, k2, K, dt=1e-2, n_steps=100)[6, 0]


def test_workload_ranges():
    d = workload.sample_numpy(1000, seed=0)
    assert d["kappa1"].min() >= 1 and d["kappa1"].max() <= 30
    assert d["kappa2"].min() >= 2 and d["kappa2"].max() <= 20
    assert d["K"].shape == (1000, 3) and 0 <= d["K"].min() and d["K"].max() <= 1
    np.testing.assert_array_equal(d["kappa1"], workload.sample_numpy(1000, seed=0)["kappa1"])
