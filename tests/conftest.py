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


# The longest test files first. pytest-xdist (--dist loadfile, --no-loadscope-reorder in
# pyproject.toml) hands whole files to its two workers in collection order, so a long file
# collected late runs alone at the end while the other worker idles. Ranked by the files' summed
# test durations on this project's 2-core machine (see the README's "Tests and CI"); the rest keep
# their order.
SLOW_FIRST = (
    "test_xla_settings.py",
    "test_full_app.py",
    "test_campaign.py",
    "test_gpu_bench.py",
    "test_kernel.py",
    "test_disturbance.py",
    "test_options.py",
    "test_mc_engine.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))  # stable: a file keeps its order
