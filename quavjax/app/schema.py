"""Structured-config schema of the quavjax app, and its validation.

The schema gives Hydra types (a wrong type or an unknown key fails at composition with a
message naming the key). ``validate`` adds the range checks and turns the composed
``DictConfig`` into plain Python (``OmegaConf.to_object``) once, at the boundary: nothing
below the app ever sees a DictConfig.

The ``params`` node is generated from ``quavjax.params.Params`` (its field names and
defaults), so a field added there is a config key here without any edit.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING, DictConfig, OmegaConf


class ConfigError(ValueError):
    """A bad configuration value: the message names the key and the allowed range."""


# ----------------------------------------------------------------------------- params


def _params_schema():
    from quavjax.params import VECTOR_FIELDS, Params

    fields = []
    for f in dataclasses.fields(Params):
        if f.default is not dataclasses.MISSING:
            d = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            d = f.default_factory()  # type: ignore[misc]
        else:
            d = MISSING
        if f.name in VECTOR_FIELDS or isinstance(d, (tuple, list)):
            vals = [float(x) for x in d]
            fields.append((f.name, List[float], field(default_factory=lambda v=vals: list(v))))
        elif isinstance(d, bool):
            fields.append((f.name, bool, field(default=d)))
        elif isinstance(d, (int, float)):
            fields.append((f.name, float, field(default=float(d))))
        else:  # arrays or anything else a later field may hold: untyped, checked in validate
            try:
                import numpy as np

                val = np.asarray(d).tolist()
            except Exception:  # pragma: no cover
                val = d
            fields.append((f.name, Any, field(default_factory=lambda v=val: v)))
    return dataclasses.make_dataclass("ParamsCfg", fields)


ParamsCfg = _params_schema()


# ----------------------------------------------------------------------------- groups


@dataclasses.dataclass
class IntegratorCfg:
    method: str = "rk4"  # fixed-step RK4 (the core integrator); "dopri5": shared-step adaptive
    #                     Dormand-Prince 5(4) per block, Monte Carlo runs only (dt = the metric grid)
    rtol: float = 1e-6  # dopri5 only: relative (= absolute) tolerance per state component
    group_by: Optional[str] = None  # dopri5 only: "stiffness" runs the batch in blocks of like
    #                                 stiffness (fewer steps; answers move within rtol); null: as sampled
    dt: float = 5e-3  # [s]
    t_final: float = 20.0  # [s]
    save_dt: float = 0.02  # [s] spacing of saved trace points (the same times whatever dt)
    compensated: bool = False  # Kahan-compensated state update
    tol: Optional[float] = None  # [m] Monte Carlo: ask for a position accuracy instead of a dt
    #                              (quavjax.mc.choose_dt picks the step; integrator.dt is then ignored)


@dataclasses.dataclass
class ModelCfg:
    name: str = "intermediary"


@dataclasses.dataclass
class LawCfg:
    name: str = "scalar"


@dataclasses.dataclass
class BasisCfg:
    kind: str = "diagonal"  # diagonal (the paper's) or grid
    count: int = 16  # diagonal: number of centres
    per_axis: int = 2  # grid: points per input axis (per_axis**6 centres)
    low: float = -9.0
    high: float = 9.0
    width: float = 1.0


@dataclasses.dataclass
class McCfg:
    n_samples: int = 1000
    seed: int = 0
    chunk_size: Optional[int] = None
    save_traces: int = 256  # decimated traces of this many evenly spaced samples (percentile envelopes)
    worst_traces: int = 4  # and of the k worst samples (re-simulated after the run)
    out_dir: Optional[str] = None  # chunk store: each finished chunk written atomically; a rerun
    #                                with the same inputs resumes from it (nothing recomputed)
    check_accuracy: int = 8  # after the run, this many samples (stiffest, least damped, random)
    #                          against SciPy DOP853 at 1e-12: the achieved error is reported (0: off)
    workers: int = 0  # > 0: one campaign computed by this many submitit workers into one chunk store
    #                   (mc.out_dir, default <run dir>/campaign), then gathered (quavjax.mc.campaign)
    launcher: str = "local"  # the workers' submitit executor: local (processes here) or slurm
    executor: Dict[str, Any] = field(default_factory=dict)  # its update_parameters, one per key:
    #                   +mc.executor.slurm_partition=gpu +mc.executor.timeout_min=120 +mc.executor.gpus_per_node=1


@dataclasses.dataclass
class JaxCfg:
    cache: bool = True  # persistent compilation cache
    cache_dir: Optional[str] = None  # default: $QUAVJAX_CACHE_DIR or ~/.cache/quavjax/jax
    cache_min_compile_secs: float = 0.0
    host_device_count: Optional[int] = None  # CPU: split the host into N devices (first job fixes it)
    platform: Optional[str] = None  # cpu, gpu, tpu (None: JAX's choice)
    xla_flags: str = ""  # appended to XLA_FLAGS before JAX starts
    fast_cpu_flags: bool = True  # quavjax._xla's CPU settings when XLA_FLAGS is not set by the user


@dataclasses.dataclass
class ReportCfg:
    title: Optional[str] = None
    formats: List[str] = field(default_factory=lambda: ["html", "md", "json"])


@dataclasses.dataclass
class QuavjaxConfig:
    name: str = "paper"  # experiment name (set by experiment=...)
    description: str = ""
    analyses: List[str] = field(default_factory=lambda: ["paper"])
    precision: str = "float32"  # float32 or float64 (turns on x64 before any array exists)
    progress: Optional[bool] = None  # null: a progress line on stderr when it is a terminal; true / false
    params: ParamsCfg = field(default_factory=ParamsCfg)  # type: ignore[valid-type]
    integrator: IntegratorCfg = field(default_factory=IntegratorCfg)
    model: ModelCfg = field(default_factory=ModelCfg)
    law: LawCfg = field(default_factory=LawCfg)
    reference: Dict[str, Any] = field(default_factory=dict)
    basis: BasisCfg = field(default_factory=BasisCfg)
    uncertainty: Dict[str, Any] = field(default_factory=dict)
    mc: McCfg = field(default_factory=McCfg)
    analysis: Dict[str, Any] = field(default_factory=dict)
    report: ReportCfg = field(default_factory=ReportCfg)
    jax: JaxCfg = field(default_factory=JaxCfg)


_registered = False


def register() -> None:
    """Put the schema into Hydra's ConfigStore (idempotent) as ``quavjax_schema``."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="quavjax_schema", node=QuavjaxConfig)
    _registered = True


