"""Config schema of the tuned mass damper (``conf/system/tmd.yaml``), stored in Hydra's
ConfigStore by :func:`tsopt.config.register_configs` through ``tsopt.systems.SCHEMAS``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tsopt.config import DerivedParamConf, SquaredStateConf, SystemConf, constructor_defaults
from tsopt.systems.tmd.model import TunedMassDamper

_TMD = constructor_defaults(TunedMassDamper)


@dataclass
class TMDConf:
    """Tuned mass damper with velocity feedback (tsopt.systems.tmd.TunedMassDamper).

    ``null`` nominal values and bounds are relative to the mass ratio (tsopt.systems.tmd.RELATIVE),
    so ``system.model.mass_ratio=0.1`` moves them with it.
    """

    _target_: str = "tsopt.TunedMassDamper"
    mass_ratio: float = _TMD["mass_ratio"]  # m2 / m1
    m1: float = _TMD["m1"]  # kg
    k1: float = _TMD["k1"]  # N/m
    k_a: DerivedParamConf = field(default_factory=DerivedParamConf)  # N/m
    c_a: DerivedParamConf = field(default_factory=DerivedParamConf)  # N s/m
    g: DerivedParamConf = field(default_factory=DerivedParamConf)  # N s/m
    t_end: float = _TMD["t_end"]  # s


def schemas() -> dict[tuple[str, str], Any]:
    """``{(group, name): node}``: ``tmd_schema`` (psi = int x1^2 dt)."""
    return {("system", "tmd_schema"): SystemConf(name="tmd", model=TMDConf(), criterion=SquaredStateConf(state="x1"))}
