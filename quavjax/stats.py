"""Statistics for Monte Carlo rates: exact binomial (Clopper-Pearson) intervals, the sample
size a target rate needs, rates of boolean masks, percentiles with their sample counts, the
standard normal quantile.

Host code (nothing here is traced by jit). The special functions are SciPy's:
scipy.special.ndtri, betainc / betaincc and their inverses betaincinv / betainccinv. The
Clopper-Pearson ends are the quantiles SciPy's binomtest(k, n).proportion_ci(method="exact")
defines (the lower end where the beta CDF is the tail, the upper end where its complement is,
as beta.ppf / beta.isf), evaluated with betaincinv / betainccinv: within 23 ulps of the exact
quantile on 348 ends with n <= 2000 checked in integer arithmetic, where binomtest's own
values are off by up to 1.8e-8 relative. The binomial tails are evaluated from p without
forming 1 - p. One piece stays hand-written: ``samples_needed`` decides ties and near-ties of
P(X <= f; n, rate) against 1 - confidence in exact integer arithmetic, since a float64 tail
cannot (with alpha within 2^-53 of the exact tail, SciPy's betaincc decided 13 of 256 sampled
near-ties the wrong way).

Which interval is which: ``clopper_pearson(..., alternative="two-sided")`` is the exact central
interval (coverage >= level for every true rate and n). The default ``alternative="auto"``
reports the one-sided upper bound at k = 0 and the one-sided lower bound at k = n, the
two-sided interval otherwise. Because the side is chosen from the data, the pair (lo, hi) of
"auto" is NOT an exact two-sided procedure: its worst-case coverage is below level (0.9251 at
n = 50 for level 0.95, the worst n <= 300; in general >= 1 - 1.5 (1 - level) once the two-sided upper bound at
k = 1 is below 1/2, n >= 9 at 95 %, and >= 1 - 2 (1 - level) always). Each end alone is exact:
hi is a valid one-sided level upper bound and lo a valid one-sided level lower bound for every
k. ``rate_with_ci`` says which interval it returned ("interval") and what it guarantees
("coverage", "upper_level", "lower_level").
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from scipy import special as _sp

__all__ = [
    "ndtri",
    "betainc",
    "beta_quantile",
    "binom_cdf",
    "clopper_pearson",
    "interval_guarantee",
    "samples_needed",
    "rate_with_ci",
    "percentiles",
    "describe_rate",
]


_ALTERNATIVES = ("auto", "two-sided", "less", "greater")


def _check_level(level, name="level"):
    level = float(level)
    if not (0.0 < level < 1.0):
        raise ValueError(f"{name} must lie in (0, 1), got {level}")
    return level


def ndtri(p):
    """Standard normal quantile Phi^{-1}(p), elementwise, float64: scipy.special.ndtri.

    p = 0 gives -inf and p = 1 gives +inf exactly; p outside [0, 1] and NaN give NaN. Returns an
    array of p's shape (a 0-d input gives a NumPy scalar).
    """
    return _sp.ndtri(np.asarray(p, dtype=np.float64))[()]


def betainc(a: float, b: float, x: float, y: float | None = None) -> float:
    """Regularised incomplete beta I_x(a, b) for a, b > 0, x in [0, 1] (scalar, float64).

    y: optionally 1 - x given exactly (avoids losing digits when x is close to 1): for y < x the
    value is the complement 1 - I_y(b, a), scipy.special.betaincc(b, a, y), evaluated from y;
    otherwise scipy.special.betainc(a, b, x).
    """
    a, b, x = float(a), float(b), float(x)
    y = 1.0 - x if y is None else float(y)
    if a <= 0 or b <= 0:
        raise ValueError(f"betainc needs a > 0 and b > 0, got a={a}, b={b}")
    if not (0.0 <= x <= 1.0):
        raise ValueError(f"betainc needs x in [0, 1], got {x}")
    if x == 0.0:
        return 0.0
    if y <= 0.0:
        return 1.0
    if y < x:
        return float(_sp.betaincc(b, a, y))
    return float(_sp.betainc(a, b, x))


def beta_quantile(q: float, a: float, b: float) -> float:
    """x with I_x(a, b) = q: scipy.special.betaincinv (q = 0 gives 0, q = 1 gives 1)."""
    q = float(q)
    if not (0.0 <= q <= 1.0):
        raise ValueError(f"beta_quantile needs q in [0, 1], got {q}")
    if q == 0.0:
        return 0.0
    if q == 1.0:
        return 1.0
    return float(_sp.betaincinv(float(a), float(b), q))


def _beta_isf(tail: float, a: float, b: float) -> float:
    """x with 1 - I_x(a, b) = tail (the upper quantile, from the tail probability itself, not
    from 1 - tail rounded; what scipy.stats.beta.isf defines): scipy.special.betainccinv."""
    return float(_sp.betainccinv(float(a), float(b), float(tail)))


def binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p) = I_{1-p}(n-k, k+1) = 1 - I_p(k+1, n-k), evaluated from
    p (scipy.special.betaincc(k + 1, n - k, p): 1 - p is never formed)."""
    k, n, p = int(k), int(n), float(p)
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    return float(_sp.betaincc(k + 1, n - k, p))


