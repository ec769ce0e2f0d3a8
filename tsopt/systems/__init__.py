"""Concrete systems and their scenarios, and a registry of them."""

from __future__ import annotations

from collections.abc import Callable

from tsopt.dynamics.base import AbstractSystem
from tsopt.systems.pendulum import ElasticPendulum
from tsopt.systems.tmd import TunedMassDamper
from tsopt.systems.tss import TetheredSatelliteSystem, TSSEnergyCriterion

SYSTEMS: dict[str, Callable[..., AbstractSystem]] = {
    "pendulum": ElasticPendulum, "tss": TetheredSatelliteSystem, "tmd": TunedMassDamper,
}

#: The config schemas each system contributes to Hydra's ConfigStore: system name -> dotted path of
#: a function returning ``{(group, name): node}`` (its ``tsopt/systems/<name>/config.py``), stored
#: by :func:`tsopt.config.register_configs` under exactly those names. A path, not an import: a
#: system's schema is built from the generic ones in ``tsopt.config``, which reads this registry
#: (the same late binding as a config's ``_target_``).
SCHEMAS: dict[str, str] = {
    "pendulum": "tsopt.systems.pendulum.config.schemas",
    "tss": "tsopt.systems.tss.config.schemas",
    "tmd": "tsopt.systems.tmd.config.schemas",
}


def register_system(name: str, factory: Callable[..., AbstractSystem], schemas: str | None = None) -> None:
    """Make a system constructible by name (``get_system``) and, with ``schemas`` (the dotted path of
    a function returning ``{(group, name): node}``), its config schemas stored by
    :func:`tsopt.config.register_configs` (call this before that)."""
    SYSTEMS[name] = factory
    if schemas is not None:
        SCHEMAS[name] = schemas


def get_system(name: str, **kwargs) -> AbstractSystem:
    """Build a registered system by name; raises ``KeyError`` listing the known ones."""
    if name not in SYSTEMS:
        raise KeyError(f"unknown system '{name}'; known: {sorted(SYSTEMS)}")
    return SYSTEMS[name](**kwargs)


__all__ = [
    "ElasticPendulum", "TSSEnergyCriterion", "TetheredSatelliteSystem", "TunedMassDamper", "SCHEMAS", "SYSTEMS", "get_system",
    "register_system",
]