# ----------------------------------------------------------------------------- validation

# The allowed range of every Params field is quavjax.params.RANGES (one table for the API and
# the command line); this module checks types and shapes, then asks it.

PRECISIONS = ("float32", "float64")
FORMATS = ("html", "md", "json")


def did_you_mean(word, options) -> str:
    from quavjax.sim import did_you_mean as dym

    return dym(word, options)


def _num(key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key} must be a number, got {v!r}")
    return float(v)


def _check_params(p: dict, *, model=None, dt=None) -> dict:
    from quavjax.params import VECTOR_FIELDS, check_value, field_names

    names = field_names()
    unknown = sorted(set(p) - set(names))
    if unknown:
        hint = did_you_mean(unknown[0], names)
        raise ConfigError(f"params.{unknown[0]} is not a parameter"
                          + (hint.replace("mean '", "mean 'params.") if hint else f" (parameters: {', '.join(names)})"))
    out = {}
    for k, v in p.items():
        key = f"params.{k}"
        if k in VECTOR_FIELDS:
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise ConfigError(f"{key} must be a list of 3 numbers, got {v!r}")
            val = [_num(f"{key}[{i}]", x) for i, x in enumerate(v)]
        elif isinstance(v, (list, tuple)):
            raise ConfigError(f"{key} must be a number, got {v!r}")
        else:
            val = _num(key, v)
        try:
            check_value(k, val, where="params", model=model, dt=dt)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        out[k] = val
    return out


