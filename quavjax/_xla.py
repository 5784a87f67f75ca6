"""Process-level XLA flags for fast CPU kernels (set before JAX starts its backend).

Measured on this project's 2-core CPU machine (jax 0.10.2, see benchmarks/): XLA's new CPU
fusion (ynn) makes the closed-loop kernel 2-3x slower, so it is turned off with
``--xla_cpu_experimental_ynn_fusion_type=``; on a CPU with AVX-512, letting LLVM use 512-bit
vectors (``--xla_cpu_prefer_vector_width=512``; XLA's default prefers 256) makes it 1.6-1.8x
faster again (kernel at N = 1e5: 23.2 -> 36.4 M sample-steps/s float32, 6.6 -> 11.7 M float64,
measured side by side); and the sample axis can be split over several host "devices"
(``--xla_force_host_platform_device_count``), one per core.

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
WIDE_VECTORS = "--xla_cpu_prefer_vector_width=512"
DEVICE_COUNT = "--xla_force_host_platform_device_count"


def has_avx512() -> bool:
    """True if this CPU reports AVX-512F (Linux /proc/cpuinfo; False where it cannot tell)."""
    try:
        with open("/proc/cpuinfo") as fh:
            return any(line.startswith("flags") and " avx512f" in line for line in fh)
    except OSError:  # pragma: no cover - not Linux
        return False


def backend_started() -> bool:
    """True if JAX has already created a backend (XLA flags can no longer change)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - private API moved: assume started (do nothing)
        return True


def flags(host_devices: int | None = None, ynn_off: bool = True, wide_vectors: bool | None = None) -> str:
    """The XLA_FLAGS string configure() would set. wide_vectors: None = if the CPU has AVX-512."""
    if host_devices is not None and (not isinstance(host_devices, int) or host_devices < 1):
        raise ValueError(f"host_devices must be an int >= 1 or None, got {host_devices!r}")
    out = []
    if ynn_off:
        out.append(YNN_OFF)
    if has_avx512() if wide_vectors is None else wide_vectors:
        out.append(WIDE_VECTORS)
    if host_devices is not None and host_devices > 1:
        out.append(f"{DEVICE_COUNT}={host_devices}")
    return " ".join(out)


def configure(host_devices: int | str | None = "auto", ynn_off: bool = True, wide_vectors: bool | None = None) -> bool:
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
    value = flags(host_devices, ynn_off, wide_vectors)
    if not value:
        return False
    os.environ["XLA_FLAGS"] = value
    return True
