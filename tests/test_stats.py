import math
from fractions import Fraction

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


# --- issue 12, item 5: ndtri at the edges, samples_needed at exact ties, coverage of "auto"


def test_ndtri_edges_against_scipy():
    tiny = np.array([5e-324, 1e-320, 1e-315, 1e-310])  # subnormal
    normal = np.array([2.2250738585072014e-308, 1e-300, 1e-100, 1e-20, 1e-10, 0.02425,
                       np.nextafter(0.02425, 1), 0.3, 0.5, 0.7, 1 - 0.02425, 1 - 1e-10, 1 - 1e-15,
                       1 - 2.0**-53, np.nextafter(1.0, 0.0)])
    grid = np.concatenate([10.0 ** -np.linspace(0.31, 307, 400), 1 - 10.0 ** -np.linspace(0.31, 15.9, 400)])
    for p, rtol in [(tiny, 2e-9), (normal, 1.2e-9), (grid, 1.2e-9)]:
        x, ref = stats.ndtri(p), scipy_special.ndtri(p)
        assert np.all(np.isfinite(x))
        np.testing.assert_allclose(x, ref, rtol=rtol, atol=1e-300)
    # the ends and outside the domain, as SciPy
    edge = np.array([0.0, -0.0, 1.0, -1e-300, -1.0, 1.0 + 2.0**-52, 2.0, np.nan, np.inf, -np.inf])
    np.testing.assert_array_equal(stats.ndtri(edge), scipy_special.ndtri(edge))
    assert stats.ndtri(0.0) == -math.inf and stats.ndtri(1.0) == math.inf
    assert stats.ndtri(np.zeros((2, 3))).shape == (2, 3)
    # symmetric where 1 - p is exact
    p = np.array([0.5 + 2.0**-30, 0.75, 0.9, 0.99, 1 - 2.0**-40])
    np.testing.assert_array_equal(stats.ndtri(p), -stats.ndtri(1 - p))


def _tail_le(f, n, rate, alpha):
    """Exact: P(X <= f; n, rate) <= alpha for the binary numbers rate and alpha (Fractions)."""
    rate, alpha = Fraction(rate), Fraction(alpha)
    return sum(math.comb(n, j) * rate**j * (1 - rate) ** (n - j) for j in range(f + 1)) <= alpha


def test_samples_needed_exact_ties():
    # P(X <= f; 2f + 1, 1/2) = 1/2 exactly: the answer is 2f + 1 (was 2f + 2 for 51 of f = 1..100)
    for f in range(1, 101):
        n = stats.samples_needed(0.5, 0.5, f)
        assert n == 2 * f + 1, f
        assert _tail_le(f, n, 0.5, 0.5) and not _tail_le(f, n - 1, 0.5, 0.5)
        assert sum(math.comb(n, j) for j in range(f + 1)) * 2 == 2**n  # the tie
    # zero failures at exact ties: (1/2)^m = 2^-m, (1/4)^m = 2^-2m
    assert [stats.samples_needed(0.5, 1 - 2.0**-m) for m in range(1, 54)] == list(range(1, 54))
    assert [stats.samples_needed(0.75, 1 - 4.0**-m) for m in range(1, 27)] == list(range(1, 27))
    assert stats.samples_needed(0.5, 0.5) == 1
    # a tie in the f > 0 path away from 1/2: P(X <= 1; 3, 1/2) = 1/2, P(X <= 2; 4, 1/2) = 11/16
    assert stats.samples_needed(0.5, 1 - 11 / 16, 2) == 4
    assert stats.samples_needed(0.5, 1 - 11 / 16 + 2.0**-40, 2) == 5


@pytest.mark.parametrize("rate,conf", [(0.01, 0.95), (0.1, 0.9), (0.05, 0.99), (0.3, 0.5)])
def test_samples_needed_against_scipy(rate, conf):
    alpha = 1 - conf
    for f in range(0, 101, 1 if rate >= 0.1 else 7):
        n = stats.samples_needed(rate, conf, f)
        # none of these is within 1e-8 of a tie, so SciPy's float64 tail decides
        assert scipy_stats.binom.cdf(f, n, rate) <= alpha, (f, n)
        assert n == f + 1 or scipy_stats.binom.cdf(f, n - 1, rate) > alpha, (f, n)


def _intervals(n, level, alternative):
    ci = np.array([stats.clopper_pearson(k, n, level, alternative=alternative) for k in range(n + 1)])
    return ci[:, 0], ci[:, 1]


