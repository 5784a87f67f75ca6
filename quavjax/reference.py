"""Reference trajectories with analytic p_r, dp_r, ddp_r (Section 4 and common test cases).

Each reference is a pytree whose numbers are traced leaves; its kind is its class (static).
Call ``ref(t)`` for (p_r, dp_r, ddp_r), each (3,).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .params import Range


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


class Helix(NamedTuple):
    """The paper's reference: p_r = [r sin(w t), r cos(w t), climb t] (Section 4)."""

    radius: Any = 5.0
    omega: Any = 1.0
    climb: Any = 1.0

    def __call__(self, t):
        r, w, c = self.radius, self.omega, self.climb
        s, co = jnp.sin(w * t), jnp.cos(w * t)
        p = jnp.stack([r * s, r * co, c * t])
        dp = jnp.stack([r * w * co, -r * w * s, c + 0.0 * t])
        ddp = jnp.stack([-r * w * w * s, -r * w * w * co, 0.0 * t])
        return p, dp, ddp


class Hover(NamedTuple):
    """Hold a fixed point."""

    point: Any = (0.0, 0.0, 1.0)

    def __call__(self, t):
        p = _f(self.point) + 0.0 * t
        z = jnp.zeros_like(p)
        return p, z, z


class Step(NamedTuple):
    """Smoothed step from `start` to `end` at `t_step`: a tanh blend of time scale `tau`."""

    start: Any = (0.0, 0.0, 1.0)
    end: Any = (1.0, 1.0, 2.0)
    t_step: Any = 1.0
    tau: Any = 0.2

    def __call__(self, t):
        a, b = _f(self.start), _f(self.end)
        x = (t - self.t_step) / self.tau
        th = jnp.tanh(x)
        s = 0.5 * (1.0 + th)
        ds = 0.5 * (1.0 - th * th) / self.tau
        dds = -(1.0 - th * th) * th / self.tau**2
        d = b - a
        return a + s * d, ds * d, dds * d


class FigureEight(NamedTuple):
    """Lemniscate of Gerono in x-y at constant height: [A sin(w t), B sin(2 w t)/2, h]."""

    ax: Any = 3.0
    ay: Any = 3.0
    omega: Any = 0.5
    height: Any = 1.0

    def __call__(self, t):
        w = self.omega
        s1, c1 = jnp.sin(w * t), jnp.cos(w * t)
        s2, c2 = jnp.sin(2 * w * t), jnp.cos(2 * w * t)
        p = jnp.stack([self.ax * s1, 0.5 * self.ay * s2, self.height + 0.0 * t])
        dp = jnp.stack([self.ax * w * c1, self.ay * w * c2, 0.0 * t])
        ddp = jnp.stack([-self.ax * w * w * s1, -2.0 * self.ay * w * w * s2, 0.0 * t])
        return p, dp, ddp


KINDS = {"helix": Helix, "hover": Hover, "step": Step, "figure8": FigureEight}

# The allowed values of each reference field (quavjax.params.Range); a field not listed: finite.
VECTOR = {"point", "start", "end"}
_POS = Range(0.0, low_open=True)
RANGES = {
    ("helix", "omega"): dataclasses.replace(_POS, why="angular rate [rad/s]"),
    ("figure8", "omega"): dataclasses.replace(_POS, why="angular rate [rad/s]"),
    ("step", "tau"): dataclasses.replace(_POS, why="blend time scale [s]"),
}


def check_spec(spec, where: str = "reference") -> dict:
    """A reference's dict form checked: kind known, fields of that kind, vectors of 3 finite
    numbers, scalars finite numbers in their range. Returns {kind, field: value...} as given
    (missing fields keep their defaults). ValueError naming ``where.field``, the value and the range."""
    import difflib
    import math

    import numpy as np

    if not isinstance(spec, dict):
        try:
            spec = dict(spec)
        except (TypeError, ValueError):
            raise ValueError(f"{where} must be a dict such as {{'kind': 'hover', 'point': [1, -1, 2]}} "
                             f"or a callable reference(t), got {type(spec).__name__}") from None
    spec = dict(spec)
    kind = spec.get("kind", "helix")
    if not isinstance(kind, str) or kind not in KINDS:
        close = difflib.get_close_matches(str(kind), sorted(KINDS), n=1)
        raise ValueError(f"{where}.kind must be one of {sorted(KINDS)}, got {kind!r}"
                         + (f"; did you mean {close[0]!r}?" if close else ""))
    cls = KINDS[kind]
    unknown = sorted(set(spec) - set(cls._fields) - {"kind"})
    if unknown:
        close = difflib.get_close_matches(unknown[0], cls._fields, n=1)
        raise ValueError(
            f"{where}.{unknown[0]}: reference kind {kind!r} has no field(s) {unknown}; fields: {list(cls._fields)}"
            + (f"; did you mean {close[0]!r}?" if close else "")
        )
    for k, v in spec.items():
        if k == "kind":
            continue
        key = f"{where}.{k}"
        if k in VECTOR:
            try:
                x = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{key} must be a list of 3 numbers, got {v!r}") from None
            if x.shape != (3,):
                raise ValueError(f"{key} must be a list of 3 numbers (x, y, z), got {v!r} (shape {x.shape})")
            for i, xi in enumerate(x):
                if not math.isfinite(xi):
                    raise ValueError(f"{key}[{i}] must be finite, got {xi}")
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) and np.ndim(v) != 0:
            raise ValueError(f"{key} must be a number, got {v!r}")
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{key} must be a number, got {v!r}") from None
        r = RANGES.get((kind, k), Range())
        if not r.allowed(x):
            raise ValueError(f"{key} must be {r.describe()}, got {x}")
    return spec


