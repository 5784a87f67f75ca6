"""Sampling designs and ``sample(spec, n, seed)``: NumPy / SciPy, float64, deterministic in the seed.

Every design first makes points u in [0, 1)^d (d = the spec's drawn dimensions), then maps
each column through its distribution's inverse CDF, so random, Latin hypercube and Sobol
draws share one code path:

- random: i.i.d. uniforms from ``numpy.random.default_rng(seed)``, drawn row by row, so the
  first m rows of an n-sample draw equal an m-sample draw with the same seed.
- lhs: Latin hypercube (McKay, Beckman & Conover 1979), ``scipy.stats.qmc.LatinHypercube``
  seeded with ``numpy.random.default_rng(seed)``: one random permutation of the n strata per
  dimension, a uniform position inside each stratum.
- sobol: ``scipy.stats.qmc.Sobol`` with 32 bits (Joe & Kuo direction numbers, Gray-code
  order, up to 2^32 points and 21201 dimensions), scrambled by SciPy's random linear matrix
  scramble plus digital shift (LMS, Matousek 1998) drawn from
  ``numpy.random.default_rng(seed)``. The scramble keeps every (t, m, s)-net property: for
  n = 2^m each 1-D projection has exactly one point in each of the n intervals
  [k/n, (k+1)/n). Point i depends only on i and the seed (``start`` fast-forwards).
- grid: full factorial; uniform / loguniform levels include both ends; normal and
  truncnormal levels are the quantiles (k + 1/2)/L; a choice's levels are its values.
"""

from __future__ import annotations

import math
import warnings
from typing import Optional

import numpy as np
from scipy.special import ndtr
from scipy.stats import qmc

from ..params import VECTOR_FIELDS, Params, check_params, field_names
from ..reference import make_reference
from ..stats import ndtri
from .spec import Dist, UncertaintySpec

# --- inverse CDFs ----------------------------------------------------------------------------

# the normal quantile is stats.ndtri (scipy.special.ndtri, -inf / +inf at 0 / 1)


def _ncdf(x: float) -> float:
    """Standard normal CDF (scipy.special.ndtr)."""
    return float(ndtr(x))


def transform(dist: Dist, u: np.ndarray) -> np.ndarray:
    """Map uniforms u in [0, 1) through the inverse CDF of ``dist`` (float64)."""
    u = np.asarray(u, dtype=np.float64)
    # keep u strictly inside (0, 1) for the unbounded quantiles
    eps = 2.0**-53
    k = dist.kind
    if k == "fixed":
        return np.full(u.shape, dist.value)
    if k == "uniform":
        return np.minimum(dist.low + (dist.high - dist.low) * u, dist.high)
    if k == "loguniform":
        a, b = math.log(dist.low), math.log(dist.high)
        return np.clip(np.exp(a + (b - a) * u), dist.low, dist.high)
    if k == "normal":
        return dist.mean + dist.std * ndtri(np.clip(u, eps, 1 - eps))
    if k == "truncnormal":
        a = (dist.low - dist.mean) / dist.std
        b = (dist.high - dist.mean) / dist.std
        flip = a > 0  # both bounds in the upper tail: sample the mirror image for accuracy
        if flip:
            a, b, u = -b, -a, 1.0 - u
        fa, fb = _ncdf(a), _ncdf(b)
        z = ndtri(np.clip(fa + (fb - fa) * u, max(fa, 1e-300), fb))
        z = np.clip(z, a, b)
        if flip:
            z = -z
        return np.clip(dist.mean + dist.std * z, dist.low, dist.high)
    if k == "choice":
        vals = np.asarray(dist.values, dtype=np.float64)
        idx = np.minimum((u * len(vals)).astype(np.int64), len(vals) - 1)
        return vals[idx]
    raise ValueError(f"unknown distribution kind {k!r}")


def grid_levels(dist: Dist, points: int) -> np.ndarray:
    """The levels of one dimension in a full-factorial design."""
    k = dist.kind
    L = dist.points or points
    if k == "fixed":
        return np.array([dist.value])
    if k == "choice":
        return np.asarray(dist.values, dtype=np.float64)
    if k == "uniform":
        return np.linspace(dist.low, dist.high, L) if L > 1 else np.array([(dist.low + dist.high) / 2])
    if k == "loguniform":
        return np.geomspace(dist.low, dist.high, L) if L > 1 else np.array([math.sqrt(dist.low * dist.high)])
    return transform(dist, (np.arange(L) + 0.5) / L)


# --- point sets in [0, 1)^d ------------------------------------------------------------------

