"""Metadata of a run: versions, git revision, host, config choices (for the report)."""

from __future__ import annotations

import datetime as _dt
import importlib.metadata as md
import os
import platform
import subprocess
import sys


def versions() -> dict:
    out = {"python": platform.python_version()}
    for dist in ("quavjax", "jax", "jaxlib", "numpy", "scipy", "optax", "matplotlib", "hydra-core", "omegaconf"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return out


def git_revision(path: str | None = None) -> dict:
    """{'commit': sha or None, 'dirty': bool or None} of the checkout holding quavjax."""
    if path is None:
        import quavjax

        path = os.path.dirname(os.path.dirname(os.path.abspath(quavjax.__file__)))
    try:
        sha = subprocess.run(
            ["git", "-C", path, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        st = subprocess.run(
            ["git", "-C", path, "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout
        return {"commit": sha or None, "dirty": bool(st.strip())}
    except Exception:
        return {"commit": None, "dirty": None}


def host() -> dict:
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "argv": list(sys.argv),
        "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