def _coverage_inf(n, lo, hi):
    """Exact infimum over p in (0, 1) of P(lo(X) <= p <= hi(X)), P(p <= hi(X)), P(lo(X) <= p),
    X ~ Bin(n, p), by summing binomial probabilities. Each is piecewise P(a <= X <= b) with
    a, b fixed between interval ends, unimodal in p, so the infimum is a one-sided limit at
    an end: evaluated 1e-12 (relative) either side of every end, plus a grid."""
    e = np.concatenate([lo, hi])
    e = e[(e > 0) & (e < 1)]
    p = np.concatenate([e * (1 - 1e-12), e + (1 - e) * 1e-12, np.linspace(1e-6, 1 - 1e-6, 201)])
    pmf = scipy_stats.binom.pmf(np.arange(n + 1)[None, :], n, p[:, None])
    up = hi[None, :] >= p[:, None]
    low = lo[None, :] <= p[:, None]
    return ((pmf * (up & low)).sum(1).min(), (pmf * up).sum(1).min(), (pmf * low).sum(1).min())


@pytest.mark.parametrize(
    "level,ns",
    [(0.95, (1, 4, 5, 8, 9, 10, 30, 50)), (0.99, (7, 11, 12, 20)), (0.9, (7, 8, 14))],
)
def test_exact_coverage_of_each_procedure(level, ns):
    for n in ns:
        lo2, hi2 = _intervals(n, level, "two-sided")
        cov = {"two-sided": _coverage_inf(n, lo2, hi2)}
        for alt in ("less", "greater"):
            cov[alt] = _coverage_inf(n, *_intervals(n, level, alt))
        loa, hia = lo2.copy(), hi2.copy()
        loa[n], hia[0] = stats.clopper_pearson(n, n, level)[0], stats.clopper_pearson(0, n, level)[1]
        assert np.array_equal(np.array([stats.clopper_pearson(k, n, level) for k in range(n + 1)]),
                              np.stack([loa, hia], 1))
        cov["auto"] = _coverage_inf(n, loa, hia)
        for alt, (both, upper, lower) in cov.items():
            g = stats.interval_guarantee(n, level, alt)
            assert both >= g["coverage"] - 1e-9, (n, alt, both)
            assert upper >= g["upper_level"] - 1e-9, (n, alt, upper)
            assert lower >= g["lower_level"] - 1e-9, (n, alt, lower)
            if alt != "auto":
                assert g["coverage"] == level and both >= level - 1e-9
        if level == 0.95 and n >= 5:
            # auto is not a 95 % two-sided procedure: its pair misses more than 5 % for some p
            assert cov["auto"][0] < 0.947, (n, cov["auto"])
        if (level, n) == (0.95, 50):
            assert cov["auto"][0] == pytest.approx(0.92508, abs=1e-5)  # the worst n <= 300
            assert stats.interval_guarantee(n, level)["coverage"] == 0.925
        if (level, n) == (0.99, 7):  # below 1 - 1.5 alpha: the 1 - 2 alpha branch is needed
            assert cov["auto"][0] < 0.985 and stats.interval_guarantee(n, level)["coverage"] == 0.98


def test_rate_with_ci_names_its_interval():
    mask = np.zeros(200, bool)
    mask[:7] = True
    r = stats.rate_with_ci(mask)
    assert r["procedure"] == "auto" and r["alternative"] == "two-sided" and r["coverage"] == 0.925
    assert r["interval"] == "two-sided ends of the auto procedure (0 < k < n)"
    assert r["upper_level"] == r["lower_level"] == 0.95
    text = stats.describe_rate(r, "events")
    assert "CI" not in text and "each one-sided" in text and "92.5 %" in text
    r0 = stats.rate_with_ci(np.zeros(100, bool))
    assert r0["interval"] == "one-sided upper bound (auto, k = 0)" and r0["upper_level"] == 0.95
    assert "95 % upper bound" in stats.describe_rate(r0)
    rn = stats.rate_with_ci(np.ones(100, bool))
    assert rn["interval"] == "one-sided lower bound (auto, k = n)" and "lower bound" in stats.describe_rate(rn)
    r2 = stats.rate_with_ci(mask, alternative="two-sided")
    assert r2["coverage"] == 0.95 and r2["interval"] == "two-sided" and (r2["lo"], r2["hi"]) == (r["lo"], r["hi"])
    assert "95 % CI [" in stats.describe_rate(r2)
    r2z = stats.rate_with_ci(np.zeros(100, bool), alternative="two-sided")
    assert r2z["hi"] == pytest.approx(1 - 0.025 ** 0.01) and "CI [0," in stats.describe_rate(r2z)
    rl = stats.rate_with_ci(mask, alternative="less")
    assert rl["lo"] == 0 and rl["interval"] == "one-sided upper bound" and "upper bound" in stats.describe_rate(rl)
    with pytest.raises(ValueError, match="alternative"):
        stats.interval_guarantee(10, 0.95, "both")


