"""The RBF basis (2.6) against a direct evaluation in extended precision: the diagonal split of the
exponent (no cancellation) and the 8-centre window of S (WindowedBasis), in float32 and float64."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quavjax import basis as rbf
from quavjax import full


def _truth(centres, width, X):
    """S for each row of X from its own formula, in long double (the rows and centres as given)."""
    X, c = np.asarray(X, np.longdouble), np.asarray(centres, np.longdouble)
    d = X[:, None, :] - c[None]
    return np.sum(np.exp(-np.sum(d * d, -1) / np.longdouble(np.asarray(width)) ** 2), -1)


def _chis(rng, n, dim, dtype):
    """Points near the diagonal (where S matters: the controller's chi follows it) and far off it,
    past both ends of the centres too."""
    near = rng.uniform(-12, 12, (n, 1)) + rng.normal(0, 0.7, (n, dim))
    wide = rng.uniform(-15, 15, (n, dim))
    return np.concatenate([near, wide]).astype(dtype)


def _exp_err(b, X):
    """|S - S_true| / S_true / (1 + |ln S_true|) where S_true > 1e-30: the error of S's exponent per
    unit exponent (a correctly rounded exponent of size |L| is off by ~|L| ulps, whatever the
    formula), so that near and far points compare."""
    S = np.asarray(jax.jit(jax.vmap(lambda x: rbf.sq_norm(b, x)))(jnp.asarray(X)), np.longdouble)
    T = _truth(b.centres, b.width, X)
    ok = T > 1e-30
    return np.abs(S[ok] - T[ok]) / T[ok] / (1.0 + np.abs(np.log(T[ok])))


def test_paper_basis_chooses_the_window_only_where_the_other_centres_are_negligible():
    assert type(rbf.paper_basis()) is rbf.WindowedBasis  # a = 6 * 1.2^2 / 1 = 8.64
    assert type(rbf.paper_basis(width=1.5)) is rbf.WindowedBasis  # a = 3.84
    assert type(rbf.paper_basis(width=2.0)) is rbf.DiagonalBasis  # a = 2.16 < 3: every centre
    assert type(rbf.paper_basis(count=8)) is rbf.DiagonalBasis  # no more centres than the window
    assert type(rbf.paper_basis(count=1)) is rbf.DiagonalBasis
    assert type(full.attitude_basis()) is rbf.WindowedBasis  # R^9: a = 12.96
    assert type(rbf.grid_basis(2)) is rbf.Basis
    with pytest.raises(ValueError, match="basis.count"):
        rbf.paper_basis(count=0)
    with pytest.raises(ValueError, match="attitude basis width"):
        full.attitude_basis(width=0.0)


@pytest.mark.parametrize("kw", [{}, {"width": 1.5}, {"width": 0.5}, {"count": 9}, {"count": 40, "width": 0.4},
                                {"low": 9.0, "high": -9.0}])
def test_windowed_sum_matches_every_centre_in_float32(kw):
    """float32 S against long double over points near and far from the diagonal and past both ends:
    the windowed sum (8 of the centres) has an exponent error below 3e-5 per unit exponent (measured,
    ad hoc: 7e-6 at the paper's basis, 2.3e-5 at the 40 narrow centres; the expansion
    ||chi||^2 - 2 c_i sum(chi) + 6 c_i^2 it replaced: 6.3e-5 and 2.3e-4, failing this bound)."""
    b = rbf.paper_basis(**kw)
    assert type(b) is rbf.WindowedBasis
    rng = np.random.default_rng(len(str(kw)))
    assert np.max(_exp_err(b, _chis(rng, 5000, 6, np.float32))) < 3e-5
    # the same centres summed one by one (DiagonalBasis), as accurate or better
    whole = rbf.DiagonalBasis(b.centres, b.width)
    assert np.max(_exp_err(whole, _chis(rng, 5000, 6, np.float32))) < 3e-5


def test_windowed_sum_in_float64_and_the_general_basis():
    """float64 (a subprocess: x64 is process-wide): the window's exponent error below 5e-14 per unit
    exponent for the paper's, a narrow and the attitude basis (measured: 1.2e-14, 1.9e-14; the
    replaced expansion: 1.2e-13, 2.6e-13), the general basis's expansion below 1e-12."""
    code = r"""
import jax; jax.config.update("jax_enable_x64", True)
import numpy as np, sys
sys.path.insert(0, %r)
import test_basis as t
from quavjax import basis as rbf, full
rng = np.random.default_rng(7)
for b, dim in ((rbf.paper_basis(), 6), (rbf.paper_basis(width=0.5), 6), (full.attitude_basis(), 9)):
    assert type(b) is rbf.WindowedBasis and b.centres.dtype == np.float64
    e = t._exp_err(b, t._chis(rng, 4000, dim, np.float64))
    assert e.max() < 5e-14, e.max()
g = rbf.grid_basis(2, width=1.5)
e = t._exp_err(g, t._chis(rng, 2000, 6, np.float64))
assert e.max() < 1e-12, e.max()
print("ok")
""" % os.path.dirname(os.path.abspath(__file__))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_window_keeps_non_finite_inputs_non_finite():
    b = rbf.paper_basis()
    for bad in (np.nan, np.inf, -np.inf):
        chi = jnp.asarray([0.0, 1.0, bad, 0.0, 0.0, 0.0], jnp.float32)
        assert not np.isfinite(float(rbf.sq_norm(b, chi)))


def test_benchmark_compares_the_window_with_every_centre():
    """benchmarks/basis_window.py at a tiny size: both bases run, the statuses agree, the speed-up
    and the largest column change are printed (nothing written)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, os.path.join(root, "benchmarks", "basis_window.py"), "--n", "64",
                        "--steps", "20", "--repeats", "1", "--no-write"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Window over every centre: kernel" in r.stdout and "statuses identical" in r.stdout
    assert "wrote" not in r.stdout


def test_differential_harness_passes_the_window_and_catches_a_wrong_one():
    """benchmarks/basis_differential.py on the paper's loop: the window is within rounding of every
    centre; with a window of one centre (basis.WINDOW = 1, a subprocess of its own so no compiled
    program is shared) the same row fails (its max_nn, S itself, moves beyond the tolerance)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = ("import sys; sys.path.insert(0, %r); import quavjax.basis as rbf; rbf.WINDOW = %d; "
            "import basis_differential as B; sys.exit(B.main(['--only', 'intermediary-scalar-rk4-none']))")
    for window, rc in ((rbf.WINDOW, 0), (1, 1)):
        r = subprocess.run([sys.executable, "-c", code % (os.path.join(root, "benchmarks"), window)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == rc, (window, r.stdout[-1500:], r.stderr[-1500:])
        assert "1 configurations" in r.stdout