def _binom_sf(k: int, n: int, p: float) -> float:
    """P(X > k) for X ~ Binomial(n, p) = I_p(k+1, n-k) (not 1 - binom_cdf: no cancellation)."""
    k, n, p = int(k), int(n), float(p)
    if k < 0:
        return 1.0
    if k >= n:
        return 0.0
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    return float(_sp.betainc(k + 1, n - k, p))


def _check_kn(k, n):
    if isinstance(k, (bool, np.bool_)) or isinstance(n, (bool, np.bool_)):
        raise ValueError("k and n must be integers, not booleans")
    if int(k) != k or int(n) != n:
        raise ValueError(f"k and n must be integers, got k={k}, n={n}")
    k, n = int(k), int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not (0 <= k <= n):
        raise ValueError(f"k must lie in [0, n] = [0, {n}], got {k}")
    return k, n


def clopper_pearson(k, n, level: float = 0.95, *, alternative: str = "auto"):
    """Exact binomial (Clopper-Pearson) confidence interval (lo, hi) for k events in n trials.

    alternative:
      "two-sided": the central interval, alpha/2 in each tail (SciPy's
                   binomtest(k, n).proportion_ci(level, method="exact")).
      "less":      one-sided upper bound, (0, hi) with hi the level-quantile.
      "greater":   one-sided lower bound, (lo, 1).
      "auto" (default): two-sided, except k == 0 gives the one-sided upper bound
                   1 - (1-level)^(1/n) (about 3/n at 95 %, "rule of three") and k == n the
                   one-sided lower bound (1-level)^(1/n).

    Coverage. "two-sided", "less" and "greater" are exact procedures: for every true rate p
    and every n the interval contains p with probability >= level. "auto" is not: the side is
    chosen from the data (k), so (lo, hi) as a two-sided interval covers p with probability
    below level for some p (at level 0.95: 0.9266 at n = 10, 0.9251 at n = 50, the worst n <= 300; the
    guarantee is 1 - 1.5 (1 - level) when the two-sided upper bound at k = 1 is below 1/2, which
    holds from n = 9 at 95 %, and 1 - 2 (1 - level) for every n; see interval_guarantee). What
    "auto" does guarantee is each end alone: hi is a one-sided level upper bound (hi >= the
    "less" bound for every k) and lo a one-sided level lower bound. Report an "auto" result as
    "upper bound hi" (or "lower bound lo"), not as a level two-sided CI; use "two-sided" for that.
    """
    k, n = _check_kn(k, n)
    level = _check_level(level)
    if alternative not in _ALTERNATIVES:
        raise ValueError(
            f"alternative must be 'auto', 'two-sided', 'less' or 'greater', got {alternative!r}"
        )
    alpha = 1.0 - level
    if alternative == "auto":
        alternative = "less" if k == 0 else ("greater" if k == n else "two-sided")
    if alternative == "two-sided":
        lo = 0.0 if k == 0 else beta_quantile(alpha / 2, k, n - k + 1)
        hi = 1.0 if k == n else _beta_isf(alpha / 2, k + 1, n - k)
    elif alternative == "less":
        lo = 0.0
        if k == n:
            hi = 1.0
        elif k == 0:
            hi = -math.expm1(math.log(alpha) / n)  # 1 - alpha^(1/n), exact
        else:
            hi = _beta_isf(alpha, k + 1, n - k)
    else:  # greater
        hi = 1.0
        if k == 0:
            lo = 0.0
        elif k == n:
            lo = math.exp(math.log(alpha) / n)  # alpha^(1/n)
        else:
            lo = beta_quantile(alpha, k, n - k + 1)
    return float(lo), float(hi)


