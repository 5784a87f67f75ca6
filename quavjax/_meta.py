"""Where a result came from (package versions, the git revision of the quavjax checkout) and
how results become JSON (``jsonable``, ``strict_json``). Written into every result's metadata
(simulate_batch), every analysis summary and every report (the app)."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib.metadata as md
import math
import os
import platform
import subprocess
from typing import Any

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


def jsonable(x: Any) -> Any:
    """A JSON-able version of x: NumPy/JAX scalars and arrays to Python, NaN to None,
    +-inf to "inf"/"-inf", tuples to lists, dataclasses and NamedTuples to dicts.
    (summary.json uses ``strict_json``, which writes every non-finite float as null.)"""
    return _conv(x, "", None)


def strict_json(x: Any) -> tuple[Any, dict]:
    """(x as JSON with every non-finite float as None, {JSON Pointer: "inf" | "-inf" | "nan"}):
    number fields hold a number or null, never a string, and nothing is lost. The strings
    "inf" / "-inf" (how some analyses' own summaries spell infinity) are treated the same."""
    found: dict[str, str] = {}
    return _conv(x, "", found), found


def _pointer(k) -> str:
    return str(k).replace("~", "~0").replace("/", "~1")


def _conv(x: Any, path: str, found: dict | None) -> Any:
    if isinstance(x, str) and found is not None and x in ("inf", "-inf"):  # an analysis' own jsonable
        found[path] = x
        return None
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        if math.isfinite(x):
            return x
        word = "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
        if found is None:
            return None if word == "nan" else word
        found[path] = word
        return None
    if isinstance(x, dict):
        return {str(k): _conv(v, f"{path}/{_pointer(k)}", found) for k, v in x.items()}
    if hasattr(x, "_asdict") and callable(x._asdict):  # NamedTuple
        return _conv(x._asdict(), path, found)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _conv({f.name: getattr(x, f.name) for f in dataclasses.fields(x)}, path, found)
    if isinstance(x, (list, tuple, set, frozenset)):
        return [_conv(v, f"{path}/{i}", found) for i, v in enumerate(x)]
    if hasattr(x, "tolist") and callable(x.tolist):  # numpy / jax arrays and scalars
        return _conv(x.tolist(), path, found)
    if hasattr(x, "item") and callable(x.item):
        return _conv(x.item(), path, found)
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if isinstance(x, (_dt.datetime, _dt.date)):
        return x.isoformat()
    return str(x)
