"""Config schemas of the elastic pendulum (``conf/system/pendulum*.yaml``), stored in Hydra's
ConfigStore by :func:`tsopt.config.register_configs` through ``tsopt.systems.SCHEMAS``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tsopt.config import MultiCriteriaConf, ParamConf, SlidingModeEffortConf, SquaredStateConf, SystemConf, constructor_defaults
from tsopt.systems.pendulum.model import TABLE3, ElasticPendulum

_PENDULUM = constructor_defaults(ElasticPendulum)


@dataclass
class PendulumConf:
    """Schema of :class:`tsopt.ElasticPendulum`; defaults from its constructor and Table 3."""

    _target_: str = "tsopt.ElasticPendulum"
    m: float = _PENDULUM["m"]  # kg
    g: float = _PENDULUM["g"]  # m/s^2
    theta0_deg: float = _PENDULUM["theta0_deg"]  # deg
    r_eq: float = _PENDULUM["r_eq"]  # m
    W_ini: float = _PENDULUM["W_ini"]  # N m
    c: ParamConf = field(default_factory=lambda: ParamConf(**TABLE3["c"]))  # N/m
    d: ParamConf = field(default_factory=lambda: ParamConf(**TABLE3["d"]))  # N s/m
    k: ParamConf = field(default_factory=lambda: ParamConf(**TABLE3["k"]))  # m/(s rad^2)
    r0_branch: str = _PENDULUM["r0_branch"]
    W_ini_reading: str = _PENDULUM["W_ini_reading"]
    t_end: float = _PENDULUM["t_end"]  # s
    r_min: float = _PENDULUM["r_min"]  # m


def schemas() -> dict[tuple[str, str], Any]:
    """``{(group, name): node}``: ``pendulum_schema`` (psi = int theta^2 dt, eq. 43) and
    ``pendulum_effort_schema`` (that and the control effort of law (34), section 2.1)."""
    return {
        ("system", "pendulum_schema"): SystemConf(model=PendulumConf(), criterion=SquaredStateConf()),
        ("system", "pendulum_effort_schema"): SystemConf(
            model=PendulumConf(), criterion=MultiCriteriaConf(criteria=[SquaredStateConf(), SlidingModeEffortConf()])),
    }
