"""The point sets of quavjax.mc.sampling are SciPy's (qmc.Sobol with 32 bits, qmc.LatinHypercube),
seeded with numpy.random.default_rng(seed): checked bitwise, with the properties callers rely on
(a later ``start`` continues the sequence, so chunks concatenate to the full draw; the nets keep
their stratification; seeds reproduce; no warning for n not a power of 2)."""

import warnings

import numpy as np
import pytest
from scipy.special import ndtr
from scipy.stats import qmc

from quavjax.mc import sampling
from quavjax.mc.sampling import SOBOL_BITS, SOBOL_MAX_DIM, lhs_points, sobol_points


def test_sobol_is_scipys_with_32_bits():
    for d in (1, 3, 12, 40):
        np.testing.assert_array_equal(sobol_points(256, d, 7), qmc.Sobol(d, bits=32, rng=np.random.default_rng(7)).random(256))
        np.testing.assert_array_equal(sobol_points(256, d, None, scramble=False), qmc.Sobol(d, scramble=False, bits=32).random(256))
    # 32 bits, not SciPy's default 30 (which stops at 2^30 points): scrambled points resolve 2^-32
    x = sobol_points(4096, 3, 5) * 2.0**32
    assert np.all(x == np.floor(x)) and np.any(x % 4 != 0)
    assert SOBOL_MAX_DIM == qmc.Sobol.MAXDIM and SOBOL_BITS == 32


@pytest.mark.parametrize("scramble", [True, False])
def test_sobol_chunks_concatenate_to_the_full_sequence(scramble):
    full = sobol_points(3000, 7, 11, scramble=scramble)
    edges = [0, 1, 100, 1024, 1025, 2047, 3000]
    parts = [sobol_points(b - a, 7, 11, scramble=scramble, start=a) for a, b in zip(edges[:-1], edges[1:])]
    np.testing.assert_array_equal(np.concatenate(parts), full)
    np.testing.assert_array_equal(sobol_points(24, 7, 11, scramble=scramble, start=1000), full[1000:1024])


def test_sobol_seeds_nets_and_limits():
    x = sobol_points(1024, 6, 3)
    assert np.array_equal(x, sobol_points(1024, 6, 3)) and not np.array_equal(x, sobol_points(1024, 6, 4))
    assert not np.array_equal(sobol_points(64, 2, None), sobol_points(64, 2, None))  # None: fresh entropy
    assert x.dtype == np.float64 and np.all((x >= 0) & (x < 1))
    for j in range(6):
        assert np.array_equal(np.sort(np.floor(x[:, j] * 1024)), np.arange(1024))
    # every seed's scramble keeps the net: 2-D projection (0, 1), one point per 32 x 32 cell
    for s in range(20):
        c = np.floor(sobol_points(1024, 2, s) * 32).astype(int)
        assert np.all(np.bincount(c[:, 0] * 32 + c[:, 1], minlength=1024) == 1), s
    assert sobol_points(0, 3, 1).shape == (0, 3) and sobol_points(5, 0, 1).shape == (5, 0)
    with pytest.raises(ValueError, match="2\\^32"):
        sobol_points(2, 3, 0, start=2**32 - 1)
    with pytest.raises(ValueError, match="drawn dimensions"):
        sobol_points(2, SOBOL_MAX_DIM + 1, 0)


def test_no_warning_for_n_not_a_power_of_two():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sobol_points(1000, 4, 0)
        sobol_points(3, 4, 0, start=5)
        lhs_points(1000, 4, 0)


def test_lhs_is_scipys_and_stratified():
    x = lhs_points(500, 4, 1)
    np.testing.assert_array_equal(x, qmc.LatinHypercube(4, rng=np.random.default_rng(1)).random(500))
    for j in range(4):
        assert np.array_equal(np.sort(np.floor(x[:, j] * 500)), np.arange(500))
    assert np.array_equal(x, lhs_points(500, 4, 1)) and not np.array_equal(x, lhs_points(500, 4, 2))
    assert not np.array_equal(lhs_points(50, 2, None), lhs_points(50, 2, None))
    assert lhs_points(0, 3, 1).shape == (0, 3) and lhs_points(4, 0, 1).shape == (4, 0)


def test_normal_cdf_is_ndtr():
    for x in (-40.0, -8.5, -1.0, 0.0, 0.3, 5.0, 9.0, float("inf"), -float("inf")):
        assert sampling._ncdf(x) == ndtr(x)
