"""Reference trajectories with analytic p_r, dp_r, ddp_r (Section 4 and common test cases).

Each reference is a pytree whose numbers are traced leaves; its kind is its class (static).
Call ``ref(t)`` for (p_r, dp_r, ddp_r), each (3,).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp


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


def make_reference(spec=None):
    """A reference from None (the paper's helix), an object with ``__call__(t)``, or a dict
    ``{"kind": "hover", "point": [1, -1, 2]}`` whose other keys are that kind's fields."""
    if spec is None:
        spec = {"kind": "helix"}
    if callable(spec) and not isinstance(spec, dict):
        return spec
    spec = dict(spec)
    kind = spec.pop("kind", "helix")
    if kind not in KINDS:
        raise ValueError(f"reference.kind must be one of {sorted(KINDS)}, got {kind!r}")
    cls = KINDS[kind]
    unknown = set(spec) - set(cls._fields)
    if unknown:
        raise ValueError(
            f"reference kind {kind!r} has no field(s) {sorted(unknown)}; fields: {list(cls._fields)}"
        )
    if kind == "step" and "tau" in spec and not float(spec["tau"]) > 0:
        raise ValueError(f"reference.tau must be > 0, got {spec['tau']}")
    return cls(**{k: _f(v) for k, v in {**cls()._asdict(), **spec}.items()})


def describe(ref) -> dict:
    """Plain-dict description of a reference (for metadata and reports)."""
    name = {v: k for k, v in KINDS.items()}.get(type(ref), type(ref).__name__)
    fields = getattr(ref, "_asdict", lambda: {})()
    return {"kind": name, **{k: jnp.asarray(v).tolist() for k, v in fields.items()}}
