"""Process-level XLA flags for fast CPU kernels (set before JAX starts its backend).

Measured on this project's 2-core CPU machine (jax 0.10.2, see benchmarks/): XLA's new CPU
fusion (ynn) makes the closed-loop kernel 2-3x slower, so it is turned off with
``--xla_cpu_experimental_ynn_fusion_type=``; and the sample axis can be split over several
host "devices" (``--xla_force_host_platform_device_count``), one per core.

Call ``configure()`` once, early: in a command-line entry point or a benchmark, before the
first JAX computation. It changes nothing (and says so by returning False) when
- the user already set XLA_FLAGS (their flags win, untouched), or
- a JAX backend is already initialised (flags would be ignored silently otherwise).
Library code (quavjax.sim, quavjax.mc) never calls it: importing quavjax has no side effect.
"""

from __future__ import annotations

import os
import sys

YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="
DEVICE_COUNT = "--xla_force_host_platform_device_count"


def backend_started() -> bool:
    """True if JAX has already created a backend (XLA flags can no longer change)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - private API moved: assume started (do nothing)
        return True


def flags(host_devices: int | None = None, ynn_off: bool = True) -> str:
    """The XLA_FLAGS string configure() would set."""
    if host_devices is not None and (not isinstance(host_devices, int) or host_devices < 1):
        raise ValueError(f"host_devices must be an int >= 1 or None, got {host_devices!r}")
    out = []
    if ynn_off:
        out.append(YNN_OFF)
    if host_devices is not None and host_devices > 1:
        out.append(f"{DEVICE_COUNT}={host_devices}")
    return " ".join(out)


def configure(host_devices: int | str | None = "auto", ynn_off: bool = True) -> bool:
    """Set XLA_FLAGS for fast CPU runs if still possible; returns True if it set them.

    host_devices: "auto" = one host device per CPU core available to this process (at most 8),
    an int, or None (leave the device count alone).
    """
    if os.environ.get("XLA_FLAGS"):
        return False
    if backend_started():
        return False
    if host_devices == "auto":
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):  # pragma: no cover
            cores = os.cpu_count() or 1
        host_devices = max(1, min(8, cores))
    value = flags(host_devices, ynn_off)
    if not value:
        return False
    os.environ["XLA_FLAGS"] = value
    return True