SOBOL_BITS = 32
SOBOL_MAX_DIM = int(qmc.Sobol.MAXDIM)


def _qmc_engine(cls, d: int, seed, **kw):
    """A scipy.stats.qmc engine drawing from numpy.random.default_rng(seed) (SciPy >= 1.15 takes
    it as ``rng``, older releases as ``seed``)."""
    gen = np.random.default_rng(seed)
    try:
        return cls(d, rng=gen, **kw)
    except TypeError:
        return cls(d, seed=gen, **kw)


def _draw(engine, n: int) -> np.ndarray:
    with warnings.catch_warnings():
        # n need not be a power of 2 here (the balance of a net is then partial, as documented)
        warnings.filterwarnings("ignore", message=".*balance properties of Sobol", category=UserWarning)
        return np.asarray(engine.random(n), dtype=np.float64)


def sobol_points(n: int, d: int, seed: Optional[int], *, scramble: bool = True, start: int = 0) -> np.ndarray:
    """Points start .. start + n - 1 of the (scrambled) Sobol sequence, (n, d) float64 in [0, 1):
    scipy.stats.qmc.Sobol(d, scramble=scramble, bits=32), its scramble drawn from
    numpy.random.default_rng(seed) (seed None: fresh entropy; ignored when scramble=False),
    fast-forwarded by ``start``, so a later start continues the same sequence (chunks drawn with
    start = 0, m, 2m, ... concatenate to the full draw). Skipping is linear in start, about
    5 ns per point at d = 12, a few per cent of drawing those points."""
    n, d, start = int(n), int(d), int(start)
    if d > SOBOL_MAX_DIM:
        raise ValueError(f"the Sobol design supports at most {SOBOL_MAX_DIM} drawn dimensions, got {d}")
    if n < 0 or start < 0:
        raise ValueError(f"sobol_points needs n >= 0 and start >= 0, got n={n}, start={start}")
    if start + n > 2**SOBOL_BITS:
        raise ValueError(f"the Sobol design supports at most 2^{SOBOL_BITS} points, got {start + n}")
    if d == 0 or n == 0:
        return np.zeros((n, d))
    if scramble:
        eng = _qmc_engine(qmc.Sobol, d, seed, scramble=True, bits=SOBOL_BITS)
    else:
        eng = qmc.Sobol(d, scramble=False, bits=SOBOL_BITS)
    if start:
        eng.fast_forward(start)
    return _draw(eng, n)


def lhs_points(n: int, d: int, seed: Optional[int]) -> np.ndarray:
    """Latin hypercube (n, d): scipy.stats.qmc.LatinHypercube seeded with
    numpy.random.default_rng(seed) (seed None: fresh entropy); column j = (perm_j - U) / n,
    perm_j a random permutation of 1..n, U uniform in [0, 1), so each column has one point in
    each of the n strata (a point is 1.0 only where U is 0, probability 2^-53; ``transform``
    maps u = 1 to the upper end of the support)."""
    n, d = int(n), int(d)
    if d == 0 or n == 0:
        return np.zeros((n, d))
    return _draw(_qmc_engine(qmc.LatinHypercube, d, seed), n)


def random_points(n: int, d: int, seed: Optional[int]) -> np.ndarray:
    return np.random.default_rng(seed).random((n, d))


# --- sample ----------------------------------------------------------------------------------


def _check_seed(seed):
    if seed is None:
        raise ValueError("seed must be an int >= 0 (a run must be reproducible from its seed), got None")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    return int(seed)


def grid_size(spec: UncertaintySpec) -> int:
    spec = UncertaintySpec.from_dict(spec) if not isinstance(spec, UncertaintySpec) else spec.validate()
    return int(np.prod([len(grid_levels(dd, spec.grid_points)) for _, _, dd in spec.dimensions()], dtype=np.int64))


def unit_points(spec: UncertaintySpec, n: int, seed: int) -> np.ndarray:
    """The design's points in [0, 1)^d before the inverse CDFs (not used by ``grid``)."""
    d = len(spec.dimensions())
    if spec.design == "random":
        return random_points(n, d, seed)
    if spec.design == "lhs":
        return lhs_points(n, d, seed)
    if spec.design == "sobol":
        return sobol_points(n, d, seed)
    raise ValueError(f"design {spec.design!r} has no unit points")


