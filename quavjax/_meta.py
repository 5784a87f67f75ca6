"""Where a result came from: package versions and the git revision of the quavjax checkout.
Written into every result's metadata (simulate_batch) and every report (the app)."""

from __future__ import annotations

import importlib.metadata as md
import os
import platform
import subprocess

PACKAGES = ("quavjax", "jax", "jaxlib", "numpy", "scipy", "optax", "matplotlib", "hydra-core", "omegaconf")


def versions() -> dict:
    out = {"python": platform.python_version()}
    for dist in PACKAGES:
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return out


def git_revision(path: str | None = None) -> dict:
    """{'commit': sha or None, 'dirty': bool or None} of the checkout holding quavjax."""
    if path is None:
        path = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        sha = subprocess.run(["git", "-C", path, "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        st = subprocess.run(["git", "-C", path, "status", "--porcelain", "--untracked-files=no"],
                            capture_output=True, text=True, timeout=5, check=True).stdout
        return {"commit": sha or None, "dirty": bool(st.strip())}
    except Exception:
        return {"commit": None, "dirty": None}
