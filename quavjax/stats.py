"""Statistics for Monte Carlo rates: exact binomial (Clopper-Pearson) intervals, the sample
size a target rate needs, rates of boolean masks, percentiles with their sample counts.

NumPy only (no SciPy at run time). The regularised incomplete beta function is evaluated with
the Lentz continued fraction (as in Numerical Recipes, betacf) and inverted by bisection, which
is monotone and cannot fail to converge.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "betainc",
    "beta_quantile",
    "binom_cdf",
    "clopper_pearson",
    "samples_needed",
    "rate_with_ci",
    "percentiles",
    "describe_rate",
]


def _check_level(level, name="level"):
    level = float(level)
    if not (0.0 < level < 1.0):
        raise ValueError(f"{name} must lie in (0, 1), got {level}")
    return level


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c = 1.0
    d = 1.0 - qab * x / qap
    d = tiny if abs(d) < tiny else d
    d = 1.0 / d
    h = d
    max_iter = 10_000 + int(20 * math.sqrt(max(a, b)))
    for m in range(1, max_iter + 1):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            return h
    raise RuntimeError(f"betainc continued fraction did not converge (a={a}, b={b}, x={x})")


def _stirling_corr(x: float) -> float:
    """lgamma(x) - [(x - 1/2) log x - x + log(2 pi)/2], accurate for x >= 10."""
    r = 1.0 / (x * x)
    return (1.0 / 12 - r * (1.0 / 360 - r * (1.0 / 1260 - r * (1.0 / 1680 - r / 1188)))) / x


_BIG = 10.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _log_front(a: float, b: float, x: float, y: float) -> float:
    """log[ x^a y^b / B(a, b) ], y = 1 - x, without the cancellation of large lgammas."""
    if a >= _BIG and b >= _BIG:
        s = a + b
        lam = s * x - a  # = b - s*y
        return (
            a * math.log1p(lam / a)
            + b * math.log1p(-lam / b)
            + 0.5 * math.log(a * b / s)
            - _HALF_LOG_2PI
            - (_stirling_corr(a) + _stirling_corr(b) - _stirling_corr(a + b))
        )
    small, large = (a, b) if a < b else (b, a)
    if large >= _BIG:
        # lgamma(large + small) - lgamma(large) by Stirling, no cancellation of O(large log large)
        d = (
            (large - 0.5) * math.log1p(small / large)
            + small * math.log(large + small)
            - small
            + _stirling_corr(large + small)
            - _stirling_corr(large)
        )
        return a * math.log(x) + b * math.log(y) + d - math.lgamma(small)
    return (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(y)
    )


def betainc(a: float, b: float, x: float, y: float | None = None) -> float:
    """Regularised incomplete beta I_x(a, b) for a, b > 0, x in [0, 1] (scalar, float64).

    y: optionally 1 - x given exactly (avoids losing digits when x is close to 1).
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
    front = math.exp(_log_front(a, b, x, y))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, y) / b


def beta_quantile(q: float, a: float, b: float) -> float:
    """x with I_x(a, b) = q, by bisection (I_x is increasing in x)."""
    q = float(q)
    if not (0.0 <= q <= 1.0):
        raise ValueError(f"beta_quantile needs q in [0, 1], got {q}")
    if q == 0.0:
        return 0.0
    if q == 1.0:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if betainc(a, b, mid) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


def binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p) = I_{1-p}(n-k, k+1)."""
    k, n, p = int(k), int(n), float(p)
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    return betainc(n - k, k + 1, 1.0 - p, p)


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
                   one-sided lower bound (1-level)^(1/n): with no events the lower end is 0
                   exactly, so all of alpha goes to the side that is informative.
    """
    k, n = _check_kn(k, n)
    level = _check_level(level)
    if alternative not in ("auto", "two-sided", "less", "greater"):
        raise ValueError(
            f"alternative must be 'auto', 'two-sided', 'less' or 'greater', got {alternative!r}"
        )
    alpha = 1.0 - level
    if alternative == "auto":
        alternative = "less" if k == 0 else ("greater" if k == n else "two-sided")
    if alternative == "two-sided":
        lo = 0.0 if k == 0 else beta_quantile(alpha / 2, k, n - k + 1)
        hi = 1.0 if k == n else beta_quantile(1 - alpha / 2, k + 1, n - k)
    elif alternative == "less":
        lo = 0.0
        if k == n:
            hi = 1.0
        elif k == 0:
            hi = -math.expm1(math.log(alpha) / n)  # 1 - alpha^(1/n), exact
        else:
            hi = beta_quantile(level, k + 1, n - k)
    else:  # greater
        hi = 1.0
        if k == 0:
            lo = 0.0
        elif k == n:
            lo = math.exp(math.log(alpha) / n)  # alpha^(1/n)
        else:
            lo = beta_quantile(alpha, k, n - k + 1)
    return float(lo), float(hi)


def samples_needed(rate: float, confidence: float = 0.95, failures: int = 0) -> int:
    """Smallest n such that observing `failures` events in n runs bounds the true rate below
    `rate` at one-sided `confidence` (Clopper-Pearson upper bound <= rate).

    Zero failures: n = ceil(ln(1-confidence)/ln(1-rate)): 299 for 1 % at 95 %, 2995 for 0.1 %.
    """
    rate = float(rate)
    if not (0.0 < rate < 1.0):
        raise ValueError(f"rate must lie in (0, 1), got {rate}")
    confidence = _check_level(confidence, "confidence")
    if int(failures) != failures or failures < 0:
        raise ValueError(f"failures must be a non-negative integer, got {failures}")
    failures = int(failures)
    alpha = 1.0 - confidence
    if failures == 0:
        n = math.ceil(math.log(alpha) / math.log1p(-rate))
        # guard against rounding at the boundary
        while n > 1 and -math.expm1(math.log(alpha) / (n - 1)) <= rate:
            n -= 1
        while -math.expm1(math.log(alpha) / n) > rate:
            n += 1
        return int(n)

    # upper bound <= rate  <=>  P(X <= failures; n, rate) <= alpha; decreasing in n
    def ok(n):
        return binom_cdf(failures, n, rate) <= alpha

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
    Returns dict(k, n, rate, lo, hi, level, method, one_sided).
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
    )


def describe_rate(r: dict, what: str = "events") -> str:
    """Plain words for a rate_with_ci dict."""
    pct = 100 * r["level"]
    if r["k"] == 0:
        return (
            f"0/{r['n']} {what}; {pct:g} % upper bound on the rate {r['hi']:.3g}"
        )
    if r["k"] == r["n"]:
        return f"{r['n']}/{r['n']} {what}; {pct:g} % lower bound on the rate {r['lo']:.3g}"
    return (
        f"{r['k']}/{r['n']} {what} (rate {r['rate']:.3g}, {pct:g} % CI "
        f"[{r['lo']:.3g}, {r['hi']:.3g}])"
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
    # P(Bin >= r) = 1 - cdf(r-1), decreasing in r: smallest r with 1 - cdf(r-1) <= tail
    while lo <= hi:
        mid = (lo + hi) // 2
        if 1.0 - binom_cdf(mid - 1, n, p) <= tail:
            best = mid
            hi = mid - 1
        else:
            lo = mid + 1
    return best
