import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = pathlib.Path(__file__).resolve().parent / "data"  # copies of reference data, provenance in data/README.md


@pytest.fixture(scope="session")
def golden():
    import json

    return json.loads((DATA / "golden.json").read_text())


@pytest.fixture(scope="session")
def cache_env(tmp_path_factory):
    """Environment of the app's subprocess runs: CPU, one persistent compilation cache for the session."""
    env = dict(os.environ)
    cache = tmp_path_factory.getbasetemp() / "quavjax-jaxcache"
    cache.mkdir(exist_ok=True)
    env["QUAVJAX_CACHE_DIR"] = str(cache)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("HYDRA_FULL_ERROR", None)
    return env