def interval_guarantee(n, level: float = 0.95, alternative: str = "auto") -> dict:
    """What a clopper_pearson(k, n, level, alternative=...) procedure guarantees, for any true
    rate p: dict(coverage, upper_level, lower_level).

    coverage:    a lower bound on P(lo <= p <= hi), the pair as an interval;
    upper_level: a lower bound on P(p <= hi), hi alone as a one-sided upper bound;
    lower_level: a lower bound on P(lo <= p), lo alone as a one-sided lower bound.

    Exact procedures: two-sided (level, 1 - alpha/2, 1 - alpha/2), less (level, level, 1),
    greater (level, 1, level), alpha = 1 - level. "auto": (c, level, level) with
    c = 1 - 1.5 alpha when the two-sided upper bound at k = 1 is below 1/2 (then the two
    data-chosen one-sided ends cannot both lose more than alpha/2 at the same p) and
    c = 1 - 2 alpha otherwise (union of two one-sided level bounds). These are bounds, not the
    exact infimum (0.9251 at n = 50, level 0.95); tests/test_stats.py checks them against the
    exact coverage, summed from binomial probabilities.
    """
    _, n = _check_kn(0, n)
    level = _check_level(level)
    if alternative not in _ALTERNATIVES:
        raise ValueError(f"alternative must be one of {_ALTERNATIVES}, got {alternative!r}")
    alpha = 1.0 - level
    if alternative == "two-sided":
        return dict(coverage=level, upper_level=1.0 - alpha / 2, lower_level=1.0 - alpha / 2)
    if alternative == "less":
        return dict(coverage=level, upper_level=level, lower_level=1.0)
    if alternative == "greater":
        return dict(coverage=level, upper_level=1.0, lower_level=level)
    h1 = 1.0 if n == 1 else _beta_isf(alpha / 2, 2, n - 1)
    cov = 1.0 - 1.5 * alpha if h1 < 0.5 else 1.0 - 2.0 * alpha
    # rounded to 12 digits so that 0.95 gives 0.925, not 0.9249999999999999
    return dict(coverage=max(round(cov, 12), 0.0), upper_level=level, lower_level=level)


_EXACT_BITS = 4_000_000  # largest n * log2(denominator of rate) resolved in integer arithmetic


def _cdf_le_alpha(f: int, n: int, rate: float, alpha: float, alpha_exact) -> bool:
    """P(X <= f; n, rate) <= alpha, X ~ Binomial(n, rate), with rate and alpha taken as the
    exact binary numbers they are. Decided in float64 (binom_cdf, SciPy's betaincc) unless the
    two sides agree to 1e-8 (a tie or a near-tie); then in exact integer arithmetic when
    n * log2(denominator of rate) <= 4e6 bits (rate = 1/2: n up to 2e6; rate = 0.01, a 60-bit
    denominator: n up to 6.7e4), else in float64.

    The exact branch is hand-written on purpose: no float64 tail can decide a tie, and near one
    SciPy's is not enough either (with alpha on the 2^-53 grid either side of the exact tail,
    betaincc decided 13 of 256 sampled near-ties the wrong way, binom.cdf 57).
    """
    if f == 0:
        c = math.exp(n * math.log1p(-rate))  # (1 - rate)^n
    else:
        c = binom_cdf(f, n, rate)
    if c < alpha * (1.0 - 1e-8):
        return True
    if c > alpha * (1.0 + 1e-8):
        return False
    a, d = Fraction(rate).as_integer_ratio()  # rate = a / d, d a power of two
    if n * d.bit_length() > _EXACT_BITS:
        return c <= alpha
    b = d - a
    # sum_{j <= f} C(n, j) a^j b^(n-j) = b^(n-f) * sum_j C(n, j) a^j b^(f-j)
    inner, cnj, aj, bj = 0, 1, 1, b**f
    for j in range(f + 1):
        inner += cnj * aj * bj
        cnj = cnj * (n - j) // (j + 1)
        aj *= a
        bj //= b
    num = inner * b ** (n - f)
    an, ad = alpha_exact.as_integer_ratio()
    return num * ad <= an * d**n


