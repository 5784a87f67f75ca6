"""Process-level JAX settings, applied before the first array exists.

x64 (``precision=float64``), the platform, the host device count (``jax_num_cpu_devices``, set
by quavjax._xla with its other CPU settings), XLA flags and the
persistent compilation cache are process-wide in JAX. The app calls ``configure`` at the
start of every job, before it imports anything that builds arrays. Settings that JAX fixes
when its backend starts (platform, device count, XLA flags) are fixed by the first job of a
process; a later job that asks for different ones gets a warning, not a silent change.
"""

from __future__ import annotations

import logging
import os
import warnings

log = logging.getLogger("quavjax")


def backends_started() -> bool:
    try:
        from jax._src import xla_bridge

        fn = getattr(xla_bridge, "backends_are_initialized", None)
        if fn is not None:
            return bool(fn())
        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved: assume started (safe side)
        return True


def quiet_logs() -> None:
    """Silence JAX's backend chatter and absl's INFO lines."""
    for name in ("jax", "jax._src.xla_bridge", "absl", "jax._src.compilation_cache", "jax._src.cache_key"):
        logging.getLogger(name).setLevel(logging.WARNING)
    try:
        import absl.logging

        absl.logging.set_verbosity(absl.logging.WARNING)
    except Exception:
        pass
    warnings.filterwarnings("ignore", message=".*os.fork\\(\\) was called.*")


def configure(jax_cfg: dict, precision: str) -> dict:
    """Apply the ``jax.*`` config and precision; return what is in force (for the report)."""
    from .schema import default_cache_dir

    quiet_logs()
    started = backends_started()
    n = jax_cfg.get("host_device_count")
    extra = (jax_cfg.get("xla_flags") or "").strip()
    if not started:
        # quavjax._xla's CPU settings (its XLA flags; a CPU device per core unless
        # jax.host_device_count says otherwise); they change no answer (benchmarks/differential.py)
        from quavjax import _xla

        fast = jax_cfg.get("fast_cpu_flags", True)
        _xla.configure(host_devices=int(n) if n else ("auto" if fast else None), fast_flags=fast)
        if extra:
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + extra).strip()

    import jax

    if jax_cfg.get("platform") and not started:
        jax.config.update("jax_platforms", jax_cfg["platform"])
    jax.config.update("jax_enable_x64", precision == "float64")

    cache_dir = None
    if jax_cfg.get("cache", True):
        cache_dir = os.path.expanduser(jax_cfg.get("cache_dir") or default_cache_dir())
        try:
            os.makedirs(cache_dir, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", cache_dir)
            jax.config.update(
                "jax_persistent_cache_min_compile_time_secs", float(jax_cfg.get("cache_min_compile_secs", 0.0))
            )
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        except OSError as e:  # unwritable home: run without the cache, say so
            log.warning("compilation cache disabled: cannot use %s (%s)", cache_dir, e)
            cache_dir = None

    devices = jax.devices()
    if n and started and len(devices) != n:
        log.warning(
            "jax.host_device_count=%s ignored: JAX already started in this process with %d device(s) "
            "(set it on the first job, or use a launcher that starts fresh processes)",
            n,
            len(devices),
        )
    return {
        "precision": precision,
        "x64": bool(jax.config.read("jax_enable_x64")),
        "platform": devices[0].platform,
        "devices": len(devices),
        "device_kind": getattr(devices[0], "device_kind", ""),
        "compilation_cache": cache_dir,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