class CallableReference:
    """A user's reference that is not a pytree of arrays (a function, a lambda, an object with
    ``__call__``): carried as static data, so a jitted loop compiles it in (the numbers it
    closes over are constants; a new callable compiles anew). Compared by identity."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, t):
        return self.fn(t)

    def __eq__(self, other):
        return isinstance(other, CallableReference) and other.fn is self.fn

    def __hash__(self):
        return id(self.fn)

    def __repr__(self):
        return f"CallableReference({getattr(self.fn, '__qualname__', type(self.fn).__name__)})"


jax.tree_util.register_pytree_node(CallableReference, lambda r: ((), r), lambda aux, _: aux)


def _array_leaves(obj) -> bool:
    import numpy as np

    leaves = jax.tree_util.tree_leaves(obj)
    return all(isinstance(x, (jax.Array, np.ndarray, np.generic, int, float)) and not isinstance(x, bool)
               for x in leaves)


def _check_callable(ref, where="reference"):
    """reference(t) must give three arrays of shape (3,) for a traced scalar t."""
    t = jax.ShapeDtypeStruct((), jnp.result_type(float))
    try:
        out = jax.eval_shape(ref, t)
    except Exception as e:  # the user's code: say what it is called with
        raise ValueError(f"{where}: calling reference(t) with a traced scalar t failed ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''}); it must return (p_r, dp_r, ddp_r), each (3,), "
                         "computed with jax.numpy") from None
    shapes = [getattr(o, "shape", None) for o in out] if isinstance(out, (tuple, list)) else None
    if shapes is None or len(shapes) != 3 or any(tuple(s or ()) != (3,) for s in shapes):
        got = shapes if shapes is not None else type(out).__name__
        raise ValueError(f"{where}(t) must return (p_r, dp_r, ddp_r), each of shape (3,), got {got}")


def make_reference(spec=None):
    """A reference from None (the paper's helix), a callable ``reference(t) -> (p_r, dp_r, ddp_r)``
    (each (3,); a function or lambda is wrapped in ``CallableReference``), or a dict
    ``{"kind": "hover", "point": [1, -1, 2]}`` whose other keys are that kind's fields (checked
    by ``check_spec``)."""
    if spec is None:
        spec = {"kind": "helix"}
    if callable(spec) and not isinstance(spec, dict):
        if isinstance(spec, tuple(KINDS.values()) + (CallableReference,)):
            return spec
        ref = spec if _array_leaves(spec) else CallableReference(spec)
        _check_callable(ref)
        return ref
    spec = check_spec(spec)
    kind = spec.pop("kind", "helix")
    cls = KINDS[kind]
    return cls(**{k: _f(v) for k, v in {**cls()._asdict(), **spec}.items()})


_FINGERPRINT_T = (0.0, 0.7, 2.9, 13.1)  # times at which a callable reference is recorded


def describe(ref) -> dict:
    """Plain-dict description of a reference (for metadata and reports)."""
    if isinstance(ref, CallableReference):  # named, and told apart by its values (a resume key)
        out = {"kind": "callable", "name": getattr(ref.fn, "__qualname__", type(ref.fn).__name__)}
        try:
            out["values"] = {str(t): [jnp.asarray(x).tolist() for x in ref(jnp.asarray(t, jnp.result_type(float)))]
                             for t in _FINGERPRINT_T}
        except Exception:  # a callable that only runs traced: never taken for another one
            out["id"] = id(ref.fn)
        return out
    name = {v: k for k, v in KINDS.items()}.get(type(ref), type(ref).__name__)
    fields = getattr(ref, "_asdict", lambda: {})()
    return {"kind": name, **{k: jnp.asarray(v).tolist() for k, v in fields.items()}}
