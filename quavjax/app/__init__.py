"""The Hydra app: config schema and validation, experiments, multirun callbacks, CLI.

Only this package knows Hydra. ``register()`` puts the structured schema and the sweep
definitions into Hydra's ConfigStore; ``compose(overrides)`` gives the composed config of
an in-process run (what tests and notebooks use instead of a subprocess).
"""

from __future__ import annotations

CONFIG_MODULE = "quavjax.configs"
SWEEPS_MODULE = "quavjax.sweeps"


def register() -> None:
    """Schema and sweeps into the ConfigStore (idempotent)."""
    from . import schema, sweeps

    schema.register()
    sweeps.register()


def compose(overrides=(), *, return_hydra_config: bool = False):
    """The config of ``quavjax <overrides>`` composed in-process (no run, no output folder)."""
    from hydra import compose as _compose
    from hydra import initialize_config_module

    register()
    with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
        return _compose(config_name="config", overrides=list(overrides), return_hydra_config=return_hydra_config)


__all__ = ["CONFIG_MODULE", "SWEEPS_MODULE", "compose", "register"]