def check_size(spec: UncertaintySpec, n, *, where: str = "n") -> int:
    """The sample count n of a validated spec's design (for ``grid``: None or exactly the grid's
    size), or ValueError naming ``where``. Draws nothing."""
    if spec.design == "grid":
        levels = [len(grid_levels(dd, spec.grid_points)) for _, _, dd in spec.dimensions()]
        size = int(np.prod(levels, dtype=np.int64))
        if n is None:
            n = size
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n != size:
            shape = " x ".join(str(lv) for lv in levels) or "1"
            raise ValueError(f"{where} must equal the grid's size {size} ({shape} levels) for design 'grid', got {n!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{where} must be an int >= 1, got {n!r}")
    if spec.design == "sobol" and n > 2**SOBOL_BITS:
        raise ValueError(f"{where}: the Sobol design supports at most 2^{SOBOL_BITS} points, got {n}")
    return int(n)


def bytes_per_sample(spec: UncertaintySpec) -> int:
    """Host memory ``sample`` needs per sample at its peak (float64): the arrays of the fields
    the spec touches, the design's unit points and the transformed draws."""
    width = sum(3 if f in VECTOR_FIELDS else 1 for f in spec.fields)
    return 8 * (width + 2 * len(spec.dimensions()))


def sample(spec, n: Optional[int], seed: int, base: Optional[Params] = None, *, reference=None) -> Params:
    """A Params batch of n samples (leading axis n on every leaf; NumPy float64 leaves; the
    fields the spec does not touch are read-only broadcast views of the base value).

    spec: an UncertaintySpec or its dict form (validated). n: sample count (for design
    ``grid``, None or exactly the grid's size). seed: int >= 0; the same seed gives the same
    samples. base: the Params whose values the undrawn fields keep (default: the paper values).
    reference: the reference (None = the paper's helix, a dict, or an object) used by
    p0_mode / v0_mode = "relative" (p0 = p_r(0) + draw, v0 = dp_r(0) + draw).
    """
    spec = spec.validate() if isinstance(spec, UncertaintySpec) else UncertaintySpec.from_dict(spec)
    seed = _check_seed(seed)
    dims = spec.dimensions()
    n = check_size(spec, n)
    if spec.design == "grid":
        levels = [grid_levels(dd, spec.grid_points) for _, _, dd in dims]
    base = Params() if base is None else base  # the paper values, in float64
    batched_base = any(np.ndim(getattr(base, f)) > (f in VECTOR_FIELDS) for f in field_names())
    check_params(base, where="base", batched=batched_base)  # every value in its range
    if reference is not None:
        make_reference(reference)  # a bad reference is named even where no mode reads it
    cols: dict[str, np.ndarray] = {}
    for f in field_names():
        v = np.asarray(getattr(base, f), dtype=np.float64)
        target = (n, 3) if f in VECTOR_FIELDS else (n,)
        if v.shape not in ((), (3,)) and v.shape != target:
            raise ValueError(f"base.{f} must be unbatched (shape () or (3,)), got shape {v.shape}")
        cols[f] = np.broadcast_to(v, target)  # read-only view: undrawn fields cost no memory
    for name in spec.fields:  # fields the spec touches get their own array
        cols[name] = np.array(cols[name], dtype=np.float64)
    # fixed entries (including fixed axes) overwrite the base
    for name, fs in spec.fields.items():
        if fs.axes is not None:
            for i, a in enumerate(fs.axes):
                if a.is_fixed:
                    cols[name][:, i] = a.value
        elif fs.dist.is_fixed:
            cols[name][...] = fs.dist.value
    if dims:
        if spec.design == "grid":
            mesh = np.meshgrid(*levels, indexing="ij")
            draws = [m.reshape(-1) for m in mesh]
        else:
            u = unit_points(spec, n, seed)
            draws = [transform(dd, u[:, j]) for j, (_, _, dd) in enumerate(dims)]
        for (name, axis, _), x in zip(dims, draws):
            if name in VECTOR_FIELDS and axis is None:
                cols[name][:] = x[:, None]
            elif axis is None:
                cols[name][:] = x
            else:
                cols[name][:, axis] = x
    # relative initial conditions: the spec's entry (drawn or fixed) is an offset
    pr = dpr = None
    if any(getattr(spec, f"{f}_mode") == "relative" and f in spec.fields for f in ("p0", "v0")):
        pr, dpr, _ = make_reference(reference)(0.0)
    if spec.p0_mode == "relative" and "p0" in spec.fields:
        cols["p0"] += np.asarray(pr, dtype=np.float64)
    if spec.v0_mode == "relative" and "v0" in spec.fields:
        cols["v0"] += np.asarray(dpr, dtype=np.float64)
    if spec.psi0_mode == "relative" and "psi0" in spec.fields:
        cols["psi0"] += float(np.asarray(base.psi0))
    return Params(**cols)