def samples_needed(rate: float, confidence: float = 0.95, failures: int = 0) -> int:
    """Smallest n such that observing `failures` events in n runs bounds the true rate by
    `rate` at one-sided `confidence`: the one-sided ("less") Clopper-Pearson upper bound is
    <= rate, i.e. P(X <= failures; n, rate) <= 1 - confidence (an exact tie reaches the target).

    Zero failures: n = ceil(ln(1-confidence)/ln(1-rate)): 299 for 1 % at 95 %, 2995 for 0.1 %.
    rate and confidence are taken as the exact binary numbers they are (1 - confidence exactly);
    ties and near-ties (float64 sides within 1e-8) are decided in integer arithmetic, so e.g.
    samples_needed(0.5, 0.5, 10) = 21 (P(X <= 10; 21, 1/2) = 1/2 exactly).

    With failures > 0 this is the n for the one-sided bound: the default ("auto") interval of
    rate_with_ci reports the two-sided upper end at 0 < k < n, which is larger (it is the
    1 - (1-confidence)/2 quantile), so it can still be above `rate` at this n.
    """
    rate = float(rate)
    if not (0.0 < rate < 1.0):
        raise ValueError(f"rate must lie in (0, 1), got {rate}")
    confidence = _check_level(confidence, "confidence")
    if isinstance(failures, (bool, np.bool_)) or int(failures) != failures or failures < 0:
        raise ValueError(f"failures must be a non-negative integer, got {failures}")
    failures = int(failures)
    alpha_exact = 1 - Fraction(confidence)
    alpha = float(alpha_exact)

    # upper bound <= rate  <=>  P(X <= failures; n, rate) <= alpha; decreasing in n
    def ok(n):
        return _cdf_le_alpha(failures, n, rate, alpha, alpha_exact)

    if failures == 0:
        n = max(1, math.ceil(math.log(alpha) / math.log1p(-rate)))
        while n > 1 and ok(n - 1):
            n -= 1
        while not ok(n):
            n += 1
        return int(n)

    lo = failures + 1
    hi = max(lo, 2 * math.ceil((failures + 1) / rate))
    while not ok(hi):
        hi *= 2
    if ok(lo):
        return lo
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return int(hi)


def rate_with_ci(mask, level: float = 0.95, *, valid=None, alternative: str = "auto") -> dict:
    """Rate of True in a boolean mask with its Clopper-Pearson interval.

    valid: optional boolean mask of the samples that count (others are left out of n).
    alternative: as in clopper_pearson; the default "auto" is NOT an exact two-sided
    procedure (see there): with it, quote hi as a level upper bound and lo as a level lower
    bound, and (lo, hi) as an interval only at its "coverage".
    Returns dict with
      k, n, rate, lo, hi, level, method ("clopper-pearson");
      procedure:   the alternative asked for ("auto", "two-sided", "less", "greater");
      alternative: the one used for this k ("two-sided", "less" or "greater");
      one_sided:   alternative != "two-sided";
      interval:    in words, e.g. "two-sided", "one-sided upper bound (k = 0)",
                   "two-sided ends of the auto procedure (0 < k < n)";
      coverage, upper_level, lower_level: what the procedure guarantees for every true rate
                   (interval_guarantee): P(lo <= p <= hi), P(p <= hi), P(lo <= p) at least.
    """
    m = np.asarray(mask)
    if m.dtype != bool:
        if not np.all(np.isin(m, (0, 1))):
            raise ValueError("mask must be boolean (or 0/1)")
        m = m.astype(bool)
    m = m.reshape(-1)
    if valid is not None:
        v = np.asarray(valid, dtype=bool).reshape(-1)
        if v.shape != m.shape:
            raise ValueError(f"valid has shape {v.shape}, mask has {m.shape}")
        m = m[v]
    n = int(m.size)
    if n == 0:
        raise ValueError("rate_with_ci needs at least one sample (n = 0)")
    k = int(m.sum())
    lo, hi = clopper_pearson(k, n, level, alternative=alternative)
    eff = alternative
    if alternative == "auto":
        eff = "less" if k == 0 else ("greater" if k == n else "two-sided")
        if k == 0:
            interval = "one-sided upper bound (auto, k = 0)"
        elif k == n:
            interval = "one-sided lower bound (auto, k = n)"
        else:
            interval = "two-sided ends of the auto procedure (0 < k < n)"
    else:
        interval = {"two-sided": "two-sided", "less": "one-sided upper bound",
                    "greater": "one-sided lower bound"}[alternative]
    g = interval_guarantee(n, level, alternative)
    return dict(
        k=k,
        n=n,
        rate=k / n,
        lo=lo,
        hi=hi,
        level=float(level),
        method="clopper-pearson",
        one_sided=eff != "two-sided",
        alternative=eff,
        procedure=alternative,
        interval=interval,
        coverage=g["coverage"],
        upper_level=g["upper_level"],
        lower_level=g["lower_level"],
    )


