"""Process-level XLA settings for fast CPU runs that change no answer.

What quavjax sets, and only before JAX starts its backend (``configure``, called when
``quavjax`` is imported, and again by the command line with its ``jax.*`` config):

- XLA's new CPU fusion ("ynn") off, ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=``:
  the closed-loop kernel runs 2-3x faster without it (jax 0.10.2, this project's machines);
- XLA's tiling propagation on, ``--xla_cpu_experimental_enable_tiling_propagation=true``, with
  jaxlib 0.10.2 only (``TILING_JAXLIB``: an XLA flag the running jaxlib does not register
  aborts the process, and this one is experimental): the sensor-noise loop runs 1.25x faster
  with it. XLA CPU compiles a fusion of one elementwise op on a (B, 3) array row by row (a
  <3 x float> load, a stack temporary and a memcpy per row: two such ops ~11 us on (1024, 3)
  against ~0.8 us on (3, 1024), ``benchmarks/layout_cost.py``), and the noisy loop has four of
  them per step (the position plus its noise at each RK4 stage); the flag makes them 3-5x faster
  (it makes lone ops on (3, B) or flat arrays slower, 0.78 -> 2.5-2.9 us, but the loops have few:
  every user path of ``benchmarks/revisions.py`` stayed within its spread);
- one host CPU device per core (JAX's own option ``jax_num_cpu_devices``), so the sample
  axis of ``simulate_batch`` is split over the cores.

All are checked by the differential harness (``benchmarks/differential.py``, run small by
``tests/test_xla_settings.py`` on every CI run). On the CI subset (N = 64) every table is the same
bit for bit with and without them. At N = 256 ynn fusion rounds differently, and knife-edge
samples (mostly the full model with delay or sensor noise) move with it as they move under a
4-ulp perturbation of their inputs; 129 of 132 configurations agree on every other sample, 3
keep one sample of 256 each (benchmarks/results/differential-full-n256.json,
differential-n256-envelope6.json).

What quavjax never sets: ``--xla_cpu_prefer_vector_width=512``. In jaxlib 0.10.2 it miscompiles
``jnp.arctan`` (HLO ``atan2(x, broadcast(1))``): the fused kernel calls XLA's CPU intrinsic
``xla.atan.v16f32`` / ``xla.atan.v8f64`` with the vector in a register, but the intrinsic was
built for a target without AVX-512 and takes it ``byval`` through a pointer, so it reads
whatever that register points at: wrong and run-to-run different values for 7 of every 8
elements once an array has >= 64 of them, float32 and float64 (``benchmarks/xla_atan_repro.py``;
tests/test_xla_settings.py keeps the reproducer). (4.1) uses arctan, so the ideal_attitude and
full models gave wrong, non-repeatable tables under that flag.

The user's own settings win: a flag already in ``XLA_FLAGS`` that names the same option, or a
device count set through ``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES`` or ``jax.config``, is left as it
is; ``QUAVJAX_XLA=0`` turns all of this off. Once a backend exists nothing can change: the first
``simulate_batch`` then says once (a warning) what is lost and how to get it.
"""

from __future__ import annotations

import os
import sys
import warnings

YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="
TILING = "--xla_cpu_experimental_enable_tiling_propagation=true"
TILING_JAXLIB = ("0.10.2",)  # the jaxlib versions TILING was checked on (benchmarks/differential.py)
LOST = {YNN_OFF: "XLA's ynn fusion is on (2-3x slower closed loops)",  # what missing each flag costs
        TILING: "XLA's tiling propagation is off (1.25x slower sensor-noise loops)"}
WIDE_VECTORS = "--xla_cpu_prefer_vector_width=512"  # never set: see the module docstring
DEVICE_COUNT = "--xla_force_host_platform_device_count"
MAX_AUTO_DEVICES = 8

# what configure() found or did, for the one warning and for reports (process-level, outside jit)
_state = {"applied": None, "why": "not configured"}
_warned = False


def backend_started() -> bool:
    """True if JAX has already created a backend (XLA flags can no longer change)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - private API moved: assume started (do nothing)
        return True


def _jaxlib_version() -> str:
    """The installed jaxlib's version, without importing JAX ("" if unknown)."""
    try:
        from importlib.metadata import version

        return version("jaxlib")
    except Exception:  # noqa: BLE001
        return ""