# --- issue 15, item 3: the special functions are SciPy's; the exact tie piece stays


def _tail_ge_exact(k, n, x):
    """P(Bin(n, x) >= k) for the binary number x, exactly (= I_x(k, n - k + 1))."""
    a, d = Fraction(x).as_integer_ratio()
    return Fraction(sum(math.comb(n, j) * a**j * (d - a) ** (n - j) for j in range(k, n + 1)), d**n)


def test_clopper_pearson_ends_within_a_few_ulps_of_exact():
    # error in x = (F(x) - target) / pdf(x), F the exact beta tail at the float x: SciPy's
    # betaincinv / betainccinv (measured max 23 ulps over 348 ends, n <= 2000; the bisection
    # they replace: 426 ulps; binomtest's beta.ppf: 1.8e-8 relative)
    worst = 0.0
    for n in (1, 2, 7, 30, 120, 300):
        for k in sorted({0, 1, 2, n // 3, n // 2, n - 1, n} & set(range(n + 1))):
            for level in (0.9, 0.95, 0.99):
                alpha = 1 - level
                lo, hi = stats.clopper_pearson(k, n, level, alternative="two-sided")
                ends = []
                if k > 0:
                    ends.append((lo, _tail_ge_exact(k, n, lo) - Fraction(alpha / 2), (k, n - k + 1)))
                if k < n:
                    ends.append((hi, _tail_ge_exact(k + 1, n, hi) - (1 - Fraction(alpha / 2)), (k + 1, n - k)))
                for x, resid, (a, b) in ends:
                    ulps = abs(float(resid) / scipy_stats.beta.pdf(x, a, b)) / np.spacing(x)
                    worst = max(worst, ulps)
    assert worst < 64, worst


def test_binom_cdf_and_sf_from_p_without_cancellation():
    for k, n, p in [(0, 10, 0.3), (3, 300, 1e-6), (1, 5, 1e-12), (17, 100, 0.2), (99, 200, 0.5), (2, 40, 0.9)]:
        ex = 1 - _tail_ge_exact(k + 1, n, p)
        assert stats.binom_cdf(k, n, p) == pytest.approx(float(ex), rel=1e-15)
        assert stats._binom_sf(k, n, p) == pytest.approx(float(1 - ex), rel=1e-14, abs=1e-300)
    assert stats.binom_cdf(-1, 5, 0.3) == 0.0 and stats.binom_cdf(5, 5, 0.3) == 1.0
    assert stats._binom_sf(-1, 5, 0.3) == 1.0 and stats._binom_sf(5, 5, 0.3) == 0.0
    # betainc with y = 1 - x exact is the complement evaluated from y
    assert stats.betainc(3, 4, 1 - 1e-3, 1e-3) == scipy_special.betaincc(4, 3, 1e-3)
    assert stats.beta_quantile(0.0, 2, 3) == 0.0 and stats.beta_quantile(1.0, 2, 3) == 1.0
    with pytest.raises(ValueError, match="q in"):
        stats.beta_quantile(1.5, 2, 3)


def test_order_statistic_rank_at_an_exact_tie():
    # P(Bin(1, p) >= 1) = p: at p = tail = 0.05 rank 1 bounds the quantile (the former
    # 1 - cdf form gave 1 - 0.95 = 0.050000000000000044 > 0.05 and no rank)
    assert stats._binom_quantile_rank(1, 0.05, 0.05, lower=False) == 1


def test_near_ties_decided_exactly():
    # alpha on the 2^-53 grid either side of the exact tail P(X <= f; n, rate): float64 cannot
    # decide these (SciPy's betaincc got 13 of 256 such decisions wrong, 3 of the 60 here);
    # _cdf_le_alpha must agree with the exact comparison every time
    rng = np.random.default_rng(1)
    checked = 0
    while checked < 60:
        rate = float(rng.uniform(0.001, 0.6))
        n = int(rng.integers(2, 200))
        f = int(rng.integers(0, max(1, int(2 * n * rate))))
        if f >= n:
            continue
        tail = 1 - _tail_ge_exact(f + 1, n, rate)
        if not (Fraction(1, 10**6) < tail < Fraction(1, 2)):
            continue
        g = math.floor(tail * 2**53)
        for m in (g, g + 1):
            alpha_exact = Fraction(m, 2**53)
            assert stats._cdf_le_alpha(f, n, rate, float(alpha_exact), alpha_exact) == (tail <= alpha_exact)
            checked += 1