def describe_rate(r: dict, what: str = "events") -> str:
    """Plain words for a rate_with_ci dict, claiming only what its procedure guarantees.

    One-sided results say "upper bound" / "lower bound" at the level; a "two-sided" procedure
    says "CI [lo, hi]" at the level; the two-sided ends of the "auto" procedure (0 < k < n)
    are called one-sided level bounds each, with the pair's guaranteed coverage (e.g. "95 %
    bounds [0.0123, 0.0456], each one-sided; together >= 92.5 %"), since (lo, hi) of "auto" is
    not a level two-sided interval.
    """
    pct = 100 * r["level"]
    k, n = r["k"], r["n"]
    eff = r.get("alternative", "less" if k == 0 else ("greater" if k == n else "two-sided"))
    proc = r.get("procedure", "auto")
    head = f"{k}/{n} {what}"
    if eff == "less":
        rate = "" if k == 0 else f" (rate {r['rate']:.3g})"
        return f"{head}{rate}; {pct:g} % upper bound on the rate {r['hi']:.3g}"
    if eff == "greater":
        rate = "" if k == n else f" (rate {r['rate']:.3g})"
        return f"{head}{rate}; {pct:g} % lower bound on the rate {r['lo']:.3g}"
    if proc == "two-sided":
        return f"{head} (rate {r['rate']:.3g}, {pct:g} % CI [{r['lo']:.3g}, {r['hi']:.3g}])"
    cov = r.get("coverage")
    if cov is None:
        cov = interval_guarantee(n, r["level"], "auto")["coverage"]
    return (
        f"{head} (rate {r['rate']:.3g}; {pct:g} % bounds [{r['lo']:.3g}, {r['hi']:.3g}], "
        f"each one-sided; together >= {100 * cov:.3g} %)"
    )


def percentiles(x, qs=(5, 50, 95), *, level: float | None = 0.95) -> dict:
    """Percentiles of the finite values of x, with the sample count they rest on.

    Returns dict(q=[...], value=[...], n=finite count, n_nonfinite=...). With `level`, also a
    distribution-free confidence interval for each percentile from order statistics
    (ranks from the binomial distribution; NaN where n is too small for that level).
    """
    a = np.asarray(x, dtype=float).reshape(-1)
    finite = np.isfinite(a)
    vals = np.sort(a[finite])
    n = int(vals.size)
    qs = [float(q) for q in np.atleast_1d(qs)]
    for q in qs:
        if not (0.0 <= q <= 100.0):
            raise ValueError(f"percentiles: q must lie in [0, 100], got {q}")
    out = dict(q=qs, n=n, n_nonfinite=int(a.size - n))
    if n == 0:
        out["value"] = [float("nan")] * len(qs)
        if level is not None:
            out["lo"] = [float("nan")] * len(qs)
            out["hi"] = [float("nan")] * len(qs)
        return out
    out["value"] = [float(v) for v in np.percentile(vals, qs)]
    if level is not None:
        level = _check_level(level)
        alpha = 1.0 - level
        los, his = [], []
        for q in qs:
            p = q / 100.0
            # largest l with P(X < l) <= alpha/2, smallest u with P(X >= u) <= alpha/2,
            # X ~ Bin(n, p) the number of samples below the true quantile (1-based ranks)
            lo_rank = None
            hi_rank = None
            if 0.0 < p < 1.0:
                lo_rank = _binom_quantile_rank(n, p, alpha / 2, lower=True)
                hi_rank = _binom_quantile_rank(n, p, alpha / 2, lower=False)
            los.append(float(vals[lo_rank - 1]) if lo_rank else float("nan"))
            his.append(float(vals[hi_rank - 1]) if hi_rank else float("nan"))
        out["lo"] = los
        out["hi"] = his
        out["level"] = level
    return out


def _binom_quantile_rank(n, p, tail, lower):
    """Order-statistic rank r (1..n) bounding the p-quantile with coverage 1 - tail on its side.

    lower: largest r with P(Bin(n,p) <= r-1) <= tail  (so X_(r) <= q with prob >= 1-tail).
    upper: smallest r with P(Bin(n,p) >= r) <= tail   (so X_(r) >= q with prob >= 1-tail).
    None when no such rank exists within 1..n.
    """
    if lower:
        best = None
        lo, hi = 1, n
        # P(Bin <= r-1) is increasing in r: find largest r with cdf(r-1) <= tail
        while lo <= hi:
            mid = (lo + hi) // 2
            if binom_cdf(mid - 1, n, p) <= tail:
                best = mid
                lo = mid + 1
            else:
                hi = mid - 1
        return best
    best = None
    lo, hi = 1, n
    # P(Bin >= r) = P(Bin > r-1), decreasing in r: smallest r with it <= tail
    while lo <= hi:
        mid = (lo + hi) // 2
        if _binom_sf(mid - 1, n, p) <= tail:
            best = mid
            hi = mid - 1
        else:
            lo = mid + 1
    return best