def xla_flags() -> list[str]:
    """The XLA_FLAGS quavjax adds (where the user's XLA_FLAGS do not name the same option)."""
    return [YNN_OFF] + ([TILING] if _jaxlib_version() in TILING_JAXLIB else [])


def _option(flag: str) -> str:
    """The option a flag sets ("--xla_x=1" -> "--xla_x"): XLA_FLAGS naming it keep the user's value."""
    return flag.split("=")[0]


def cores() -> int:
    """CPU cores available to this process."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover
        return os.cpu_count() or 1


def _user_device_count() -> bool:
    """True if the user chose the CPU device count themselves (env or jax.config)."""
    if DEVICE_COUNT in os.environ.get("XLA_FLAGS", "") or os.environ.get("JAX_NUM_CPU_DEVICES"):
        return True
    if "jax" in sys.modules:
        import jax

        return int(getattr(jax.config, "jax_num_cpu_devices", -1)) not in (-1, _state.get("devices", -1))
    return False


def configure(host_devices: int | str | None = "auto", fast_flags: bool = True) -> bool:
    """Apply quavjax's CPU settings if JAX has not started; returns True if it changed something.

    host_devices: "auto" = one CPU device per core (at most 8), an int >= 1, or None (leave the
    device count alone). fast_flags: add quavjax's XLA flags (``xla_flags()``: ynn fusion off,
    tiling propagation on), each unless XLA_FLAGS already names its option; False takes back
    what an earlier call added. Safe to call more than once before the backend starts (the last
    call wins).
    """
    if host_devices is not None and host_devices != "auto" and (
            isinstance(host_devices, bool) or not isinstance(host_devices, int) or host_devices < 1):
        raise ValueError(f"host_devices must be 'auto', an int >= 1 or None, got {host_devices!r}")
    if os.environ.get("QUAVJAX_XLA", "1").strip().lower() in ("0", "false", "off", "no"):
        _state.update(applied=False, why="QUAVJAX_XLA=0")
        return False
    if backend_started():
        if _state["applied"] is None:
            _state.update(applied=False, why="a JAX backend was already running")
        return False
    changed = False
    added = _state.setdefault("added", [])
    for flag in xla_flags():
        flags = os.environ.get("XLA_FLAGS", "")
        if fast_flags and _option(flag) not in flags:
            os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()
            added.append(flag)
            changed = True
        elif not fast_flags and flag in added:  # undo only what quavjax added itself
            os.environ["XLA_FLAGS"] = " ".join(f for f in flags.split() if f != flag)
            added.remove(flag)
            changed = True
    if not _user_device_count():
        import jax

        n = -1 if host_devices is None else (
            max(1, min(MAX_AUTO_DEVICES, cores())) if host_devices == "auto" else int(host_devices))
        if n != _state.get("devices", -1):
            jax.config.update("jax_num_cpu_devices", n)
            _state["devices"] = n
            changed = True
    _state.update(applied=True, why="set before the backend started")
    return changed


def lost_settings() -> list[str]:
    """What of quavjax's CPU settings is not in force in this process (empty if all is)."""
    import jax

    if jax.default_backend() != "cpu":
        return []
    out = []
    flags = os.environ.get("XLA_FLAGS", "")
    out += [LOST[flag] for flag in xla_flags() if _option(flag) not in flags]
    n, want = jax.local_device_count(), max(1, min(MAX_AUTO_DEVICES, cores()))
    if n < want and not _user_device_count():
        out.append(f"{n} CPU device for {want} cores (the batch runs on {n} core)")
    return out


def warn_if_unconfigured() -> None:
    """Warn once per process when the settings could not be applied (the backend came first)."""
    global _warned
    if _warned or _state["applied"] is not False or _state["why"] == "QUAVJAX_XLA=0":
        return
    _warned = True
    lost = lost_settings()
    if lost:
        want = max(1, min(MAX_AUTO_DEVICES, cores()))
        warnings.warn(
            "quavjax: JAX started before quavjax could set its CPU settings, so " + "; ".join(lost) + ". "
            "Import quavjax before running any JAX computation, or start Python with "
            f"XLA_FLAGS='{' '.join(xla_flags())}' JAX_NUM_CPU_DEVICES={want}.",
            RuntimeWarning, stacklevel=3,
        )


def status() -> dict:
    """The settings in force, for run metadata and reports."""
    return {"xla_flags": os.environ.get("XLA_FLAGS", ""), "quavjax_configured": _state["applied"],
            "why": _state["why"]}