def _check_integrator(d: dict) -> dict:
    from quavjax.options import SOLVERS  # integrator.method names a solver object

    methods = tuple(SOLVERS)
    if d["method"] not in methods:
        raise ConfigError(f"integrator.method must be one of {list(methods)}, got {d['method']!r}"
                          f"{did_you_mean(d['method'], methods)}")
    dt, tf = _num("integrator.dt", d["dt"]), _num("integrator.t_final", d["t_final"])
    if not (dt > 0 and math.isfinite(dt)):
        raise ConfigError(f"integrator.dt must be a finite number > 0 [s], got {dt}")
    if not (tf > 0 and math.isfinite(tf)):
        raise ConfigError(f"integrator.t_final must be a finite number > 0 [s], got {tf}")
    if dt > tf:
        raise ConfigError(f"integrator.dt ({dt}) must not exceed integrator.t_final ({tf})")
    n = round(tf / dt)
    if abs(n * dt - tf) > 1e-9 * max(1.0, tf):
        raise ConfigError(f"integrator.t_final ({tf}) must be a whole number of steps of integrator.dt ({dt})")
    if d.get("tol") is not None:
        tol = _num("integrator.tol", d["tol"])
        if not (tol > 0 and math.isfinite(tol)):
            raise ConfigError(f"integrator.tol must be a finite number > 0 [m] or null, got {tol}")
    rt = _num("integrator.rtol", d.get("rtol", 1e-6))
    if not (math.isfinite(rt) and rt > 0):
        raise ConfigError(f"integrator.rtol must be a finite number > 0, got {rt}")
    from quavjax.options import GROUPINGS

    gb = d.get("group_by")
    if gb not in GROUPINGS:
        raise ConfigError(f"integrator.group_by must be null or stiffness, got {gb!r}")
    if gb is not None and d["method"] != "dopri5":
        raise ConfigError(f"integrator.group_by={gb} is an option of integrator=dopri5 (shared steps per block); "
                          f"integrator.method is {d['method']}")
    from quavjax.sim import check_integrator_options

    try:  # the API's rules for combining them (simulate_batch), with the command line's keys
        check_integrator_options(d["method"], compensated=d.get("compensated", False), tol=d.get("tol"),
                                 names=_INTEGRATOR_KEYS)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    sdt = _num("integrator.save_dt", d["save_dt"])
    if not (sdt > 0 and math.isfinite(sdt)):
        raise ConfigError(f"integrator.save_dt must be a finite number > 0 [s], got {sdt}")
    # steps between saved points: save_dt / dt, lowered to a divisor of the step count
    want = max(1, min(n, round(sdt / dt)))
    se = max(k for k in range(1, want + 1) if n % k == 0)
    return {**d, "dt": dt, "t_final": tf, "save_every": int(se), "n_steps": int(n)}


_INTEGRATOR_KEYS = {"integrator": "integrator.method", "compensated": "integrator.compensated",
                    "tol": "integrator.tol", "noise": "params.noise_* or uncertainty.fields.noise_*"}


def _int(key, v, low: int, *, nullable: bool = False, what: str = ""):
    """An int >= low (or None when nullable), else ConfigError naming the key."""
    if v is None and nullable:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ConfigError(f"{key} must be an int >= {low}{' or null' if nullable else ''}{what}, got {v!r}")
    return v


def _check_basis(d: dict) -> dict:
    if d["kind"] not in ("diagonal", "grid"):
        raise ConfigError(f"basis.kind must be 'diagonal' or 'grid', got {d['kind']!r}"
                          f"{did_you_mean(d['kind'], ('diagonal', 'grid'))}")
    width, low, high = (_num(f"basis.{k}", d[k]) for k in ("width", "low", "high"))
    if not (width > 0 and math.isfinite(width)):
        raise ConfigError(f"basis.width must be a finite number > 0, got {width}")
    for k, v in (("low", low), ("high", high)):
        if not math.isfinite(v):
            raise ConfigError(f"basis.{k} must be finite, got {v}")
    if not low <= high:
        raise ConfigError(f"basis.low ({low}) must be <= basis.high ({high}): empty range")
    if d["kind"] == "diagonal":
        _int("basis.count", d["count"], 1)
    if d["kind"] == "grid" and not 1 <= _int("basis.per_axis", d["per_axis"], 1) <= 6:
        raise ConfigError(f"basis.per_axis must be in [1, 6] (per_axis**6 centres), got {d['per_axis']}")
    return d


def _check_reference(d: dict) -> dict:
    from quavjax import reference as refmod

    try:
        return refmod.check_spec(d, where="reference")
    except ValueError as e:
        raise ConfigError(str(e)) from None


