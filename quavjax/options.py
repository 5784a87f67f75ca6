"""What a run solves and measures, as objects: the closed loop, the solver, the output.

``simulate`` and ``simulate_batch`` take them positionally, as diffrax's ``diffeqsolve`` takes
its terms and solver::

    loop = ClosedLoop(model="ideal_attitude", reference={"kind": "hover", "point": [1, -1, 2]})
    res = simulate_batch(batch, loop, RK4(dt=1e-3), t_final=20.0,
                         output=Output(worst_traces=4), runner=Runner(out_dir="runs/a"))

- ``ClosedLoop``: the plant model, the adaptive law, the reference, the RBF basis, psi* and the
  disturbance switch (the Params batch holds the numbers: gains, K, mass, initial state, ...).
- a solver: ``RK4`` (fixed step dt; Kahan compensation and the scan unroll as options) or
  ``Dopri5`` (one shared adaptive step per block; dt is then the grid the metrics are read on).
- ``Output``: the metrics reduced in the scan carry, the divergence threshold that flags a
  sample, and which decimated traces to keep.
- how it is executed (chunks, blocks, devices, out_dir / resume, progress, callbacks) is
  ``quavjax.runner.Runner``, separate from all of these.

Each object checks its fields when it is made (ValueError naming the field and the allowed
range). Strings name objects only at the boundary: ``SOLVERS`` maps the command line's
``integrator.method`` to a solver class, and ``from_flat`` maps the flat keywords of earlier
versions (``dt=``, ``model=``, ``chunk_size=`` ...), still accepted by simulate / simulate_batch,
onto these objects' fields: one table, ``FLAT``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Optional

from . import controller, plant
from .runner import Runner
from .sim import PLANTS, check_choice, check_integrator_options, did_you_mean


def _positive(name, val, *, integer=False, nullable=False):
    if val is None and nullable:
        return
    kind = "an int >= 1" if integer else "a finite number > 0"
    if isinstance(val, bool) or not isinstance(val, (int,) if integer else (int, float)):
        ok = False
    else:
        ok = val >= 1 if integer else (math.isfinite(val) and val > 0)
    if not ok:
        raise ValueError(f"{name} must be {kind}{' or None' if nullable else ''}, got {val!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedLoop:
    """The closed loop being solved (its numbers are the Params).

    model: "intermediary" (the paper's point mass), "ideal_attitude" or "full" (quavjax.full),
      or the plant object itself (plant.Intermediary(), plant.IdealAttitude(), full.Full()).
    law: "scalar" (the paper's psi-hat law) or "matrix" (the full NN weight matrix), or the law
      object (controller.ScalarLaw(), controller.MatrixLaw()). The loop holds the name.
    reference: None (the paper's helix), a dict such as {"kind": "hover", "point": [1, -1, 2]}
      (kinds: helix, hover, step, figure8; quavjax.reference), or a callable
      ``reference(t) -> (p_r, dp_r, ddp_r)``.
    basis: a quavjax.basis.Basis (default: the paper's 16 diagonal centres, width 1).
    psi_star: the psi* of L2 (default 0, the Psi = 0 choice of Theorem 1).
    disturbance: "auto" (gusts / noise / delay compiled in iff some sample sets a field of
      theirs), None / False (off), True, a dict of disturbance.Spec fields or a Spec.
    """

    model: str = "intermediary"
    law: str = "scalar"
    reference: Any = None
    basis: Any = None
    psi_star: Any = 0.0
    disturbance: Any = "auto"

    def __post_init__(self):
        # a plant or law object of the registries stands for its name (the compiled programs'
        # static key): ClosedLoop(model=IdealAttitude(), law=ScalarLaw()) is the named loop
        for field, registry in (("model", PLANTS), ("law", controller.LAWS)):
            v = getattr(self, field)
            if not isinstance(v, str) and hasattr(v, "name"):
                known = registry.get(v.name)
                if known is None or type(v) is not type(known):
                    raise ValueError(f"{field}: {type(v).__name__} is not one of quavjax's {field}s "
                                     f"({', '.join(type(o).__name__ for o in registry.values())})")
                object.__setattr__(self, field, v.name)
        check_choice("model", self.model, tuple(plant.MODELS))
        check_choice("law", self.law, controller.LAWS)


@dataclasses.dataclass(frozen=True)
class RK4:
    """Classical fixed-step RK4 of step dt [s] (the default solver).

    compensated: Kahan-compensated state update (useful in float32 with a small dt).
    unroll: the lax.scan unroll factor (the loop body holds that many steps). It changes no
    arithmetic of a step, but XLA fuses the unrolled body anew: the loops without sensor noise
    gave the same bits (unroll 2: the 10 such rows of benchmarks/unroll_differential.py; 2, 3
    and 4 in tests/test_kernel.py); with sensor noise XLA reassociates the fused sums (S's
    window, the metrics' squared norms) differently, so the answers agree to rounding. It
    compiles longer; what it gains: the README's Speed section.
    """

    dt: float = 1e-3
    compensated: bool = False
    unroll: int = 1
    name: ClassVar[str] = "rk4"

    def __post_init__(self):
        _positive("dt", self.dt)
        if not isinstance(self.compensated, bool):
            raise ValueError(f"compensated must be True or False, got {self.compensated!r}")
        _positive("unroll", self.unroll, integer=True)


GROUPINGS = (None, "stiffness")  # Dopri5.group_by: blocks as given / of like stiffness (quavjax/mc/grouping.py)


@dataclasses.dataclass(frozen=True)
class Dopri5:
    """Dormand-Prince 5(4), one adaptive step shared by each block of samples (simulate_batch).

    Error per step <= rtol |y| + atol per state component, max over the block's live samples
    (atol defaults to rtol); dt [s] is the grid the metrics are read on (states from the dense
    output); max_steps the most steps (accepted + rejected) per block, after which the block's
    unfinished samples get status 3. Not with sensor noise.
    group_by: None (blocks of the batch's rows as given) or "stiffness": the batch is run in
    blocks of samples of like stiffness (quavjax/mc/grouping.py), so most blocks take fewer
    steps; the table keeps the batch's order. A sample's steps then depend on other block mates
    than with the given order: its answer moves within the tolerance, not bit for bit.
    """

    dt: float = 1e-3
    rtol: float = 1e-6
    atol: Optional[float] = None
    max_steps: int = 100_000
    group_by: Optional[str] = None
    name: ClassVar[str] = "dopri5"

    def __post_init__(self):
        _positive("dt", self.dt)
        _positive("rtol", self.rtol)
        _positive("atol", self.atol, nullable=True)
        _positive("max_steps", self.max_steps, integer=True)
        if self.group_by not in GROUPINGS:
            raise ValueError(f"group_by must be None or 'stiffness', got {self.group_by!r}")

    @property
    def tolerances(self) -> tuple[float, float]:
        return float(self.rtol), float(self.rtol if self.atol is None else self.atol)


SOLVERS = {cls.name: cls for cls in (RK4, Dopri5)}  # integrator.method -> solver class


@dataclasses.dataclass(frozen=True, eq=False)
class Output:
    """What a batch run returns besides its status columns.

    metrics: "default" (``quavjax.mc.metrics.default_metrics()``) or a list of Metric objects /
      names, each reduced in the scan carry.
    blowup: a sample whose |state component| exceeds this is flagged diverged (status 1).
    save_traces: an int m (m evenly spaced samples) or a list of sample indices whose decimated
      traces are kept (re-run by the table's own block program: bit for bit the table's run).
    trace_every: steps between trace records (default: at most ~2000 points; must divide the
      step count).
    worst_traces, worst_by: also keep the traces of the k worst samples (failed first, then the
      largest ``worst_by`` column).
    """

    metrics: Any = "default"
    blowup: float = 1e6
    save_traces: Any = 0
    trace_every: Optional[int] = None
    worst_traces: int = 0
    worst_by: str = "max_e1_after"

    def __post_init__(self):
        if isinstance(self.blowup, bool) or not isinstance(self.blowup, (int, float)) or not self.blowup > 0:
            raise ValueError(f"blowup must be a number > 0 (inf: no divergence test), got {self.blowup!r}")
        _positive("trace_every", self.trace_every, integer=True, nullable=True)
        if isinstance(self.worst_traces, bool) or not isinstance(self.worst_traces, int) or self.worst_traces < 0:
            raise ValueError(f"worst_traces must be an int >= 0, got {self.worst_traces!r}")
        if not isinstance(self.worst_by, str):
            raise ValueError(f"worst_by must be a metric column name, got {self.worst_by!r}")


def field_names(*classes) -> tuple:
    """The field names of dataclasses, in order, each once (for FLAT and flat_keywords)."""
    return tuple(dict.fromkeys(f.name for c in classes for f in dataclasses.fields(c)))


# the flat keywords of simulate / simulate_batch: each a field of one object (integrator: the solver's name)
FLAT = {
    **dict.fromkeys(field_names(ClosedLoop), "loop"),
    **dict.fromkeys(("integrator",) + field_names(RK4, Dopri5), "solver"),
    **dict.fromkeys(field_names(Output), "output"),
    **dict.fromkeys(field_names(Runner), "runner"),
}


def flat_keywords(names):
    """Declare the flat keywords a ``**flat`` function takes (``keywords`` reads them), e.g. for
    the Hydra app to check ``analysis.<name>.*`` options against them."""
    def deco(fn):
        fn.flat_keywords = tuple(names)
        return fn

    return deco


def keywords(fn) -> tuple[set, bool]:
    """(the keyword names fn takes, whether it takes any keyword): its named parameters and, for a
    ``**flat`` function, the names it declared with ``flat_keywords``."""
    import inspect

    names, any_kw = set(), False
    for k, p in inspect.signature(fn).parameters.items():
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            declared = getattr(fn, "flat_keywords", None)
            if declared is None:
                any_kw = True
            else:
                names.update(declared)
        elif p.kind is not inspect.Parameter.VAR_POSITIONAL:
            names.add(k)
    return names, any_kw


def solver_from(integrator: str = "rk4", **fields):
    """A solver object from its name (``SOLVERS``) and fields; a field the solver does not have
    is refused (e.g. unroll=2 for dopri5), naming the solvers that take it, unless it is at
    that solver's default (compensated=False asks for nothing)."""
    check_choice("integrator", integrator, tuple(SOLVERS))
    cls = SOLVERS[integrator]
    own = {f.name for f in dataclasses.fields(cls)}
    for k in list(fields):
        if k not in own:
            others = [f for c in SOLVERS.values() for f in dataclasses.fields(c) if f.name == k]
            if others and all(fields[k] is f.default or fields[k] == f.default for f in others):
                del fields[k]  # another solver's option at its default: nothing asked for (compensated=False)
                continue
            takes = [n for n, c in SOLVERS.items() if k in {f.name for f in dataclasses.fields(c)}]
            check_integrator_options(integrator, compensated=bool(fields.get("compensated")))
            raise ValueError(f"{k} is an option of integrator={' / '.join(map(repr, takes))}, not of "
                             f"{integrator!r}")
    return cls(**fields)


def from_flat(fn: str, flat: dict, *, loop=None, solver=None, output=None, runner=None, allowed=None,
              default_solver=None):
    """(loop, solver, output, runner) from the objects given and the flat keywords ``flat`` of
    function ``fn`` (``FLAT`` says which object each belongs to). A keyword that is no field
    is a TypeError (as Python's own); a keyword whose object was also given is a ValueError
    (say it once). Missing objects are their defaults (the solver: ``default_solver``, else
    RK4()), with the flat fields set. ``allowed``: the flat names fn takes (default: all)."""
    allowed = FLAT if allowed is None else allowed
    for k in flat:
        if k not in allowed:
            raise TypeError(f"{fn}() got an unexpected keyword argument {k!r}{did_you_mean(k, sorted(allowed))}")
    parts = {"loop": {}, "solver": {}, "output": {}, "runner": {}}
    for k, v in flat.items():
        parts[FLAT[k]][k] = v
    given = {"loop": loop, "solver": solver, "output": output, "runner": runner}
    for part, kw in parts.items():
        if kw and given[part] is not None:
            raise ValueError(f"{fn}: {', '.join(kw)} set both as keyword(s) and through the {part} object; "
                             "set each once")
    if loop is None:
        loop = ClosedLoop(**parts["loop"])
    elif not isinstance(loop, ClosedLoop):
        raise ValueError(f"loop must be a quavjax.ClosedLoop, got {type(loop).__name__}")
    if solver is None:
        default = RK4() if default_solver is None else default_solver
        kw = dict(parts["solver"])
        integrator = kw.pop("integrator", default.name)
        if integrator == "rk4":  # the flat API checked, then ignored, the tolerances with rk4
            Dopri5(**{k: kw.pop(k) for k in ("rtol", "atol", "max_steps") if k in kw})
        if integrator == default.name:
            kw = {**{f.name: getattr(default, f.name) for f in dataclasses.fields(default)}, **kw}
        solver = solver_from(integrator, **kw)
    elif not isinstance(solver, tuple(SOLVERS.values())):
        raise ValueError(f"solver must be one of {', '.join(c.__name__ for c in SOLVERS.values())}, "
                         f"got {type(solver).__name__}")
    output = Output(**parts["output"]) if output is None else output
    runner = Runner(**parts["runner"]) if runner is None else runner
    return loop, solver, output, runner


def take_group(fn: str, cls, obj, flat: dict):
    """An analysis' option group: ``obj`` (an instance of the dataclass cls), or cls made from
    the fields of it given by name in ``flat`` (popped from it); both at once is a ValueError."""
    names = [f.name for f in dataclasses.fields(cls)]
    kw = {k: flat.pop(k) for k in names if k in flat}
    if obj is None:
        return cls(**kw)
    if kw:
        raise ValueError(f"{fn}: {', '.join(kw)} set both as keyword(s) and through the {cls.__name__} object; "
                         "set each once")
    if not isinstance(obj, cls):
        raise ValueError(f"{fn}: expected a {cls.__name__}, got {type(obj).__name__}")
    return obj


_LOOP_DEFAULTS = {f.name: f.default for f in dataclasses.fields(ClosedLoop)}


def loop_and_solver(fn: str, flat: dict, loop=None, solver=None, *, dt: float, compensated: bool = False,
                    takes=tuple(_LOOP_DEFAULTS) + ("dt",)):
    """An analysis' closed loop and fixed-step solver: the objects, or their fields by name
    (``takes``: the ones this analysis uses; default solver RK4(dt, compensated)). A loop field
    the analysis does not use must keep its default (ValueError naming it), and so must the
    solver be an RK4 (the analyses integrate by fixed steps)."""
    loop, solver, _, _ = from_flat(fn, flat, loop=loop, solver=solver, allowed=takes,
                                   default_solver=RK4(dt=dt, compensated=compensated))
    for k, default in _LOOP_DEFAULTS.items():
        if k not in takes and not (getattr(loop, k) is default or getattr(loop, k) == default):
            raise ValueError(f"{fn} does not take the loop's {k} (it runs {k}={default!r}); got {getattr(loop, k)!r}")
    if not isinstance(solver, RK4):
        raise ValueError(f"{fn} integrates by fixed-step RK4 (quavjax.RK4); got {type(solver).__name__}")
    if solver.compensated and "compensated" not in takes:
        raise ValueError(f"{fn} runs uncompensated RK4; got RK4(compensated=True)")
    return loop, solver
