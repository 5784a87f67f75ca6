"""Gaussian RBF basis (2.6): varpi_i(chi) = exp(-||chi - iota_i||^2 / (2 w^2)), chi in R^6.

The basis is a small pytree (centres (P, 6), width ()); its size P is static through the
array shape. S = ||varpi||^2 = sum_i exp(-||chi - iota_i||^2 / w^2) is what the scalar
law needs, computed as one (P,) exp of an expanded square (no (P, 6) temporary).

Speed (measured, benchmarks/): the sums over the 6 components of chi are written out term by
term, so that under vmap they stay inside one elementwise XLA fusion instead of becoming
small dot/reduce ops over a minor axis of length 6. The paper's diagonal centres
iota_i = c_i * 1 are a `DiagonalBasis` (a `Basis` subclass, same fields, kept through jit as
the pytree's node type): for it iota_i . chi = c_i * sum(chi), one multiply per centre.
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
    """A Basis whose every centre is c_i * ones(6) (the paper's [choice]); same fields and values.

    Only a marker for the fast path of `_log_features`; `_replace` returns a plain Basis, since new
    centres need not be diagonal.
    """

    __slots__ = ()

    def _replace(self, **kw) -> Basis:
        return Basis(**{**self._asdict(), **kw})


def paper_basis(count: int = 16, low: float = -9.0, high: float = 9.0, width: float = 1.0) -> Basis:
    """The paper's centres [choice]: iota_i = c_i * ones(6), c_i evenly spaced in [low, high]."""
    if count < 1:
        raise ValueError(f"basis.count must be >= 1, got {count}")
    if not width > 0:
        raise ValueError(f"basis.width must be > 0, got {width}")
    c = np.linspace(low, high, count) if count > 1 else np.array([(low + high) / 2])
    centres = np.repeat(c[:, None], 6, axis=1)
    return DiagonalBasis(jnp.asarray(centres, dtype=jnp.result_type(float)), jnp.asarray(width, jnp.result_type(float)))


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


def _log_features(basis: Basis, chi: jnp.ndarray, scale) -> jnp.ndarray:
    """-scale ||chi - iota_i||^2 for every centre, (P,), clamped <= 0 (roundoff), from the
    expansion ||chi||^2 - 2 iota_i.chi + ||iota_i||^2. The per-centre constants 2 scale iota_i
    and scale ||iota_i||^2 do not depend on the sample (computed once per batch under vmap),
    leaving 4 flops per centre and sample: one multiply-add, a min and a subtract."""
    c = basis.centres
    n = chi.shape[0]
    q = scale * _comp_sum([chi[j] * chi[j] for j in range(n)])
    a = (2.0 * scale) * c
    if isinstance(basis, DiagonalBasis):
        lin = a[:, 0] * _comp_sum([chi[j] for j in range(n)])  # iota_i . chi = c_i sum(chi)
    else:
        lin = _comp_sum([a[:, j] * chi[j] for j in range(n)])
    return jnp.minimum(lin - scale * jnp.sum(c * c, axis=-1), q) - q


def features(basis: Basis, chi: jnp.ndarray) -> jnp.ndarray:
    """varpi(chi), (P,)   (2.6)"""
    return jnp.exp(_log_features(basis, chi, 0.5 / basis.width**2))


def sq_norm(basis: Basis, chi: jnp.ndarray) -> jnp.ndarray:
    """S = ||varpi(chi)||^2 = sum_i exp(-||chi - iota_i||^2 / w^2), ()"""
    return jnp.sum(jnp.exp(_log_features(basis, chi, 1.0 / basis.width**2)))
