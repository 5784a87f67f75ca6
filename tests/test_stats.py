import math

import numpy as np
import pytest

from quavjax import stats

scipy_stats = pytest.importorskip("scipy.stats")
scipy_special = pytest.importorskip("scipy.special")


@pytest.mark.parametrize(
    "k,n",
    [(1, 10), (3, 10), (5, 10), (9, 10), (1, 1000), (17, 300), (500, 1000), (2, 100000), (12345, 1000000)],
)
@pytest.mark.parametrize("level", [0.9, 0.95, 0.99])
def test_clopper_pearson_two_sided_matches_scipy(k, n, level):
    lo, hi = stats.clopper_pearson(k, n, level, alternative="two-sided")
    ref = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
    # rel 1e-7: SciPy's beta.ppf is itself off by ~2e-9 relative at k=2, n=1e5 (checked
    # against the closed-form binomial tail); the defining equations are checked tightly below
    assert lo == pytest.approx(ref.low, rel=1e-7, abs=1e-14)
    assert hi == pytest.approx(ref.high, rel=1e-7, abs=1e-14)
    alpha = 1 - level
    assert scipy_special.betainc(k, n - k + 1, lo) == pytest.approx(alpha / 2, rel=1e-7)
    assert scipy_special.betainc(k + 1, n - k, hi) == pytest.approx(1 - alpha / 2, rel=1e-9)
    # auto == two-sided when 0 < k < n
    assert stats.clopper_pearson(k, n, level) == (lo, hi)


@pytest.mark.parametrize("n", [1, 10, 300, 1000, 10**6])
@pytest.mark.parametrize("level", [0.95, 0.99])
def test_zero_events_gives_one_sided_upper_bound(n, level):
    lo, hi = stats.clopper_pearson(0, n, level)
    assert lo == 0.0
    assert hi == pytest.approx(1 - (1 - level) ** (1 / n), rel=1e-12)
    ref = scipy_stats.binomtest(0, n, alternative="less").proportion_ci(
        confidence_level=level, method="exact"
    )
    assert hi == pytest.approx(ref.high, rel=1e-9)
    if level == 0.95 and n >= 300:
        assert hi == pytest.approx(3.0 / n, rel=0.01)  # rule of three


def test_all_events_and_one_sided():
    lo, hi = stats.clopper_pearson(10, 10, 0.95)
    assert hi == 1.0 and lo == pytest.approx(0.05 ** 0.1, rel=1e-12)
    for k, n in [(3, 50), (40, 50)]:
        for alt in ("less", "greater"):
            mine = stats.clopper_pearson(k, n, 0.95, alternative=alt)
            ref = scipy_stats.binomtest(k, n, alternative=alt).proportion_ci(0.95, method="exact")
            assert mine[0] == pytest.approx(ref.low, rel=1e-9, abs=1e-14)
            assert mine[1] == pytest.approx(ref.high, rel=1e-9, abs=1e-14)


def test_betainc_against_scipy():
    for a, b, x in [(0.5, 0.5, 0.3), (2, 3, 0.9), (100, 5, 0.97), (1, 1e5, 1e-5), (3e4, 2e4, 0.6)]:
        assert stats.betainc(a, b, x) == pytest.approx(scipy_special.betainc(a, b, x), rel=1e-10, abs=1e-300)


def test_samples_needed():
    assert stats.samples_needed(0.01, 0.95) == 299
    assert stats.samples_needed(0.001, 0.95) == 2995
    # the n returned achieves the target, n-1 does not
    for rate, conf, f in [(0.01, 0.95, 0), (0.01, 0.99, 2), (0.05, 0.9, 1)]:
        n = stats.samples_needed(rate, conf, failures=f)
        assert stats.clopper_pearson(f, n, conf, alternative="less")[1] <= rate
        assert stats.clopper_pearson(f, n - 1, conf, alternative="less")[1] > rate


def test_rate_with_ci_and_validation():
    mask = np.zeros(200, bool)
    mask[:7] = True
    r = stats.rate_with_ci(mask, 0.95)
    assert r["k"] == 7 and r["n"] == 200 and r["rate"] == pytest.approx(0.035)
    assert r["lo"] < 0.035 < r["hi"] and not r["one_sided"]
    r0 = stats.rate_with_ci(np.zeros(100, bool))
    assert r0["k"] == 0 and r0["one_sided"] and r0["hi"] == pytest.approx(1 - 0.05 ** 0.01)
    assert "upper bound" in stats.describe_rate(r0, "violations")
    rv = stats.rate_with_ci(mask, valid=np.arange(200) < 100)
    assert rv["n"] == 100 and rv["k"] == 7
    with pytest.raises(ValueError, match="level"):
        stats.clopper_pearson(1, 10, 1.5)
    with pytest.raises(ValueError, match="k must"):
        stats.clopper_pearson(11, 10)
    with pytest.raises(ValueError, match="rate"):
        stats.samples_needed(0.0)
    with pytest.raises(ValueError, match="n = 0"):
        stats.rate_with_ci(np.zeros(0, bool))


def test_percentiles_with_counts_and_order_statistic_ci():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(2000)
    x[:5] = np.nan
    p = stats.percentiles(x, (5, 50, 95))
    assert p["n"] == 1995 and p["n_nonfinite"] == 5
    assert p["value"][1] == pytest.approx(np.nanmedian(x))
    for lo, v, hi in zip(p["lo"], p["value"], p["hi"]):
        assert lo <= v <= hi
    # the true median 0 of N(0,1) lies inside the interval
    assert p["lo"][1] < 0 < p["hi"][1]
    # too few samples for a 99 % CI of the 1st percentile: NaN, said so
    small = stats.percentiles(np.arange(10.0), (1,), level=0.99)
    assert math.isnan(small["lo"][0])