def _check_mc(d: dict) -> dict:
    _int("mc.n_samples", d["n_samples"], 1)
    _int("mc.seed", d["seed"], 0)
    _int("mc.chunk_size", d["chunk_size"], 1, nullable=True)
    _int("mc.save_traces", d["save_traces"], 0)
    _int("mc.worst_traces", d["worst_traces"], 0)
    _int("mc.check_accuracy", d["check_accuracy"], 0, what=" (samples checked)")
    if d.get("out_dir") is not None and not isinstance(d["out_dir"], str):
        raise ConfigError(f"mc.out_dir must be a folder name or null, got {d['out_dir']!r}")
    _int("mc.workers", d["workers"], 0, what=" (0: in this process)")
    if d["launcher"] not in ("local", "slurm"):
        raise ConfigError(f"mc.launcher must be 'local' or 'slurm', got {d['launcher']!r}"
                          f"{did_you_mean(str(d['launcher']), ('local', 'slurm'))}")
    if not isinstance(d["executor"], dict):
        raise ConfigError(f"mc.executor must be a mapping of submitit parameters, got {d['executor']!r}")
    return d


def _check_jax(d: dict) -> dict:
    _int("jax.host_device_count", d["host_device_count"], 1, nullable=True)
    if d["platform"] not in (None, "cpu", "gpu", "cuda", "rocm", "tpu"):
        raise ConfigError(f"jax.platform must be one of cpu, gpu, cuda, rocm, tpu or null, got {d['platform']!r}")
    secs = _num("jax.cache_min_compile_secs", d["cache_min_compile_secs"])
    if not secs >= 0:
        raise ConfigError(f"jax.cache_min_compile_secs must be >= 0, got {d['cache_min_compile_secs']}")
    return d


def default_cache_dir() -> str:
    env = os.environ.get("QUAVJAX_CACHE_DIR")
    if env:
        return os.path.expanduser(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "quavjax", "jax")


def to_plain(cfg: DictConfig) -> dict:
    """DictConfig -> plain Python containers (dataclass nodes become dicts)."""
    obj = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True, structured_config_mode=None)
    assert isinstance(obj, dict)
    return obj


def validate(cfg) -> dict:
    """Range-check a composed config and return it as plain Python (dicts, lists, floats).

    Raises ConfigError with one message naming the offending key."""
    from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

    if isinstance(cfg, DictConfig):
        try:
            # plain dicts, not dataclass instances: to_object would drop a key added with +key=...
            d = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        except MissingMandatoryValue as e:
            raise ConfigError(f"{e.full_key} is required but has no value") from None
        except OmegaConfBaseException as e:
            key = getattr(e, "full_key", "") or "config"
            raise ConfigError(f"{key}: {e.msg if hasattr(e, 'msg') else e}") from None
        d.pop("hydra", None)
    else:
        d = _asdict(cfg)
    known = {f.name for f in dataclasses.fields(QuavjaxConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]} is not a quavjax config key{did_you_mean(unknown[0], sorted(known))} "
                          f"(keys: {', '.join(sorted(known))})")
    if d["precision"] not in PRECISIONS:
        raise ConfigError(f"precision must be one of {list(PRECISIONS)}, got {d['precision']!r}"
                          f"{did_you_mean(d['precision'], PRECISIONS)}")
    if not d["analyses"]:
        raise ConfigError("analyses must name at least one analysis")
    bad = set(d["report"]["formats"]) - set(FORMATS)
    if bad:
        raise ConfigError(f"report.formats: unknown format {sorted(bad)[0]!r}; allowed: {', '.join(FORMATS)}")
    d["integrator"] = _check_integrator(d["integrator"])
    from quavjax import controller, plant

    for group, names in (("model", plant.MODELS), ("law", controller.LAWS)):
        if d[group]["name"] not in names:
            raise ConfigError(f"{group}.name must be one of {list(names)}, got {d[group]['name']!r}"
                              f"{did_you_mean(d[group]['name'], names)}")
    # the ranges that depend on dt (motor_tau for the full model, delay) need the step: with
    # integrator.tol the step is chosen later and checked by the engine
    dt = None if d["integrator"].get("tol") is not None else d["integrator"]["dt"]
    d["params"] = _check_params(d["params"], model=d["model"]["name"], dt=dt)
    d["basis"] = _check_basis(d["basis"])
    d["reference"] = _check_reference(d["reference"] or {"kind": "helix"})
    d["mc"] = _check_mc(d["mc"])
    d["jax"] = _check_jax(d["jax"])
    return d


def _asdict(obj) -> dict:
    if dataclasses.is_dataclass(obj):
        return {f.name: _asdict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: _asdict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_asdict(v) for v in obj]
    return obj
