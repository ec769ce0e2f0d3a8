"""Config schemas of the tethered satellite system (``conf/system/tss_*.yaml``), stored in Hydra's
ConfigStore by :func:`tsopt.config.register_configs` through ``tsopt.systems.SCHEMAS``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tsopt.config import ParamConf, SystemConf, constructor_defaults
from tsopt.systems.tss.criteria import TSSAttitudeCriterion, TSSEnergyCriterion
from tsopt.systems.tss.model import TetheredSatelliteSystem
from tsopt.systems.tss.parameters import DEFAULTS as TSS_DEFAULTS

_TSS = constructor_defaults(TetheredSatelliteSystem)
_TSS_ENERGY = constructor_defaults(TSSEnergyCriterion)
_TSS_ATTITUDE = constructor_defaults(TSSAttitudeCriterion)


@dataclass
class TSSConf:
    """Tethered satellite system, paper section 3 (tsopt.systems.tss.TetheredSatelliteSystem).

    Every default is read from the model (its constructor and ``tsopt.systems.tss.DEFAULTS``), so
    the schema and a model built from Python cannot disagree; ``conf/system/tss_*.yaml`` set the
    scenarios' own values.
    """

    _target_: str = "tsopt.systems.tss.TetheredSatelliteSystem"
    n: int = "${system.n}"  # type: ignore[assignment]  # particles: set by system.n
    altitude: float = _TSS["altitude"]  # m
    mu: float = _TSS["mu"]  # m^3/s^2
    M_S: float = _TSS["M_S"]  # kg
    I_S: list[float] = field(default_factory=lambda: list(_TSS["I_S"]))  # kg m^2, body x (radial), y, z
    h_S: float = _TSS["h_S"]  # m, attachment below the station's centre of mass
    M_P: float = _TSS["M_P"]  # kg
    I_P: list[float] = field(default_factory=lambda: list(_TSS["I_P"]))  # kg m^2
    L_T: float = _TSS["L_T"]  # m
    rho_T: float = _TSS["rho_T"]  # kg/m
    EA: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["EA"]))  # N
    D: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["D"]))  # N s
    a_P: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["a_P"]))  # m
    control: str = _TSS["control"]  # none | longitudinal | lateral | nonlinear | sum
    k1: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["k1"]))  # N/m
    k2: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["k2"]))  # N s/m
    k3: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["k3"]))  # N/rad
    k4: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["k4"]))  # N s/rad
    k5: ParamConf = field(default_factory=lambda: ParamConf(**TSS_DEFAULTS["k5"]))  # N s^2/rad^2
    pt1: bool = _TSS["pt1"]
    omega_E: float = _TSS["omega_E"]  # 1/s
    slack: bool = _TSS["slack"]
    in_plane_deg: float = _TSS["in_plane_deg"]  # deg
    out_of_plane_deg: float = _TSS["out_of_plane_deg"]  # deg
    longitudinal_m: float = _TSS["longitudinal_m"]  # m
    payload_spin: list[float] = field(default_factory=lambda: list(_TSS["payload_spin"]))  # rad/s
    t_end: float = _TSS["t_end"]  # s
    reference_offset: bool = _TSS["reference_offset"]
    max_strain: float = _TSS["max_strain"]
    winch_reference: str = _TSS["winch_reference"]  # rest | equilibrium: what the law's l is measured from
    normalized_gains: bool = _TSS["normalized_gains"]  # k1, k2 in units of c_1, d_1 (Table 2)
    offset_energy_fixed: bool = _TSS["offset_energy_fixed"]  # longitudinal offset ~ sqrt(EA_nominal / EA)


@dataclass
class TSSEnergyConf:
    _target_: str = "tsopt.systems.tss.TSSEnergyCriterion"
    weight_kinetic: float = _TSS_ENERGY["weight_kinetic"]
    weight_elastic: float = _TSS_ENERGY["weight_elastic"]


@dataclass
class TSSAttitudeConf:
    _target_: str = "tsopt.systems.tss.TSSAttitudeCriterion"
    weight_lateral: float = _TSS_ATTITUDE["weight_lateral"]  # weight of (u_P^2 + w_P^2) / L_T^2 against 1 - cos(tilt)


@dataclass
class TSSSystemConf(SystemConf):
    """The tss system group: ``system.n`` is the particle count (20 optimization, 50 validation)."""

    n: int = _TSS["n"]



def schemas() -> dict[tuple[str, str], Any]:
    """``{(group, name): node}``: ``tss_schema`` (energy criterion, eqs. 30-31) and
    ``tss_attitude_schema`` (the payload's attitude, ``tss_lateral``)."""
    return {
        ("system", "tss_schema"): TSSSystemConf(name="tss", model=TSSConf(), criterion=TSSEnergyConf()),
        ("system", "tss_attitude_schema"): TSSSystemConf(name="tss", model=TSSConf(), criterion=TSSAttitudeConf()),
    }
