"""The uncertainty specification: which parameters are drawn, from what, by which design.

Plain frozen dataclasses that a Hydra structured config maps onto one-to-one::

    uncertainty:
      design: sobol             # random | lhs | sobol | grid
      p0_mode: relative         # absolute | relative (offset from the reference p_r(0))
      fields:
        kappa1: {kind: uniform, low: 1, high: 30}
        K:      {kind: uniform, low: 0, high: 1}          # each axis drawn independently
        m:      {kind: truncnormal, mean: 0.5, std: 0.05, low: 0.3, high: 0.7}
        p0:     {axes: [{kind: normal, mean: 0, std: 0.1}, {kind: fixed, value: 0}, {kind: fixed, value: 0}]}
        wind:   {dist: {kind: uniform, low: -1, high: 1}, shared: true}  # one draw for all axes

``UncertaintySpec.from_dict(d)`` accepts that nested dict (an ``OmegaConf.to_container``
of the config), also with the shorthands ``K: {kind: ..., ...}`` (one Dist), ``K: [d1, d2, d3]``
(per axis) and ``m: 0.45`` (fixed), and validates with messages naming the field and range.
Fields are checked against ``quavjax.params.field_names()`` at validation time (never a
hard-coded list), so parameters added to Params later can be drawn without touching this file.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Dict, List, Mapping, Optional

from ..params import VECTOR_FIELDS, check_support, field_names

KINDS = ("fixed", "uniform", "normal", "truncnormal", "loguniform", "choice")
DESIGNS = ("random", "lhs", "sobol", "grid")
IC_MODES = ("absolute", "relative")
AXES = ("x", "y", "z")

# Domain limits: a distribution whose support leaves its field's range (quavjax.params.RANGES,
# the ranges fixed values are held to) is rejected up front (params.check_support).


def _num(x, where):
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        try:
            import numpy as np

            if isinstance(x, np.generic) and np.isreal(x):
                return float(x)
        except Exception:  # pragma: no cover
            pass
        raise ValueError(f"{where} must be a number, got {x!r}")
    return float(x)


@dataclasses.dataclass(frozen=True)
class Dist:
    """One scalar distribution.

    kind: fixed (value) | uniform (low, high) | normal (mean, std) |
          truncnormal (mean, std, low, high; a missing bound is -inf / +inf) |
          loguniform (0 < low <= high) | choice (values, equally likely).
    points: levels of this dimension in a ``grid`` design (default: the spec's grid_points;
            a choice uses its values, a fixed value one level).
    """

    kind: str = "fixed"
    low: Optional[float] = None
    high: Optional[float] = None
    mean: Optional[float] = None
    std: Optional[float] = None
    values: Optional[List[float]] = None
    value: Optional[float] = None
    points: Optional[int] = None

    @property
    def is_fixed(self) -> bool:
        return self.kind == "fixed"

    def validate(self, where: str) -> "Dist":
        """A copy with numbers as floats, or ValueError naming ``where`` and the range."""
        k = self.kind
        if k not in KINDS:
            raise ValueError(f"{where}.kind must be one of {list(KINDS)}, got {k!r}")
        kw = {}
        for name in ("low", "high", "mean", "std", "value"):
            v = getattr(self, name)
            kw[name] = None if v is None else _num(v, f"{where}.{name}")
        low, high, mean, std, value = kw["low"], kw["high"], kw["mean"], kw["std"], kw["value"]

        def need(*names):
            for n in names:
                if kw[n] is None:
                    raise ValueError(f"{where}: kind {k!r} needs {n!r} (it takes {_TAKES[k]})")

        def finite(*names):
            for n in names:
                if not math.isfinite(kw[n]):
                    raise ValueError(f"{where}.{n} must be finite, got {kw[n]}")

        extra = [n for n in ("low", "high", "mean", "std", "value") if kw[n] is not None and n not in _TAKES[k]]
        if self.values is not None and "values" not in _TAKES[k]:
            extra.append("values")
        if extra:
            raise ValueError(f"{where}: kind {k!r} takes {_TAKES[k]}, not {extra}")
        values = None
        if k == "fixed":
            need("value")
        elif k in ("uniform", "loguniform"):
            need("low", "high")
            finite("low", "high")
            if low > high:
                raise ValueError(f"{where}.low must be <= high, got {low} > {high}")
            if k == "loguniform" and not low > 0:
                raise ValueError(f"{where}.low must be > 0 for a loguniform distribution, got {low}")
        elif k == "normal":
            need("mean", "std")
            finite("mean", "std")
            if not std > 0:
                raise ValueError(f"{where}.std must be > 0, got {std}")
        elif k == "truncnormal":
            need("mean", "std")
            finite("mean", "std")
            if not std > 0:
                raise ValueError(f"{where}.std must be > 0, got {std}")
            low = -math.inf if low is None else low
            high = math.inf if high is None else high
            if not low < high:
                raise ValueError(f"{where}.low must be < high, got {low} >= {high}")
            # Mass of the truncation interval; too little and the inverse CDF loses all digits.
            mass = _ncdf((high - mean) / std) - _ncdf((low - mean) / std)
            tail = min(abs(low - mean), abs(high - mean)) / std
            if mass < 1e-12 and tail > 30:
                raise ValueError(
                    f"{where}: the interval [{low}, {high}] lies more than 30 std from the mean {mean}"
                )
        elif k == "choice":
            if self.values is None:
                raise ValueError(f"{where}: kind 'choice' needs 'values' (a non-empty list of numbers)")
            vals = (self.values,) if isinstance(self.values, (int, float)) else tuple(self.values)
            if len(vals) == 0:
                raise ValueError(f"{where}.values must be a non-empty list of numbers, got []")
            values = tuple(_num(v, f"{where}.values[{i}]") for i, v in enumerate(vals))
        if self.points is not None:
            if isinstance(self.points, bool) or not isinstance(self.points, int) or self.points < 1:
                raise ValueError(f"{where}.points must be an int >= 1, got {self.points!r}")
        return Dist(k, low, high, mean, std, values, value, self.points)

    def support(self) -> tuple[float, float]:
        k = self.kind
        if k == "fixed":
            return self.value, self.value
        if k in ("uniform", "loguniform", "truncnormal"):
            return self.low, self.high
        if k == "normal":
            return -math.inf, math.inf
        return min(self.values), max(self.values)

    def reach(self) -> tuple[float, float]:
        """The smallest and largest values ``sampling.transform`` can draw: the support, except
        for a normal, whose draws lie within NORMAL_Z_MAX std of the mean (the uniforms are
        clipped to [2^-53, 1 - 2^-53] before the inverse CDF)."""
        if self.kind == "normal":
            return self.mean - NORMAL_Z_MAX * self.std, self.mean + NORMAL_Z_MAX * self.std
        return self.support()

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items() if v is not None}


# |ndtri(2^-53)| = 8.2095 (scipy.special.ndtri, the exact quantile): the farthest a normal draw
# gets from its mean, in std, rounded up
NORMAL_Z_MAX = 8.3


_TAKES = {
    "fixed": ["value"],
    "uniform": ["low", "high"],
    "loguniform": ["low", "high"],
    "normal": ["mean", "std"],
    "truncnormal": ["mean", "std", "low", "high"],
    "choice": ["values"],
}
_DIST_KEYS = [f.name for f in dataclasses.fields(Dist)]


def _ncdf(x: float) -> float:
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """The entry of one Params field.

    Scalar field: ``dist``. Vector field (3,): either ``dist`` with ``shared=False`` (each axis
    drawn independently from it), ``dist`` with ``shared=True`` (one draw used on all three
    axes), or ``axes`` (one Dist per axis x, y, z; a fixed axis keeps its given value).
    """

    dist: Optional[Dist] = None
    axes: Optional[List[Dist]] = None
    shared: bool = False

    def to_dict(self) -> dict:
        d: dict[str, Any] = {}
        if self.dist is not None:
            d["dist"] = self.dist.to_dict()
        if self.axes is not None:
            d["axes"] = [a.to_dict() for a in self.axes]
        if self.shared:
            d["shared"] = True
        return d


@dataclasses.dataclass(frozen=True)
class UncertaintySpec:
    """What to draw. Fields not listed keep the base Params' values.

    design: random (i.i.d. draws) | lhs (Latin hypercube) | sobol (scrambled Sobol, LMS + digital
            shift) | grid (full factorial: the product of every dimension's levels).
    p0_mode, v0_mode: absolute, or relative: p0 = p_r(0) + entry, v0 = dp_r(0) + entry
            (the reference at t = 0; ``sample(..., reference=...)``). Applies only when the
            field has an entry in ``fields`` (drawn or fixed); otherwise the base value stays.
    psi0_mode: absolute, or relative: psi0 = base.psi0 + entry.
    grid_points: default number of levels per dimension of a grid design.
    """

    fields: Dict[str, FieldSpec] = dataclasses.field(default_factory=dict)
    design: str = "random"
    p0_mode: str = "absolute"
    v0_mode: str = "absolute"
    psi0_mode: str = "absolute"
    grid_points: int = 5

    @staticmethod
    def from_dict(d: Mapping | None, *, where: str = "uncertainty", model=None, dt=None) -> "UncertaintySpec":
        """model, dt: also hold the supports to the ranges that depend on them (motor_tau for
        the full model, delay: 0 or >= 2 dt; see quavjax.params.RANGES)."""
        if d is None:
            d = {}
        if isinstance(d, UncertaintySpec):
            return d.validate(where, model=model, dt=dt)
        if not isinstance(d, Mapping):
            raise ValueError(f"{where} must be a mapping, got {type(d).__name__}")
        d = dict(d)
        top = [f.name for f in dataclasses.fields(UncertaintySpec)]
        unknown = [k for k in d if k not in top]
        if unknown:
            raise ValueError(
                f"{where}: unknown key(s) {unknown}; allowed: {top} (parameters go under '{where}.fields')"
            )
        fields_in = d.pop("fields", None) or {}
        if not isinstance(fields_in, Mapping):
            raise ValueError(f"{where}.fields must be a mapping of parameter name to entry")
        fields = {name: _field_from(entry, f"{where}.fields.{name}") for name, entry in fields_in.items()}
        try:
            spec = UncertaintySpec(fields=fields, **d)
        except TypeError as e:  # pragma: no cover (unknown keys are refused above)
            raise ValueError(f"{where}: {e}") from None
        return spec.validate(where, model=model, dt=dt)

    def validate(self, where: str = "uncertainty", *, model=None, dt=None) -> "UncertaintySpec":
        allowed = field_names()
        for name, val, opts in (
            ("design", self.design, DESIGNS),
            ("p0_mode", self.p0_mode, IC_MODES),
            ("v0_mode", self.v0_mode, IC_MODES),
            ("psi0_mode", self.psi0_mode, IC_MODES),
        ):
            if val not in opts:
                raise ValueError(f"{where}.{name} must be one of {list(opts)}, got {val!r}")
        gp = self.grid_points
        if isinstance(gp, bool) or not isinstance(gp, int) or gp < 1:
            raise ValueError(f"{where}.grid_points must be an int >= 1, got {gp!r}")
        fields = {}
        for name, fs in self.fields.items():
            w = f"{where}.fields.{name}"
            if name not in allowed:
                raise ValueError(f"{where}.fields: unknown parameter {name!r}; allowed: {list(allowed)}")
            if not isinstance(fs, FieldSpec):
                fs = _field_from(fs, w)
            vec = name in VECTOR_FIELDS
            if (fs.dist is None) == (fs.axes is None):
                raise ValueError(f"{w}: give exactly one of 'dist' or 'axes'")
            if fs.axes is not None:
                if not vec:
                    raise ValueError(f"{w} is a scalar parameter; per-axis 'axes' apply only to {list(VECTOR_FIELDS)}")
                if len(fs.axes) != 3:
                    raise ValueError(f"{w}.axes must list 3 distributions (x, y, z), got {len(fs.axes)}")
                if fs.shared:
                    raise ValueError(f"{w}: 'shared' applies to one 'dist', not to per-axis 'axes'")
                axes = tuple(_as_dist(a, f"{w}[{i}]").validate(f"{w}[{i}]") for i, a in enumerate(fs.axes))
                dists = axes
                fs = FieldSpec(axes=axes)
            else:
                if fs.shared and not vec:
                    raise ValueError(f"{w}: 'shared' applies only to vector parameters {list(VECTOR_FIELDS)}")
                dist = _as_dist(fs.dist, w).validate(w)
                dists = (dist,)
                fs = FieldSpec(dist=dist, shared=bool(fs.shared))
            for i, dd in enumerate(dists):  # the draws must lie where fixed values are allowed
                check_support(name, dd, w if len(dists) == 1 else f"{w}[{i}]", model=model, dt=dt)
            fields[name] = fs
        return dataclasses.replace(self, fields=fields)

    def to_dict(self) -> dict:
        return {
            "design": self.design,
            "p0_mode": self.p0_mode,
            "v0_mode": self.v0_mode,
            "psi0_mode": self.psi0_mode,
            "grid_points": self.grid_points,
            "fields": {k: v.to_dict() for k, v in self.fields.items()},
        }

    def dimensions(self) -> list[tuple[str, int | None, Dist]]:
        """The drawn (non-fixed) dimensions, in Params field order: (field, axis or None, Dist).
        axis None = a scalar field, or a shared draw of a vector field."""
        out = []
        for name in field_names():
            fs = self.fields.get(name)
            if fs is None:
                continue
            if fs.axes is not None:
                out += [(name, i, a) for i, a in enumerate(fs.axes) if not a.is_fixed]
            elif not fs.dist.is_fixed:
                if name in VECTOR_FIELDS and not fs.shared:
                    out += [(name, i, fs.dist) for i in range(3)]
                else:
                    out.append((name, None, fs.dist))
        return out


def _as_dist(x, where) -> Dist:
    if isinstance(x, Dist):
        return x
    if isinstance(x, bool):
        raise ValueError(f"{where} must be a number or a distribution mapping, got {x!r}")
    if isinstance(x, (int, float)):
        return Dist(kind="fixed", value=float(x))
    if isinstance(x, Mapping):
        x = dict(x)
        unknown = [k for k in x if k not in _DIST_KEYS]
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {_DIST_KEYS}")
        if "values" in x and isinstance(x["values"], Sequence) and not isinstance(x["values"], str):
            x["values"] = tuple(x["values"])
        return Dist(**x)
    raise ValueError(f"{where} must be a number or a distribution mapping, got {type(x).__name__}")


def _field_from(entry, where) -> FieldSpec:
    if isinstance(entry, FieldSpec):
        return entry
    if isinstance(entry, Dist) or isinstance(entry, (int, float)) and not isinstance(entry, bool):
        return FieldSpec(dist=_as_dist(entry, where))
    if isinstance(entry, Sequence) and not isinstance(entry, str):
        return FieldSpec(axes=tuple(_as_dist(a, f"{where}[{i}]") for i, a in enumerate(entry)))
    if isinstance(entry, Mapping):
        e = dict(entry)
        if "kind" in e:  # a Dist, optionally with 'shared'
            shared = e.pop("shared", False)
            return FieldSpec(dist=_as_dist(e, where), shared=bool(shared))
        allowed = ["dist", "axes", "shared"]
        unknown = [k for k in e if k not in allowed]
        if unknown:
            raise ValueError(
                f"{where}: unknown key(s) {unknown}; an entry is a distribution "
                f"(keys {_DIST_KEYS}) or has keys {allowed}"
            )
        dist = e.get("dist")
        axes = e.get("axes")
        if axes is not None:
            if not isinstance(axes, Sequence) or isinstance(axes, str):
                raise ValueError(f"{where}.axes must be a list of 3 distributions")
            axes = tuple(_as_dist(a, f"{where}[{i}]") for i, a in enumerate(axes))
        return FieldSpec(
            dist=None if dist is None else _as_dist(dist, where), axes=axes, shared=bool(e.get("shared", False))
        )
    raise ValueError(f"{where} must be a number, a distribution mapping or a list of 3, got {type(entry).__name__}")
