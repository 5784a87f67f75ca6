"""Gaussian RBF basis (2.6): varpi_i(chi) = exp(-||chi - iota_i||^2 / (2 w^2)), chi in R^6.

The basis is a small pytree (centres (P, n), width ()); its size P is static through the
array shape. S = ||varpi||^2 = sum_i exp(-||chi - iota_i||^2 / w^2) is what the scalar
law needs.

The paper's centres lie on the diagonal, iota_i = c_i * 1 (`DiagonalBasis`, a `Basis` subclass
with the same fields, kept through jit as the pytree's node type). For them the squared distance
splits exactly into the part across the diagonal and the part along it,

    ||chi - c_i 1||^2 = r^2 + n (m - c_i)^2,   m = mean(chi),  r^2 = sum_j (chi_j - m)^2,

two sums of non-negative terms: no cancellation (the expansion ||chi||^2 - 2 c_i sum(chi) +
n c_i^2, which a general basis uses, loses ~||chi||^2 ulps of the exponent: on tests/test_basis.py's
points S's exponent is off by up to 6.3e-5 per unit in float32 with it, 7e-6 with the split).
With evenly spaced centres (``paper_basis``: c_i = low + i d) the terms of S fall off as
exp(-a k^2), a = n d^2 / w^2, k centres away from the nearest one: when a >= 3 (the paper's
basis: a = 8.64) every centre but the 8 nearest c_i to m contributes less than 2e-21 of S, far below
float64 rounding, and S is summed over those 8 only (`WindowedBasis`: 8 exponentials instead of
P = 16; the bare kernel 1.38x / 1.57x faster in float32 / float64, simulate_batch 1.21x / 1.47x,
benchmarks/basis_window.py). ``paper_basis`` chooses that form from its numbers; any other basis
keeps the sum over every centre.

Speed (measured, benchmarks/): the sums over the n components of chi are written out term by
term, so that under vmap they stay inside one elementwise XLA fusion instead of becoming small
dot/reduce ops over a minor axis of length n.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Basis(NamedTuple):
    centres: jnp.ndarray  # (P, 6)
    width: jnp.ndarray  # ()

    @property
    def size(self) -> int:
        return int(self.centres.shape[0])


class DiagonalBasis(Basis):
    """A Basis whose every centre is c_i * ones(n) (the paper's [choice]); same fields and values.

    A marker for the diagonal forms of `_log_features`; `_replace` returns a plain Basis, since
    new centres need not be diagonal.
    """

    __slots__ = ()

    def _replace(self, **kw) -> Basis:
        return Basis(**{**self._asdict(), **kw})


WINDOW = 8  # centres summed in S by a WindowedBasis
WINDOW_MIN_DECAY = 3.0  # a = n d^2 / w^2 from which the other centres are negligible (module docstring)


class WindowedBasis(DiagonalBasis):
    """A DiagonalBasis with evenly spaced c_i (centres[i] = centres[0] + i * (centres[1] - centres[0]))
    and P > WINDOW centres that fall off fast enough (a >= WINDOW_MIN_DECAY) for S to be the sum over
    the WINDOW centres nearest the diagonal projection of chi. Made by ``diagonal_basis`` only."""

    __slots__ = ()


def diagonal_basis(count: int, low: float, high: float, width: float, dim: int) -> Basis:
    """Centres c_i * ones(dim), c_i evenly spaced in [low, high] (one centre: their midpoint), width w:
    a WindowedBasis when its terms fall off fast enough, else a DiagonalBasis."""
    if count < 1:
        raise ValueError(f"basis.count must be >= 1, got {count}")
    if not width > 0:
        raise ValueError(f"basis.width must be > 0, got {width}")
    c = np.linspace(low, high, count) if count > 1 else np.array([(low + high) / 2])
    dtype = jnp.result_type(float)
    step = (high - low) / (count - 1) if count > 1 else 0.0
    windowed = count > WINDOW and dim * step * step / (width * width) >= WINDOW_MIN_DECAY
    cls = WindowedBasis if windowed else DiagonalBasis
    return cls(jnp.asarray(np.repeat(c[:, None], dim, axis=1), dtype), jnp.asarray(width, dtype))


def paper_basis(count: int = 16, low: float = -9.0, high: float = 9.0, width: float = 1.0) -> Basis:
    """The paper's centres [choice]: iota_i = c_i * ones(6), c_i evenly spaced in [low, high]."""
    return diagonal_basis(count, low, high, width, 6)


def grid_basis(per_axis: int = 2, low: float = -9.0, high: float = 9.0, width: float = 1.0) -> Basis:
    """A full tensor grid: per_axis points on each of the 6 input axes (per_axis**6 centres)."""
    if per_axis < 1:
        raise ValueError(f"basis.per_axis must be >= 1, got {per_axis}")
    if not width > 0:
        raise ValueError(f"basis.width must be > 0, got {width}")
    axis = np.linspace(low, high, per_axis) if per_axis > 1 else np.array([(low + high) / 2])
    mesh = np.stack(np.meshgrid(*([axis] * 6), indexing="ij"), axis=-1).reshape(-1, 6)
    return Basis(jnp.asarray(mesh, dtype=jnp.result_type(float)), jnp.asarray(width, jnp.result_type(float)))


def make_basis(kind: str = "diagonal", **kw) -> Basis:
    if kind == "diagonal":
        return paper_basis(**kw)
    if kind == "grid":
        return grid_basis(**kw)
    raise ValueError(f"basis.kind must be 'diagonal' or 'grid', got {kind!r}")


def _comp_sum(terms):
    out = terms[0]
    for x in terms[1:]:
        out = out + x
    return out


def _diagonal_split(chi):
    """(m, r^2): the mean of chi and sum_j (chi_j - m)^2, for ||chi - c 1||^2 = r^2 + n (m - c)^2."""
    n = chi.shape[0]
    m = _comp_sum([chi[j] for j in range(n)]) / n
    return m, _comp_sum([(chi[j] - m) * (chi[j] - m) for j in range(n)])


def _log_features(basis: Basis, chi: jnp.ndarray, scale) -> jnp.ndarray:
    """-scale ||chi - iota_i||^2 for every centre, (P,). A DiagonalBasis: -scale (r^2 + n (m - c_i)^2)
    (module docstring; 4 flops per centre and sample). A general basis: the expansion
    ||chi||^2 - 2 iota_i.chi + ||iota_i||^2, clamped <= 0 (roundoff), its per-centre constants
    2 scale iota_i and scale ||iota_i||^2 independent of the sample (computed once per batch
    under vmap)."""
    c = basis.centres
    n = chi.shape[0]
    if isinstance(basis, DiagonalBasis):
        m, r2 = _diagonal_split(chi)
        off = m - c[:, 0]
        return -scale * (r2 + n * (off * off))
    q = scale * _comp_sum([chi[j] * chi[j] for j in range(n)])
    a = (2.0 * scale) * c
    lin = _comp_sum([a[:, j] * chi[j] for j in range(n)])
    return jnp.minimum(lin - scale * jnp.sum(c * c, axis=-1), q) - q


def features(basis: Basis, chi: jnp.ndarray) -> jnp.ndarray:
    """varpi(chi), (P,)   (2.6)"""
    return jnp.exp(_log_features(basis, chi, 0.5 / basis.width**2))


def sq_norm(basis: Basis, chi: jnp.ndarray) -> jnp.ndarray:
    """S = ||varpi(chi)||^2 = sum_i exp(-||chi - iota_i||^2 / w^2), ()   (2.6)"""
    scale = 1.0 / basis.width**2
    if not isinstance(basis, WindowedBasis):
        return jnp.sum(jnp.exp(_log_features(basis, chi, scale)))
    # the WINDOW centres j0 .. j0 + WINDOW - 1 around m's position (m - c_0) / d on the grid: the
    # 3 below and 4 above it, moved inside [0, P); one (WINDOW,) exp and sum (a vector fusion)
    c0, d = basis.centres[0, 0], basis.centres[1, 0] - basis.centres[0, 0]
    m, r2 = _diagonal_split(chi)
    j0 = jnp.clip(jnp.floor((m - c0) / d) - (WINDOW // 2 - 1), 0, basis.size - WINDOW)
    # m - c_i of the window's centres, from the first one's offset (small: no large cancellation)
    off = (m - (c0 + j0 * d)) - jnp.arange(WINDOW, dtype=chi.dtype) * d
    return jnp.sum(jnp.exp(-scale * (r2 + chi.shape[0] * (off * off))))
