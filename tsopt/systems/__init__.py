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


def register_system(name: str, factory: Callable[..., AbstractSystem]) -> None:
    """Make a system constructible by name (``get_system``)."""
    SYSTEMS[name] = factory


def get_system(name: str, **kwargs) -> AbstractSystem:
    """Build a registered system by name; raises ``KeyError`` listing the known ones."""
    if name not in SYSTEMS:
        raise KeyError(f"unknown system '{name}'; known: {sorted(SYSTEMS)}")
    return SYSTEMS[name](**kwargs)


__all__ = [
    "ElasticPendulum", "TSSEnergyCriterion", "TetheredSatelliteSystem", "TunedMassDamper", "SYSTEMS", "get_system",
    "register_system",
]
