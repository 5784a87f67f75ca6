"""The multirun definitions of ``sweeps/`` as the Hydra config group ``sweep``.

``sweeps/`` (the top-level folder of the checkout) is installed as the package
``quavjax.sweeps``. Its YAML files are read through ``importlib.resources`` and stored in
Hydra's ConfigStore as ``sweep/<name>`` with package ``_global_``, so ``quavjax
sweep=law_model`` works the same from a checkout, an editable install and a wheel (a group
folder nested inside the mapped ``quavjax.configs`` package is not seen by an editable
install; this layout does not depend on that).
"""

from __future__ import annotations

import importlib.resources as ir

from omegaconf import OmegaConf

GROUP = "sweep"
_registered = False


def files() -> dict:
    """{name: yaml text} of every sweep definition shipped with quavjax."""
    try:
        root = ir.files("quavjax.sweeps")
    except ModuleNotFoundError:
        return {}
    out = {}
    for entry in root.iterdir():
        name = entry.name
        if entry.is_file() and name.endswith(".yaml"):
            out[name[: -len(".yaml")]] = entry.read_text(encoding="utf-8")
    return dict(sorted(out.items()))


def register() -> None:
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    found = files()
    if not found:  # never a silent no-op: `sweep=NAME` would then fail far from the cause
        raise RuntimeError(
            "quavjax: no sweep definitions found in the package quavjax.sweeps; the install is broken "
            "(reinstall with `pip install -e .` or from the wheel)"
        )
    for name, text in found.items():
        node = OmegaConf.create(text)
        cs.store(group=GROUP, name=name, node=node, package="_global_", provider="quavjax.sweeps")
    _registered = True
